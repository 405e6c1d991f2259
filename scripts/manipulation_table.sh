#!/usr/bin/env bash
# The manipulation success-rate table of one task on the 2-core CPU.
#   bash scripts/manipulation_table.sh data TASK    # demonstrations -> $DATA/TASK-demos.hdf5
#   bash scripts/manipulation_table.sh train TASK   # planner -> $WD/TASK, exported (float16) to
#                                                   # rdm_jax/checkpoints/TASK
#   bash scripts/manipulation_table.sh table TASK   # every setting, clean and disturbed, on the
#                                                   # evaluation seeds -> results/manipulation/TASK/
#   bash scripts/manipulation_table.sh media TASK   # video + KL curve of one disturbed RDM episode
# TASK: open-box | close-box | close-fridge. Env: DATA (default data), WD (default workdir),
# EPISODES (per seed, default 4; the committed tables used 2), STEPS (train steps, default 24000), DISTURBANCES (default
# "none both"). Extra arguments pass through to experiments.train / experiments.sweep.
# The table is a sweep on the evaluation seeds 100-104 (no point is picked by its score):
# RDM at two calibration quantile pairs, DD at three interval pairs, Diffuser open loop and
# every 32 steps, SDM, RPDM (see BUILD_NOTES.md, "Manipulation planners and table").
set -eu
STAGE=${1:?usage: manipulation_table.sh data|train|table|media TASK}
TASK=${2:?}
shift 2
case "$TASK" in
  open-box | close-box | close-fridge) ;;
  *) echo "unknown task $TASK; expected open-box, close-box or close-fridge" >&2; exit 2 ;;
esac
DATA=${DATA:-data}
WD=${WD:-workdir}
CKPT=rdm_jax/checkpoints/$TASK
OUT=results/manipulation/$TASK
# The trained planners live in git history (the tree stays small enough to copy whole).
if [ "$STAGE" = table ] || [ "$STAGE" = media ]; then
  [ -d "$CKPT" ] || { echo "$CKPT is not in the tree; restore it with: $(python -c "from rdm_jax.checkpoint import history_hint; print(history_hint('$CKPT'))")" >&2; exit 2; }
fi
cfg=(--config=experiments/configs/manipulation.py --config.env_name="$TASK")
case "$STAGE" in
  data)
    noise=()
    # close-fridge's fork grasp never fails at the default grasp-point noise (0.008 m).
    [ "$TASK" = close-fridge ] && noise=(--waypoint_noise=0.02)
    python experiments/make_dataset.py --dataset="$TASK-demos" "${noise[@]}" \
      --out="$DATA/$TASK-demos.hdf5" ;;
  train)
    python -m experiments.train "${cfg[@]}" --config.dataset="$DATA/$TASK-demos.hdf5" \
      --workdir="$WD/$TASK" --config.train.num_steps="${STEPS:-24000}" \
      --export_dir="$CKPT" --export_dtype=float16 "$@" ;;
  table)
    for d in ${DISTURBANCES:-none both}; do
      name=clean
      [ "$d" != none ] && name=disturbed
      python -m experiments.sweep "${cfg[@]}" --checkpoint="$CKPT" --workdir="$OUT" \
        --name="$name" --overwrite --config.eval.disturbance="$d" \
        --config.sweep.seeds="(100,101,102,103,104)" \
        --config.sweep.episodes_per_seed="${EPISODES:-4}" --config.sweep.log_plans=False \
        --config.sweep.rdm_quantiles="${RDM_Q:-((0.8,0.95),(0.9,0.99))}" \
        --config.sweep.rpdm_quantiles="${RPDM_Q:-((0.8,0.95),)}" \
        --config.sweep.dd_intervals="${DD_I:-((32,8),(16,4),(0,16))}" \
        --config.sweep.diffuser_intervals="(0,32)" \
        --config.sweep.sdm_thresholds="${SDM_T:-(0.6,)}" --tensorboard=False "$@"
      python -m experiments.plot --results="$OUT/sweep/$name"
      python -m experiments.report --results="$OUT/sweep/$name"
    done ;;
  media)
    res=$OUT/sweep/disturbed
    # SETTING (default: the last RDM point, quantiles (0.9, 0.99), the one at DD's budget).
    setting=${SETTING:-$(python -c "import json; print([s for s in json.load(open('$res/meta.json'))['settings'] if s.startswith('rdm-')][-1])")}
    python -m experiments.video --results="$res" --setting="$setting" --episode=0 "$@" ;;
  *) echo "unknown stage $STAGE; expected data, train, table or media" >&2; exit 2 ;;
esac
