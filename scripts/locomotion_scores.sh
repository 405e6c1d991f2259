#!/usr/bin/env bash
# Deterministic scores of a locomotion planner: ε = 0, MJX gym physics,
# 5 seeds × 10 episodes of 1000 steps, two fixed-interval replanning settings:
# "diffuser" = a plan from scratch every 8 steps (open loop in between) and "dd" = the
# config's DD intervals (scratch every 16, future-context repair every 4).
#   bash scripts/locomotion_scores.sh CHECKPOINT WORKDIR [ENV] [extra evaluate flags...]
set -eu
CK=${1:?usage: locomotion_scores.sh CHECKPOINT WORKDIR [ENV] [flags...]}
WD=${2:?}
ENV=${3:-hopper}
shift 3 || shift $#
python -m experiments.evaluate --config=experiments/configs/locomotion.py \
  --config.env_name="$ENV" --checkpoint="$CK" --workdir="$WD" --name=deterministic \
  --overwrite --config.eval.methods="('diffuser','dd')" \
  --config.methods.diffuser.scratch_interval=8 --config.eval.epsilon=0 \
  --config.eval.calibrate=False --config.eval.episodes_per_seed=10 "$@"
