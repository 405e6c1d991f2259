#!/usr/bin/env bash
# Whole RDM episodes: our closed loop (bench_runners.py, lax.map and the scheduler) and the
# PyTorch reference loop (benchmarks/reference_loop.py), on one core, interleaved per round
# (ours batch 1, reference 1 episode, ours batch 64, reference 64 episodes one after another).
#   bash scripts/reference_loop_side_by_side.sh [out]
# TORCH_PYTHON: an interpreter with torch, numpy, gymnasium and mujoco (default
# .venv-torch/bin/python); CORE: the core to pin to (default 1); ROUNDS (default 3);
# STEPS: env steps per episode, episodes end earlier on a fall (default 200); BACKEND: our
# physics backend (default native_batched; native_ffi needs a C++ compiler).
# Writes ours_b{1,64}_r<r>.json, reference_b{1,64}_r<r>.json, summary.json, TABLE.md and
# meta.json into out (the runs' logs go to a temporary folder). ~12 min on a 2-core EPYC.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # this checkout's rdm_jax, not an install's
out="${1:-results/benchmarks/cpu/$(date -u +%Y-%m-%d)-reference-loop}"
tp="${TORCH_PYTHON:-.venv-torch/bin/python}"
core="${CORE:-1}"
steps="${STEPS:-200}"
mkdir -p "$out"
logs="$(mktemp -d)"
ck=rdm_jax/checkpoints/hopper-medium-expert
set_=results/hopper-medium-expert/sweep/stochastic_table/meta.json:rdm-f0.122-s0.282
weights="$logs/weights.npz"
python benchmarks/reference_loop_dump.py --checkpoint="$ck" --out="$weights"
ours=(taskset -c "$core" python benchmarks/bench_runners.py --checkpoint="$ck" --setting="$set_"
  --backend="${BACKEND:-native_batched}" --runners=map,scheduler --steps="$steps" --threads=1)
ref=(taskset -c "$core" "$tp" benchmarks/reference_loop.py --weights="$weights" --setting="$set_"
  --steps="$steps" --threads=1)
for r in $(seq 1 "${ROUNDS:-3}"); do
  "${ours[@]}" --batch=1 --repeats=5 --json="$out/ours_b1_r$r.json" >"$logs/ours_b1_r$r.log" 2>&1
  "${ref[@]}" --episodes=1 --repeats=5 --json="$out/reference_b1_r$r.json" >"$logs/reference_b1_r$r.log" 2>&1
  "${ours[@]}" --batch=64 --json="$out/ours_b64_r$r.json" >"$logs/ours_b64_r$r.log" 2>&1
  "${ref[@]}" --episodes=64 --json="$out/reference_b64_r$r.json" >"$logs/reference_b64_r$r.log" 2>&1
done
python benchmarks/reference_loop_table.py --out="$out" --command="scripts/reference_loop_side_by_side.sh $out"
