#!/usr/bin/env bash
# Closed-loop score of recipe-study candidates: deterministic MJX gym-physics
# Hopper (ε = 0), 1000-step episodes on fixed seeds, two replanning settings of the same
# planner: "dd" = plan from scratch at every step (the planner as a policy) and "diffuser"
# = plan from scratch every 8 steps (open loop in between). Usage:
#   taskset -c 0 bash scripts/recipe_eval.sh EXPORT_DIR OUT_WORKDIR [SEEDS] [ENV]
set -u
EXPORT=${1:?usage: recipe_eval.sh EXPORT_DIR OUT_WORKDIR [SEEDS] [ENV]}
OUT=${2:?}
SEEDS=${3:-(300,301,302)}
ENV=${4:-hopper}
N=$(python -c "import sys; from rdm_jax import checkpoint as c
print(c.load_checkpoint(sys.argv[1]).config.n_diffusion_steps)" "$EXPORT" 2>/dev/null | tail -1)
python -m experiments.evaluate --config=experiments/configs/locomotion.py \
  --config.env_name="$ENV" --checkpoint="$EXPORT" --workdir="$OUT" --name=closed_loop --overwrite \
  --config.eval.methods="('dd','diffuser')" --config.methods.dd.scratch_interval=1 \
  --config.methods.dd.future_interval=0 --config.methods.diffuser.scratch_interval=8 \
  --config.eval.epsilon=0 --config.eval.calibrate=False --config.eval.seeds="$SEEDS" \
  --config.eval.episodes_per_seed=1 --config.replan.n_scratch="$N" \
  --config.replan.n_future="$((N / 5))" --config.replan.n_past="$((N / 5))" \
  --config.replan.kl_steps="($((N / 10 > 2 ? N / 10 : 2)),)"
