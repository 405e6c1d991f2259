#!/usr/bin/env bash
# The CPU-recipe study: candidate planners for hopper-medium-expert, each trained
# for the same wall budget on one core, exported, then scored in closed loop by
# scripts/recipe_eval.sh. Usage:
#   taskset -c 1 bash scripts/recipe_study.sh DATASET WORKROOT BUDGET_S NAME...
# Candidates are named below; each line is the experiments.train overrides of one.
set -u
DATA=${1:?usage: recipe_study.sh DATASET WORKROOT BUDGET_S NAME...}
ROOT=${2:?}
BUDGET=${3:?}
shift 3
common=(--config=experiments/configs/locomotion.py --config.dataset="$DATA"
  --config.train.num_steps=10000000 --config.train.log_every=100
  --config.train.save_every=2000)
# Diffuser-locomotion-like: short horizon, few steps, τ⁰-prediction.
x0_h32=(--config.model.horizon=32 --config.model.n_diffusion_steps=20
  --config.model.predict_epsilon=False)
declare -A CAND=(
  [unet32_h32_x0]="--config.model.dim=32 --config.model.dim_mults=(1,2,4) --config.train.batch_size=32 ${x0_h32[*]}"
  [unet32_h32_eps]="--config.model.dim=32 --config.model.dim_mults=(1,2,4) --config.train.batch_size=32 --config.model.horizon=32 --config.model.n_diffusion_steps=20"
  [mlp512_h32_x0]="--config.model.architecture=mlp --config.train.batch_size=64 --config.train.inv_pairs=256 --config.train.steps_per_call=10 ${x0_h32[*]}"
  [mlp512_h16_x0]="--config.model.architecture=mlp --config.train.batch_size=64 --config.train.inv_pairs=256 --config.train.steps_per_call=10 --config.model.horizon=16 --config.model.n_diffusion_steps=20 --config.model.predict_epsilon=False"
  [mlp512_h32_eps]="--config.model.architecture=mlp --config.train.batch_size=64 --config.train.inv_pairs=256 --config.train.steps_per_call=10 --config.model.horizon=32 --config.model.n_diffusion_steps=20"
  [mlp1024_h32_x0]="--config.model.architecture=mlp --config.model.mlp_width=1024 --config.train.batch_size=64 --config.train.inv_pairs=256 --config.train.steps_per_call=10 ${x0_h32[*]}"
  [mlp512_h32_x0_lr1e3]="--config.model.architecture=mlp --config.train.learning_rate=1e-3 --config.train.batch_size=64 --config.train.inv_pairs=256 --config.train.steps_per_call=10 ${x0_h32[*]}"
  [unet16_h64_eps]="--config.model.dim=16 --config.model.dim_mults=(1,2,4) --config.train.batch_size=32"
)
for name in "$@"; do
  [ -n "${CAND[$name]+x}" ] || { echo "unknown candidate $name; known: ${!CAND[*]}"; exit 2; }
  # shellcheck disable=SC2086
  python -m experiments.train "${common[@]}" ${CAND[$name]} --workdir="$ROOT/$name" \
    --max_wall_s="$BUDGET" --export_dir="$ROOT/export/$name" >"$ROOT/$name.log" 2>&1
  echo "$name done: $(grep -o 'step [0-9]*/[0-9]* loss [0-9.]*' "$ROOT/$name.log" | tail -1)"
done
