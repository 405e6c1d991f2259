#!/usr/bin/env bash
# GPU benchmarks (< 10 min, one H100/H200): the benchmark harness on the GPU, in
# phases that each have a wall budget, so a slow phase cannot take the others' results.
#   source scripts/gpu_setup.sh && bash scripts/gpu_bench.sh "$OUT"
# Everything lands in /tmp/gpu_bench and comes back as one tarball plus TABLE.md.
set -u
OUT_DIR=${1:?usage: gpu_bench.sh OUT_DIR}
B=/tmp/gpu_bench
CK=${CK:-rdm_jax/checkpoints/hopper-medium-expert}
mkdir -p "$B"
export PYTHONUNBUFFERED=1
T0=$(date +%s)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$B/gpu.txt"
H=(python benchmarks/harness.py --out="$B")
phase() { echo "== $1 at $(($(date +%s) - T0)) s"; }

phase planner
timeout "${PLANNER_S:-230}" "${H[@]}" --pieces=planner --repeats=3 --timeout_s=120 \
  --configs=rdm_locomotion,rdm_shipped,dd_hopper,diffuser_hopper
phase "train + closed loop + memory"
timeout "${TRAIN_S:-130}" "${H[@]}" --pieces="${PHASE2_PIECES:-closed_loop,memory,train}" --timeout_s=90 \
  --configs=rdm_locomotion,rdm_shipped,diffuser_hopper --checkpoint="$CK"
phase runners
# A sweep of N = RUNNER_N episodes: the scheduler with 64 slots in flight (refilled), vmap
# and lax.map over all N, then the scheduler with all N in flight.
N=${RUNNER_N:-256}
for spec in "scheduler 64" "vmap 0" "map 0" "scheduler 0"; do
  set -- $spec
  left=$((${BUDGET:-560} - ($(date +%s) - T0)))
  [ "$left" -lt 30 ] && break
  slots=()
  [ "$2" != 0 ] && slots=(--slots="$2")
  timeout "$left" python benchmarks/bench_runners.py --checkpoint="$CK" --batch="$N" \
    --steps="${RUNNER_STEPS:-64}" --runners="$1" "${slots[@]}" \
    --json="$B/runners_N${N}_$1_S$2.json" >"$B/runners_$1_S$2.log" 2>&1
  grep -v "^W\|^I1\|warp" "$B/runners_$1_S$2.log" | tail -3
done
phase tables
"${H[@]}" --table_only
nvidia-smi --query-gpu=memory.used --format=csv,noheader >>"$B/gpu.txt"
tar -C /tmp -czf "$OUT_DIR/gpu_bench.tgz" gpu_bench
cp "$B/TABLE.md" "$OUT_DIR/" 2>/dev/null
cat "$B/TABLE.md" 2>/dev/null
echo "total $(($(date +%s) - T0)) s"
