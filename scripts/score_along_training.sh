#!/usr/bin/env bash
# Closed-loop score of every kept checkpoint of a training workdir: exports each
# step (float32) to OUT/export/<step>, then evaluates it deterministically (ε = 0, MJX gym
# physics) with a plan from scratch every 8 steps on SEEDS × 1 episode, results in
# OUT/<step>/eval/along/. Steps already scored are skipped, so it can be rerun as training
# goes on. `--train.keep_period` makes a run keep the checkpoints this needs. WORKDIR may also
# be a folder of exports named by step (<step>/, as scripts/gpu_locomotion.sh returns them).
#   bash scripts/score_along_training.sh WORKDIR OUT ENV [SEEDS] [flags...]
set -eu
WD=${1:?usage: score_along_training.sh WORKDIR OUT ENV [SEEDS] [flags...]}
OUT=${2:?}
ENV=${3:?}
SEEDS=${4:-(300,301,302)}
shift 4 || shift $#
CK=$WD/checkpoints
[ -d "$CK" ] || CK=$WD # a folder of exports
for STEP in $(ls "$CK" | grep -E '^[0-9]+$' | sort -n); do
  [ -f "$OUT/$STEP/eval/along/summary.json" ] && continue
  EXPORT=$WD/$STEP
  if [ "$CK" != "$WD" ]; then
    EXPORT=$OUT/export/$STEP
    python -c "from rdm_jax import checkpoint as c; c.export_planner('$WD', '$EXPORT', step=$STEP)"
  fi
  python -m experiments.evaluate --config=experiments/configs/locomotion.py \
    --config.env_name="$ENV" --checkpoint="$EXPORT" --workdir="$OUT/$STEP" \
    --name=along --overwrite --config.eval.methods="('diffuser',)" \
    --config.methods.diffuser.scratch_interval=8 --config.eval.epsilon=0 \
    --config.eval.calibrate=False --config.eval.seeds="$SEEDS" \
    --config.eval.episodes_per_seed=1 "$@"
done
python - "$OUT" <<'PY'
import glob, json, os, sys
rows = []
for f in glob.glob(os.path.join(sys.argv[1], "*", "eval", "along", "summary.json")):
    step = int(f.split(os.sep)[-4])
    r = json.load(open(f))[0]
    rows.append((step, r["normalized_score_mean"], r["normalized_score_se"], r["length_mean"]))
for step, m, se, n in sorted(rows):
    print(f"step {step:8d}  score {m:6.1f} ± {se:4.1f}  length {n:6.1f}")
PY
