#!/usr/bin/env bash
# Maze2D / Multi2D by the reference protocol (experiments/configs/maze2d_reference.py holds
# every setting; this only names the stage, the layout and the planner).
#   bash scripts/maze_reference_tables.sh sweep umaze    # tuning seeds 200-204 x 2
#   DD=64,16 bash scripts/maze_reference_tables.sh table umaze   # seeds 100-104 x 20
#   DD=64,16 bash scripts/maze_reference_tables.sh multi umaze   # Multi2D, same planner
# METHODS (default rdm, dd, diffuser, sdm, rpdm), EPISODES (default 20), CKPT (default
# rdm_jax/checkpoints/maze2d-<maze>-reference); the rest passes to experiments.evaluate /
# experiments.sweep (e.g. --name=..., --config.methods.diffuser.scratch_interval=32).
set -eu
STAGE=${1:?usage: maze_reference_tables.sh sweep|table|multi umaze|medium|large}
MAZE=${2:?}
shift 2
cfg=(--config="experiments/configs/maze2d_reference.py:$MAZE"
  --checkpoint="${CKPT:-rdm_jax/checkpoints/maze2d-$MAZE-reference}" --overwrite)
case "$STAGE" in
  sweep) python -m experiments.sweep "${cfg[@]}" --workdir="results/maze2d-$MAZE" \
    --name=reference_budget "$@" ;;
  table | multi)
    dd=${DD:?DD=scratch,future: the sweep's DD point nearest RDM's budget}
    root="results/maze2d-$MAZE"
    [ "$STAGE" = multi ] && root="results/multi2d-$MAZE" &&
      cfg+=(--config.eval.env_name="multi2d-$MAZE")
    python -m experiments.evaluate "${cfg[@]}" --workdir="$root" --name=reference_table \
      --config.eval.methods="${METHODS:-('rdm','dd','diffuser','sdm','rpdm')}" \
      --config.methods.dd.scratch_interval="${dd%,*}" \
      --config.methods.dd.future_interval="${dd#*,}" \
      --config.eval.episodes_per_seed="${EPISODES:-20}" "$@" ;;
  *) echo "unknown stage $STAGE; expected sweep, table or multi" >&2; exit 2 ;;
esac
