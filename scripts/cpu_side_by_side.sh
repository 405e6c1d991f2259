#!/usr/bin/env bash
# Our planner and the PyTorch reference planner (benchmarks/reference_torch.py),
# timed one after the other on this machine, into one harness folder.
#   bash scripts/cpu_side_by_side.sh [out]     # default results/benchmarks/cpu/<date>-vs-torch
# TORCH_PYTHON: an interpreter with torch and numpy; by default .venv-torch/, created here
# (pip install torch numpy) if missing. Run it on an otherwise idle machine: every row pair
# (ours, then the reference, per configuration and batch) is only comparable within a run.
# Takes ~30 min on the 2-core CPU (PLANS64=0 skips the 60M nets' batch-64 plans, ~15 min).
# BF16=1 also times each configuration with bf16 conv operands (`<config>_bf16`, against the
# same float32 reference), right after its float32 rows (~+20 min).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-results/benchmarks/cpu/$(date -u +%Y-%m-%d)-vs-torch}"
tp="${TORCH_PYTHON:-.venv-torch/bin/python}"
mkdir -p "$out/logs"
if [ ! -x "$tp" ]; then
  python3 -m venv .venv-torch
  .venv-torch/bin/pip install -q torch numpy
  tp=.venv-torch/bin/python
fi
python benchmarks/reference_parity.py --torch_python="$tp" \
  --configs=diffuser_hopper,dd_hopper,rdm_locomotion | tee "$out/parity.txt"
h=(python benchmarks/harness.py --out="$out" --torch_python="$tp")
ours() { # ours CONFIG ARGS...: the planner piece for CONFIG (and CONFIG_bf16 with BF16=1).
  local c=$1
  shift
  "${h[@]}" --pieces=planner --configs="$c" "$@"
  if [ "${BF16:-0}" = 1 ]; then "${h[@]}" --pieces=planner --configs="${c}_bf16" "$@"; fi
}
# Diffuser: plans at batch 64 too (0.7 s each).
ours diffuser_hopper --batches=1,64 --skip_plan_above=64
"${h[@]}" --pieces=reference --configs=diffuser_hopper --batches=1,64 --skip_plan_above=64
for c in rdm_locomotion dd_hopper; do
  ours $c --batches=1 --repeats=3
  "${h[@]}" --pieces=reference --configs=$c --batches=1 --repeats=3
  ours $c --batches=64 --repeats=2 --measure=forward,kl,repair
  "${h[@]}" --pieces=reference --configs=$c --batches=64 --repeats=2 --measure=forward,kl,repair
  if [ "${PLANS64:-1}" = 1 ]; then  # 200-step plans at batch 64: minutes each, one run.
    ours $c --batches=64 --repeats=1 --measure=plan --skip_plan_above=64
    "${h[@]}" --pieces=reference --configs=$c --batches=64 --repeats=1 --measure=plan \
      --skip_plan_above=64
  fi
done
