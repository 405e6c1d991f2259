#!/usr/bin/env bash
# Re-creates the committed results under results/ from the shipped checkpoints (CPU).
#   bash scripts/cpu_results.sh maze      # Maze2D U-Maze tables + budget sweep, Multi2D U-Maze
#   bash scripts/cpu_results.sh hopper    # hopper medium-expert, ε = 0.03: method table
#   bash scripts/cpu_results.sh maze14    # KL separation, budget sweep, 5 × 20 table
#     with the corrected planner (KL_CONTEXT=remaining to use that context; default
#     observed_prefix). New result names: the earlier results stay beside them.
# Each table row's seeds × episodes run in one compiled call per method; times are in
# BUILD_NOTES.md. The checkpoints themselves come from the commands in BUILD_NOTES.md
# ("Planners trained on the CPU").
set -eu
ALL="('rdm','dd','diffuser','sdm','rpdm')"
case "${1:?usage: cpu_results.sh maze|maze14|hopper}" in
  maze)
    ck=rdm_jax/checkpoints/maze2d-umaze
    python -m experiments.evaluate --config=experiments/configs/maze2d.py \
      --workdir=results/maze2d-umaze --checkpoint=$ck --name=table --overwrite \
      --config.eval.methods="$ALL" --config.eval.episodes_per_seed=4
    python -m experiments.evaluate --config=experiments/configs/maze2d.py \
      --workdir=results/maze2d-umaze --checkpoint=$ck --name=table20 --overwrite \
      --config.eval.methods="('rdm','dd','diffuser')" --config.eval.episodes_per_seed=20
    python -m experiments.sweep --config=experiments/configs/maze2d.py \
      --workdir=results/maze2d-umaze --checkpoint=$ck --name=budget --overwrite
    python -m experiments.evaluate --config=experiments/configs/maze2d.py \
      --workdir=results/multi2d-umaze --checkpoint=$ck --name=table --overwrite \
      --config.eval.env_name=multi2d-umaze --config.eval.methods="('rdm','dd','diffuser')" \
      --config.eval.episodes_per_seed=4 --config.eval.log_plans=False
    ;;
  maze14)
    ck=rdm_jax/checkpoints/maze2d-umaze
    cfg="--config=experiments/configs/maze2d.py --workdir=results/maze2d-umaze --checkpoint=$ck"
    ctx="--config.replan.kl_context=${KL_CONTEXT:-observed_prefix}"
    python scripts/kl_separation.py --episodes=32
    # Budget sweep on the tuning seeds: RDM over quantile pairs × N_f, DD and Diffuser over
    # intervals (DD 16/4 and Diffuser 16 reach ~5,000-9,000 steps per episode).
    python -m experiments.sweep $cfg --name=budget_i14 --overwrite $ctx \
      --config.sweep.rdm_n_future="(40,80)" \
      --config.sweep.dd_intervals="((16,4),(32,8),(64,16),(128,32))" \
      --config.sweep.diffuser_intervals="(0,16,32,64)"
    # RDM points calibrated on plans in use (episodes replanning every 16 steps) instead of
    # fresh plans.
    python -m experiments.sweep $cfg --name=budget_i14_inuse16 --overwrite $ctx \
      --config.eval.calibration_source=in_use --config.eval.calibration_interval=16 \
      --config.sweep.rdm_n_future="(40,80)" \
      --config.sweep.dd_intervals="()" --config.sweep.diffuser_intervals="()"
    # Ablation of Algorithm 1's periodic scratch plan (RDM points only).
    python -m experiments.sweep $cfg --name=budget_i14_periodic --overwrite $ctx \
      --config.sweep.rdm_periodic_scratch="(True,False)" \
      --config.sweep.dd_intervals="()" --config.sweep.diffuser_intervals="()"
    # The 5 × 20 table on the evaluation seeds (set the quantiles / N_f / DD intervals the
    # sweep picked with --config.eval.future_quantile=..., --config.replan.n_future=...).
    python -m experiments.evaluate $cfg --name=table20_i14 --overwrite $ctx \
      --config.eval.methods="('rdm','dd','diffuser')" --config.eval.episodes_per_seed=20
    ;;
  hopper)
    ck=rdm_jax/checkpoints/hopper-medium-expert
    python -m experiments.evaluate --config=experiments/configs/locomotion.py \
      --workdir=results/hopper-medium-expert --checkpoint=$ck --name=table --overwrite \
      --config.eval.methods="$ALL"
    ;;
  *)
    echo "unknown target $1; expected maze, maze14 or hopper" >&2
    exit 2
    ;;
esac
