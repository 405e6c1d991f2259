#!/usr/bin/env bash
# Locomotion planners on one GPU, in two calls of < 10 min each: the locomotion datasets are
# generated on the host CPU and their planners (the CPU recipe of experiments/configs/
# locomotion.py) train on the GPU in a background process session that outlives the first
# call; the second call, made at once (the machine stays warm ~30 s), waits for them and
# returns float16 exports of up to four kept steps per planner (tars of two, <dataset>_<k>.tar).
# Manipulation demos (DATASET = <task>-demos) are not generated there: copy them and their
# cards into .gpudata/ (ignored; name it in carry) and they train with configs/manipulation.py.
#   source scripts/gpu_setup.sh && bash scripts/gpu_locomotion.sh start "$OUT" DATASET...
#   source scripts/gpu_setup.sh && bash scripts/gpu_locomotion.sh finish "$OUT" DATASET...
# Env: TRAIN_END (s after `start` when training stops; default 1100), CALL_S (how long each
# call waits; default 570), DATA_STEPS (dataset size for a smoke test; default D4RL's),
# TRAIN_FLAGS (extra train.py flags, e.g. --config.train.num_steps=60000), HOLD (1: training
# waits until $W/hold is removed, so another GPU job can time the card alone while the data
# is generated), DATA_CPUS (taskset list for the dataset generators), EXPORT_ALL (1: export
# every kept step, not four), SCORE_SEEDS (e.g. "(300,301,302,303,304,305)": score every
# export on the host CPU as scripts/score_along_training.sh does, native physics, one
# process per step, summaries in the logs tar), W (work folder; default /tmp/rdm, a second
# one lets the same dataset train under other TRAIN_FLAGS), KEEP (kept-step period; 20000),
# RETURN_TOP (with SCORE_SEEDS, how many best-scored exports come back; default 2).
set -u
PHASE=${1:?usage: gpu_locomotion.sh start|finish OUT_DIR DATASET...}
OUT_DIR=${2:?}
shift 2
W=${W:-/tmp/rdm}
CALL_S=${CALL_S:-570}
T_CALL=$(date +%s)
mkdir -p "$W/logs" "$W/data" "$W/export" "$OUT_DIR"
export PYTHONUNBUFFERED=1

one_dataset() { # generate (or copy), train until TRAIN_END, export up to 4 kept steps
  local ds=$1 env=${1%%-*} config=experiments/configs/locomotion.py
  case "$ds" in *-demos) env=${ds%-demos} config=experiments/configs/manipulation.py ;; esac
  if [ -f ".gpudata/$ds.hdf5" ]; then # carried from the CPU (manipulation demos)
    cp ".gpudata/$ds.hdf5" ".gpudata/$ds.hdf5.card.json" "$W/data/" || return 1
  else
    JAX_PLATFORMS=cpu ${DATA_CPUS:+taskset -c $DATA_CPUS} python experiments/make_dataset.py --dataset="$ds" --num_envs=64 \
      ${DATA_STEPS:+--num_steps=$DATA_STEPS} --out="$W/data/$ds.hdf5" \
      >"$W/logs/data_$ds.log" 2>&1 || return 1
  fi
  while [ -f "$W/hold" ]; do sleep 5; done
  local left=$(($(cat "$W/t0") + TRAIN_END - $(date +%s)))
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.25 python -m experiments.train \
    --config="$config" --config.env_name="$env" \
    --config.dataset="$W/data/$ds.hdf5" --workdir="$W/wd/$ds" ${TRAIN_FLAGS:-} \
    --config.train.keep_period="${KEEP:-20000}" --max_wall_s="$left" >"$W/logs/train_$ds.log" 2>&1
  local steps
  steps=$(ls "$W/wd/$ds/checkpoints" | grep -E '^[0-9]+$' | sort -n | python -c "
import sys
s = [int(x) for x in sys.stdin.read().split()]
k = [x for x in s if x % ${KEEP:-20000} == 0 and x >= 40000] or s
pick = sorted({k[round(i * (len(k) - 1) / 3)] for i in range(4)} | {s[-1]})[-4:]
print(*(sorted(set(k) | {s[-1]}) if '${EXPORT_ALL:-0}' == '1' else pick))")
  # On the GPU: orbax refuses to restore a GPU-saved training checkpoint under
  # JAX_PLATFORMS=cpu ("Topology mismatch"); the float16 exports load anywhere.
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.05 python -c "from rdm_jax import checkpoint as c
for st in '$steps'.split():
    c.export_planner('$W/wd/$ds', '$W/export/$ds/' + st, step=int(st), dtype='float16')" \
    >>"$W/logs/export_$ds.log" 2>&1
  if [ -n "${SCORE_SEEDS:-}" ]; then
    for st in $steps; do
      JAX_PLATFORMS=cpu python -m experiments.evaluate --config="$config" --config.env_name="$env" \
        --checkpoint="$W/export/$ds/$st" --workdir="$W/score/$ds/$st" --name=along --overwrite \
        --config.eval.methods="('diffuser',)" --config.methods.diffuser.scratch_interval=8 \
        --config.eval.epsilon=0 --config.eval.calibrate=False --config.eval.seeds="$SCORE_SEEDS" \
        --config.eval.episodes_per_seed=1 --config.env_kwargs.backend=native \
        >"$W/logs/score_${ds}_$st.log" 2>&1 &
    done
    wait
    mkdir -p "$W/logs/score/$ds"
    for st in $steps; do
      cp "$W/score/$ds/$st/eval/along/summary.json" "$W/logs/score/$ds/$st.json" 2>/dev/null
    done
  fi
  touch "$W/done_$ds"
}

