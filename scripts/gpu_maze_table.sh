#!/usr/bin/env bash
# A maze table on one GPU: its methods at 5 seeds x EPISODES on the evaluation seeds,
# every episode of a method in one call of the batched scheduler (MODE, default "scheduler":
# one network call of 100 rows per tick, only the rows the episodes need; "vmap" runs every
# branch at every step and did not finish RDM's 100 Multi2D Large episodes in 560 s on an
# H100). Full float32 (no TF32), recorded thresholds.
#   source scripts/gpu_setup.sh && STAGE=multi MAZE=large DD=96,24 \
#     FT=0.030470277182757854 ST=0.05179168783128261 bash scripts/gpu_maze_table.sh "$OUT" rdm dd
# EXTRA adds flags (word-split), e.g. a CPU smoke run: JAX_PLATFORMS=cpu EPISODES=1
#   EXTRA="--config.eval.episode_length=3 --config.eval.seeds=(100,)" ... /tmp/o rdm
set -u
OUT_DIR=${1:?usage: gpu_maze_table.sh OUT_DIR METHOD...}
shift
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
T0=$(date +%s)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
root="results/maze2d-$MAZE" # maze_tables.sh's workdir for the stage
[ "$STAGE" = multi ] && root="results/multi2d-$MAZE"
for m in "$@"; do
  left=$((${BUDGET:-570} - ($(date +%s) - T0)))
  [ "$left" -lt 60 ] && break
  echo "== $m at $(($(date +%s) - T0)) s, $left s left"
  timeout "$left" env METHODS="('$m',)" EPISODES="${EPISODES:-20}" \
    bash scripts/maze_tables.sh "$STAGE" "$MAZE" --name="${NAME:-gpu20}_$m" \
    --config.eval.mode="${MODE:-scheduler}" --config.eval.calibrate=False \
    --config.replan.future_threshold="$FT" --config.replan.scratch_threshold="$ST" \
    ${EXTRA:-} >"/tmp/gpu_$m.log" 2>&1
  echo "rc $?"
  grep -v '^W\|^I1\|warp' "/tmp/gpu_$m.log" | tail -4
done
nvidia-smi --query-gpu=memory.used --format=csv,noheader
tar -czf "$OUT_DIR/gpu_maze.tgz" "$root"/eval/"${NAME:-gpu20}"_* /tmp/gpu_*.log
echo "total $(($(date +%s) - T0)) s"
