#!/usr/bin/env bash
# Reference-protocol maze tables on one GPU (scripts/maze_reference_tables.sh, 5 seeds x
# EPISODES, scheduler runner, full float32): each JOB is one experiments.evaluate process,
# PAR of them side by side on the GPU, each stopped when the call's BUDGET runs out. A job's
# folder is packed as soon as it finishes, so a call cut short keeps what ended; at the end
# every piece and log goes into one OUT_DIR/all.tar (the device returns only a few files).
#   source scripts/gpu_setup.sh && BUDGET=560 bash scripts/gpu_maze_reference.sh "$OUT" \
#     table:medium:dd,diffuser table:medium:diffuser@64 multi:large:dd,diffuser
# JOB = STAGE:MAZE:METHODS[@INTERVAL]; METHODS comma-separated; @INTERVAL runs Diffuser from
# scratch every INTERVAL steps (name suffix _diffuser<INTERVAL>). DD runs at H/2 / H/8. RDM
# and RPDM take their thresholds from the environment (FT_<maze>, ST_<maze>, e.g.
# FT_large=0.48 ST_large=1.1) or, unset, calibrate on plans in use. NAME (default
# reference_table_s5x20) names the folders; EXTRA (word-split) adds flags to every job, e.g.
# a CPU smoke run: JAX_PLATFORMS=cpu EPISODES=1 EXTRA="--config.eval.episode_length=3".
set -u
OUT_DIR=${1:?usage: gpu_maze_reference.sh OUT_DIR JOB...}
shift
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
# Side-by-side processes share one GPU: JAX would preallocate 75 % of it in each.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.2}
T0=$(date +%s)
BUDGET=${BUDGET:-560}
PAR=${PAR:-4}
NAME=${NAME:-reference_table_s5x20}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
mkdir -p /tmp/rdm_logs

declare -A H=([umaze]=128 [medium]=256 [large]=384)
declare -A CK=([umaze]=rdm_jax/checkpoints/maze2d-umaze-reference-dim32
  [medium]=rdm_jax/checkpoints/maze2d-medium-reference
  [large]=rdm_jax/checkpoints/maze2d-large-reference)

run_job() { # STAGE:MAZE:METHODS[@INTERVAL]
  local stage maze methods interval name root h
  IFS=: read -r stage maze methods <<<"$1"
  interval=${methods#*@}
  [ "$interval" = "$methods" ] && interval=""
  methods=${methods%@*}
  h=${H[$maze]}
  name=$NAME
  local args=(--config.replan.goal_timing=kept --config.eval.mode=scheduler)
  if [ -n "$interval" ]; then
    name="${NAME}_diffuser$interval"
    args+=(--config.methods.diffuser.scratch_interval="$interval")
  fi
  [[ ",$methods," == *,rdm,* || ",$methods," == *,rpdm,* ]] || args+=(--config.eval.calibrate=False)
  local ft="FT_$maze" st="ST_$maze"
  if [ -n "${!ft:-}" ]; then
    args+=(--config.eval.calibrate=False --config.replan.future_threshold="${!ft}"
      --config.replan.scratch_threshold="${!st}")
  else
    args+=(--config.eval.calibration_source=in_use)
  fi
  [ -z "$interval" ] && name="${name}_${methods//,/_}"
  root="results/maze2d-$maze"
  [ "$stage" = multi ] && root="results/multi2d-$maze"
  local left=$((BUDGET - ($(date +%s) - T0) - 15))
  [ "$left" -lt 60 ] && { echo "skip $1: $left s left"; return; }
  local log="/tmp/rdm_logs/${stage}_${maze}_${name}.log"
  echo "start $1 at $(($(date +%s) - T0)) s"
  timeout "$left" env CKPT="${CK[$maze]}" EPISODES="${EPISODES:-20}" DD="$((h / 2)),$((h / 8))" \
    METHODS="('${methods//,/\',\'}',)" bash scripts/maze_reference_tables.sh "$stage" "$maze" \
    "${args[@]}" --name="$name" ${EXTRA:-} >"$log" 2>&1
  local rc=$?
  echo "end $1 at $(($(date +%s) - T0)) s, rc $rc"
  grep -v '^W\|^I1\|warp' "$log" | tail -3
  [ -d "$root/eval/$name" ] && tar -czf "$OUT_DIR/${stage}_${maze}_${name}.tgz" \
    --exclude=tensorboard --exclude=logs "$root/eval/$name" "$log"
}

running=0
for j in "$@"; do
  run_job "$j" &
  running=$((running + 1))
  if [ "$running" -ge "$PAR" ]; then
    wait -n
    running=$((running - 1))
  fi
done
wait
cp /tmp/rdm_logs/*.log "$OUT_DIR/" 2>/dev/null
(cd "$OUT_DIR" && tar -cf all.tar --remove-files -- *.tgz *.log 2>/dev/null)
nvidia-smi --query-gpu=memory.used --format=csv,noheader 2>/dev/null
echo "total $(($(date +%s) - T0)) s"
