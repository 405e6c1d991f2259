#!/usr/bin/env bash
# Maze runners on one GPU in one call (< 10 min): the shipped maze2d-umaze planner, RDM at its
# calibrated thresholds (the CPU folder results/benchmarks/cpu/2026-12-25-epyc-zen5-maze-scheduler
# runs the same command), `lax.map` against the scheduler on seeds 100-104 x EPS episodes, then
# the scheduler alone on more episodes. Full float32 (no TF32). Each run has its own timeout and
# every finished run's results folder is re-tarred into OUT_DIR at once.
#   source scripts/gpu_setup.sh && bash scripts/gpu_maze_runners.sh "$OUT"
# Env: BUDGET (s for the whole script; default 560), EPS (episodes per seed of the map /
# scheduler pair; default 4), MORE (episodes per seed of the scheduler-only runs; default
# "40 200"), EXTRA (flags added to every run, word-split). A CPU smoke run:
#   JAX_PLATFORMS=cpu EPS=1 MORE=2 EXTRA="--config.eval.episode_length=3" \
#   bash scripts/gpu_maze_runners.sh /tmp/o
set -u
OUT_DIR=${1:?usage: gpu_maze_runners.sh OUT_DIR}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
T0=$(date +%s)
W=/tmp/gpu_maze_runners
mkdir -p "$W" "$OUT_DIR"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null >"$W/gpu.txt"

run() { # name timeout_s [evaluate flags...]
  local name=$1 limit=$2
  shift 2
  local left=$((${BUDGET:-560} - ($(date +%s) - T0) - 10))
  [ "$left" -lt 30 ] && echo "skip $name: $left s left" && return
  [ "$limit" -gt "$left" ] && limit=$left
  echo "== $name (limit $limit s) at $(($(date +%s) - T0)) s"
  # shellcheck disable=SC2086  # EXTRA is a list of flags.
  timeout "$limit" python3 -m experiments.evaluate --config=experiments/configs/maze2d.py \
    --config.env_name=maze2d-umaze --checkpoint=rdm_jax/checkpoints/maze2d-umaze \
    --workdir="$W" --overwrite --config.eval.methods="('rdm',)" --name="$name" "$@" \
    ${EXTRA:-} >"$W/$name.log" 2>&1
  echo "rc $?"
  grep -v "^W\|^I1\|warp" "$W/$name.log" | tail -3
  tar -C /tmp --exclude=logs --exclude=tensorboard -czf "$OUT_DIR/gpu_maze_runners.tgz" \
    gpu_maze_runners
}

EPS=${EPS:-4}
run "scheduler_e$EPS" 150 --config.eval.episodes_per_seed="$EPS" --config.eval.mode=scheduler
run "map_e$EPS" 200 --config.eval.episodes_per_seed="$EPS" --config.eval.mode=map
for e in ${MORE:-40 200}; do
  run "scheduler_e$e" 150 --config.eval.episodes_per_seed="$e" --config.eval.mode=scheduler
done
echo "total $(($(date +%s) - T0)) s"
