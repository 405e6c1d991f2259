#!/usr/bin/env bash
# The ε sweep (paper Fig. 6 style): RDM vs DD at matched budget for ε ∈ {0, 0.05,
# 0.1} (ε = 0.03 is scripts/stochastic_table.sh's run), evaluation seeds 100–104 × EPISODES
# episodes, same settings as the table. Then `python scripts/epsilon_plot.py WORKDIR`.
#   bash scripts/epsilon_sweep.sh CHECKPOINT WORKDIR [ENV] [EPISODES] [flags...]
set -eu
CK=${1:?usage: epsilon_sweep.sh CHECKPOINT WORKDIR [ENV] [EPISODES] [flags...]}
WD=${2:?}
ENV=${3:-hopper}
EPISODES=${4:-4}
shift 4 || shift $#
for EPS in 0 0.05 0.1; do
  python -m experiments.sweep --config=experiments/configs/locomotion.py \
    --config.env_name="$ENV" --checkpoint="$CK" --workdir="$WD" --name="stochastic_eps$EPS" \
    --overwrite --config.eval.epsilon="$EPS" --config.replan.kl_steps="(2,)" \
    --config.eval.calibration_source=in_use --config.eval.calibration_interval=8 \
    --config.eval.calibration_episodes=2 \
    --config.sweep.seeds="(100,101,102,103,104)" --config.sweep.episodes_per_seed="$EPISODES" \
    --config.sweep.rdm_quantiles="((0.5,0.9),)" --config.sweep.dd_intervals="((16,4),(8,2))" \
    --config.sweep.diffuser_intervals="()" "$@"
done
