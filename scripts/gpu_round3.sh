#!/usr/bin/env bash
# One GPU piece (< 10 min): while the host CPU generates the locomotion datasets from the
# committed policies, the GPU runs the planner benchmarks; then the planners train side by
# side and come back as float16 exports (tarred), with logs and benchmark JSON.
#   source scripts/gpu_setup.sh && bash scripts/gpu_round3.sh "$OUT" hopper-medium-expert ...
# Env overrides: TRAIN_END (s from start when training stops), BENCH_S (benchmark budget;
# 0 skips them; BENCH_PIECES=profile runs benchmarks/profile_closed_loop.py instead of the
# harness), DATA_STEPS (dataset size; default D4RL's), INIT_DIR (folder of <dataset>/ exports to
# warm-start from), BENCH_PIECES / BENCH_CONFIGS (harness pieces and configs), TRAIN_ARGS (extra
# experiments.train flags for every planner, e.g. --config.train.batch_size=256).
set -u
OUT_DIR=${1:?usage: gpu_round3.sh OUT_DIR DATASET...}
shift
TRAIN_END=${TRAIN_END:-530}
BENCH_S=${BENCH_S:-170}
T0=$(date +%s)
W=/tmp/rdm
mkdir -p "$W/logs" "$W/data" "$W/bench"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$W/logs/gpu.txt"
steps=()
[ -n "${DATA_STEPS:-}" ] && steps=(--num_steps="$DATA_STEPS")

declare -A data_pid
for ds in "$@"; do
  lockstep=()
  case "$ds" in hopper-* | walker2d-*) lockstep=(--num_envs=64) ;; esac
  JAX_PLATFORMS=cpu python experiments/make_dataset.py --dataset="$ds" "${lockstep[@]}" \
    "${steps[@]}" --out="$W/data/$ds.hdf5" >"$W/logs/data_$ds.log" 2>&1 &
  data_pid[$ds]=$!
done

[ "$BENCH_S" -gt 0 ] && (
  if [ "${BENCH_PIECES:-}" = profile ]; then
    # The closed-loop profile (benchmarks/profile_closed_loop.py) of the shipped hopper.
    timeout "$BENCH_S" python benchmarks/profile_closed_loop.py --episodes=5 \
      --thresholds="${PROFILE_THRESHOLDS:-0.07102,0.1643}" \
      --json="$W/bench/profile_gpu.json"
  else
    # The harness (benchmarks/harness.py) on the GPU; BENCH_PIECES picks its pieces.
    timeout "$BENCH_S" python benchmarks/harness.py --out="$W/bench/gpu" \
      --pieces="${BENCH_PIECES:-planner,closed_loop}" --repeats=3 \
      --configs="${BENCH_CONFIGS:-rdm_locomotion,dd_hopper,diffuser_hopper}" \
      --timeout_s="$((BENCH_S - 10))"
  fi
) >"$W/logs/bench.log" 2>&1
echo "benchmarks done at $(($(date +%s) - T0)) s"

frac=$(python -c "print(round(0.8 / $#, 2))")
for ds in "$@"; do
  case "$ds" in
    maze2d-umaze) cfg=(--config=experiments/configs/maze2d.py --config.env_name="$ds") ;;
    maze2d-large) cfg=(--config=experiments/configs/maze2d.py --config.env_name="$ds"
      --config.model.horizon=384) ;;
    maze2d-*) cfg=(--config=experiments/configs/maze2d.py --config.env_name="$ds"
      --config.model.horizon=256) ;;
    *) cfg=(--config=experiments/configs/locomotion.py --config.env_name="${ds%%-*}") ;;
  esac
  init=()
  [ -n "${INIT_DIR:-}" ] && init=(--init_from="$INIT_DIR/$ds")
  wait "${data_pid[$ds]}" # each planner starts as soon as its own dataset is there
  echo "dataset $ds done at $(($(date +%s) - T0)) s"
  # shellcheck disable=SC2086
  XLA_PYTHON_CLIENT_MEM_FRACTION=$frac python -m experiments.train "${cfg[@]}" "${init[@]}" \
    ${TRAIN_ARGS:-} \
    --config.dataset="$W/data/$ds.hdf5" --workdir="$W/wd/$ds" \
    --config.train.log_every=1000 --config.train.save_every=1000000 \
    --max_wall_s="$((TRAIN_END - ($(date +%s) - T0) - 45))" --export_dir="$W/export/$ds" \
    >"$W/logs/train_$ds.log" 2>&1 &
done
wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >>"$W/logs/gpu.txt"
for ds in "$@"; do
  cp "$W/data/$ds.hdf5.card.json" "$W/logs/" 2>/dev/null
  cp "$W/wd/$ds/train_history.json" "$W/logs/train_history_$ds.json" 2>/dev/null
  tar -C "$W/export" -cf "$OUT_DIR/$ds.tar" "$ds"
done
tar -C "$W" -czf "$OUT_DIR/logs.tgz" logs bench
for f in "$W"/logs/*.log; do echo "== $f"; grep -v "^W\|absl\|tpu\|warp" "$f" | tail -6; done
echo "total $(($(date +%s) - T0)) s"
ls -la "$OUT_DIR"
