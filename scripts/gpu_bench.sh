#!/usr/bin/env bash
# GPU piece for issue 8 (< 10 min, one H100/H200): the benchmark harness on the GPU, in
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
timeout 230 "${H[@]}" --pieces=planner --repeats=3 --timeout_s=120 \
  --configs=rdm_locomotion,rdm_shipped,dd_hopper,diffuser_hopper
phase "train + closed loop + memory"
timeout 130 "${H[@]}" --pieces=closed_loop,memory,train --timeout_s=90 \
  --configs=rdm_locomotion,rdm_shipped,diffuser_hopper --checkpoint="$CK"
phase runners
for r in scheduler map vmap; do
  left=$((555 - ($(date +%s) - T0)))
  [ "$left" -lt 30 ] && break
  timeout "$left" python benchmarks/bench_runners.py --checkpoint="$CK" --batch=64 \
    --steps="${RUNNER_STEPS:-100}" --runners="$r" ${RUNNER_ARGS:-} \
    --json="$B/runners_b64_${r}.json" >"$B/runners_$r.log" 2>&1
  grep -v "^W\|^I1\|warp" "$B/runners_$r.log" | tail -3
done
phase tables
"${H[@]}" --table_only
nvidia-smi --query-gpu=memory.used --format=csv,noheader >>"$B/gpu.txt"
tar -C /tmp -czf "$OUT_DIR/gpu_bench.tgz" gpu_bench
cp "$B/TABLE.md" "$OUT_DIR/" 2>/dev/null
cat "$B/TABLE.md" 2>/dev/null
echo "total $(($(date +%s) - T0)) s"
