#!/usr/bin/env bash
# Maze2D U-Maze / Medium / Large: budget sweep on the tuning seeds, then the table
# on the evaluation seeds, for a shipped maze planner (CPU; scaled down: see BUILD_NOTES.md).
#   bash scripts/maze_tables.sh sweep medium   # tuning seeds 200-204 x 1
#   DD=64,16 bash scripts/maze_tables.sh table medium   # seeds 100-104 x EPISODES (default 2)
#   DD=64,16 bash scripts/maze_tables.sh multi medium   # the same table on Multi2D (goal
#                                                       # resampled per episode, same planner)
# METHODS overrides the table's methods (e.g. "('sdm',)" with --name=table_sdm): SDM and RPDM
# repair on many steps, 3.2 and 5.3 min per Medium episode on one Xeon core (2026-12).
# DD intervals scale with the horizon: H/4 / H/16 and H/2 / H/8 (U-Maze's 32/8 and 64/16).
set -eu
STAGE=${1:?usage: maze_tables.sh sweep|table|multi umaze|medium|large}
MAZE=${2:?}
shift 2 # the rest passes through to experiments.evaluate / sweep
case "$MAZE" in
  umaze) H=128 ;;
  medium) H=256 ;;
  large) H=384 ;;
  *) echo "unknown maze $MAZE; expected umaze, medium or large" >&2; exit 2 ;;
esac
q=$((H / 4)); e=$((H / 16)); h2=$((H / 2)); e2=$((H / 8))
ckpt="rdm_jax/checkpoints/maze2d-$MAZE"
# The v1 Medium / Large planners live in git history, not in the tree.
[ -d "$ckpt" ] || { echo "$ckpt is not in the tree; restore it with: $(python -c "from rdm_jax.checkpoint import history_hint; print(history_hint('$ckpt'))")" >&2; exit 2; }
cfg=(--config=experiments/configs/maze2d.py --config.env_name="maze2d-$MAZE"
  --checkpoint="$ckpt" --overwrite)
if [ "$STAGE" = multi ]; then
  cfg+=(--workdir="results/multi2d-$MAZE" --config.eval.env_name="multi2d-$MAZE")
else
  cfg+=(--workdir="results/maze2d-$MAZE")
fi
if [ "$STAGE" = sweep ]; then
  python -m experiments.sweep "${cfg[@]}" --name=budget --config.sweep.episodes_per_seed=1 \
    --config.sweep.rdm_quantiles="((0.5,0.9),(0.9,0.99))" \
    --config.sweep.dd_intervals="(($q,$e),($h2,$e2))" \
    --config.sweep.diffuser_intervals="(0,$q)" "$@"
else
  dd=${DD:-$q,$e}
  python -m experiments.evaluate "${cfg[@]}" --name=table \
    --config.eval.methods="${METHODS:-('rdm','dd','diffuser')}" \
    --config.methods.dd.scratch_interval="${dd%,*}" --config.methods.dd.future_interval="${dd#*,}" \
    --config.eval.episodes_per_seed="${EPISODES:-2}" "$@"
fi
