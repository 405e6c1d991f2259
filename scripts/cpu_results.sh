#!/usr/bin/env bash
# Re-creates the committed results under results/ from the shipped checkpoints (CPU).
#   bash scripts/cpu_results.sh maze      # Maze2D U-Maze tables + budget sweep, Multi2D U-Maze
#   bash scripts/cpu_results.sh hopper    # hopper medium-expert, ε = 0.03: method table
# Each table row's seeds × episodes run in one compiled call per method; times are in
# BUILD_NOTES.md. The checkpoints themselves come from the commands in BUILD_NOTES.md
# ("Planners trained on the CPU").
set -eu
ALL="('rdm','dd','diffuser','sdm','rpdm')"
case "${1:?usage: cpu_results.sh maze|hopper}" in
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
  hopper)
    ck=rdm_jax/checkpoints/hopper-medium-expert
    python -m experiments.evaluate --config=experiments/configs/locomotion.py \
      --workdir=results/hopper-medium-expert --checkpoint=$ck --name=table --overwrite \
      --config.eval.methods="$ALL"
    ;;
  *)
    echo "unknown target $1; expected maze or hopper" >&2
    exit 2
    ;;
esac
