#!/usr/bin/env bash
# The stochastic-locomotion table (paper Table 2 analogue) of one planner.
# MJX gym physics, ε = 0.03 (override with --config.eval.epsilon=...), evaluation seeds
# 100–104 × 10 episodes of 1000 steps, map runner. One sweep call runs every method at the
# setting picked on the tuning seeds (results/hopper-medium-expert/sweep/stochastic_budget*):
# RDM and RPDM with one likelihood level (I = {2}) and in-use calibration, DD 16/4 and 8/2,
# Diffuser every 8 steps, SDM at distance 0.2. Extra flags pass through (e.g. --name=...).
#   bash scripts/stochastic_table.sh CHECKPOINT WORKDIR [ENV] [flags...]
set -eu
CK=${1:?usage: stochastic_table.sh CHECKPOINT WORKDIR [ENV] [flags...]}
WD=${2:?}
ENV=${3:-hopper}
shift 3 || shift $#
python -m experiments.sweep --config=experiments/configs/locomotion.py \
  --config.env_name="$ENV" --checkpoint="$CK" --workdir="$WD" --name=stochastic_table \
  --overwrite --config.replan.kl_steps="(2,)" \
  --config.eval.calibration_source=in_use --config.eval.calibration_interval=8 \
  --config.eval.calibration_episodes=2 \
  --config.sweep.seeds="(100,101,102,103,104)" --config.sweep.episodes_per_seed=10 \
  --config.sweep.rdm_quantiles="((0.5,0.9),)" --config.sweep.rpdm_quantiles="((0.8,0.95),)" \
  --config.sweep.dd_intervals="((16,4),(8,2))" --config.sweep.diffuser_intervals="(8,)" \
  --config.sweep.sdm_thresholds="(0.2,)" "$@"
