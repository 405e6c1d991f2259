#!/usr/bin/env bash
# XLA:CPU flags on the recipe's real train step (core 1; core 0 runs one evaluation).
cd "$(dirname "$0")/../../.."
export PYTHONPATH=$PWD
MLP='{"architecture":"mlp","horizon":32,"n_diffusion_steps":20,"predict_epsilon":false,"dim":32}'
for rep in 1 2; do
for FLAG in "" "--xla_cpu_use_onednn=true" "--xla_cpu_use_xnnpack=true" "--xla_cpu_enable_fast_math=true"; do
  echo "=== rep $rep flag [$FLAG]"
  XLA_FLAGS="$FLAG" python benchmarks/bench_training.py --config=rdm_locomotion --model="$MLP" \
    --batch=64 --steps_per_call=10 --inv_pairs=256 --steps=1000 --chunks=3 --json=results/benchmarks/xla_flags_s5/s5_rep${rep}_${FLAG//[^a-z]/}.json 2>&1 | grep -v "^I1215\|^W1215" | tail -2
done; done