if [ "$PHASE" = start ]; then
  TRAIN_END=${TRAIN_END:-1100}
  date +%s >"$W/t0"
  [ "${HOLD:-0}" = 1 ] && touch "$W/hold"
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$W/logs/gpu.txt"
  export TRAIN_END W
  export -f one_dataset
  for ds in "$@"; do
    setsid nohup bash -c "one_dataset $ds" >"$W/logs/pipeline_$ds.log" 2>&1 </dev/null &
  done
fi

# Both phases: wait (at most CALL_S) for every dataset's exports, then report.
while [ $(($(date +%s) - T_CALL)) -lt "$CALL_S" ]; do
  all=1
  for ds in "$@"; do [ -f "$W/done_$ds" ] || all=0; done
  [ $all = 1 ] && break
  sleep 10
done
for ds in "$@"; do
  cp "$W/data/$ds.hdf5.card.json" "$W/logs/" 2>/dev/null
  cp "$W/wd/$ds/train_history.json" "$W/logs/train_history_$ds.json" 2>/dev/null
  if [ -f "$W/done_$ds" ]; then
    mapfile -t st < <(ls "$W/export/$ds" | sort -n)
    if [ -n "$(ls "$W/logs/score/$ds" 2>/dev/null)" ]; then # the RETURN_TOP best-scored steps
      mapfile -t st < <(python3 -c "
import json, os, sys
d = sys.argv[1]
s = {f[:-5]: json.load(open(os.path.join(d, f)))[0]['normalized_score_mean'] for f in os.listdir(d)}
print(*sorted(s, key=s.get, reverse=True)[:${RETURN_TOP:-2}], sep='\\n')" "$W/logs/score/$ds")
    fi
    # Two exports (~9 MB) per tar: a returned file must stay under ~11 MB.
    part=0
    for ((i = 0; i < ${#st[@]}; i += 2)); do
      tar -C "$W/export/$ds" -cf "$OUT_DIR/${ds}_$((part++)).tar" "${st[@]:i:2}"
    done
  fi
done
tar -C "$W" -czf "$OUT_DIR/logs.tgz" logs
for f in "$W"/logs/*.log; do echo "== $f"; grep -v "^W\|absl\|tpu\|warp" "$f" | tail -3; done
nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader
echo "call took $(($(date +%s) - T_CALL)) s; since start $(($(date +%s) - $(cat "$W/t0"))) s"
ls -la "$OUT_DIR"
