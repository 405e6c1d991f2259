#!/usr/bin/env bash
# Whole RDM episodes: our closed loop (bench_runners.py, lax.map and the scheduler) and the
# PyTorch reference loop (benchmarks/reference_loop.py), interleaved per round (ours batch
# 1, reference 1 episode, ours batch 64, reference 64 episodes one after another).
#   bash scripts/reference_loop_side_by_side.sh [out]
# On one core (default), everything is pinned to CORE with one thread. With CORES=2 both
# sides get both cores of the machine the way their users would run them: ours with two
# host devices and the batch split over them (--shard; batch 1 on XLA's default threads),
# the reference with torch on 2 threads, and the 64 episodes also as two reference processes
# at once, one per core, 32 episodes each (reference_split_*; merged by the table).
# TORCH_PYTHON: an interpreter with torch, numpy, gymnasium and mujoco (default
# .venv-torch/bin/python); CORE: the core to pin to with one core (default 1); ROUNDS
# (default 3); STEPS: env steps per episode, episodes end earlier on a fall (default 200);
# BACKEND: our physics backend (default native_batched; native_ffi needs a C++ compiler);
# BF16=1: ours at batch 64 also with bf16 matmul operands (ours_b64_r<r>_bf16.json);
# MIN_ROWS=k: ours at batch 64 also with narrow ticks (--min_rows=k: ours_b64_r<r>_mr<k>.json,
# and with BF16=1 ours_b64_r<r>_bf16_mr<k>.json).
# Writes ours_b{1,64}_r<r>.json, reference_b{1,64}_r<r>.json (and reference_split_b64_r<r>_p
# {0,1}.json), summary.json, TABLE.md and meta.json into out (the runs' logs go to a
# temporary folder). ~12 min on a 2-core EPYC with one core, ~10 with both.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # this checkout's rdm_jax, not an install's
out="${1:-results/benchmarks/cpu/$(date -u +%Y-%m-%d)-reference-loop}"
tp="${TORCH_PYTHON:-.venv-torch/bin/python}"
core="${CORE:-1}"
cores="${CORES:-1}"
steps="${STEPS:-200}"
mkdir -p "$out"
logs="$(mktemp -d)"
ck=rdm_jax/checkpoints/hopper-medium-expert
set_=results/hopper-medium-expert/sweep/stochastic_table/meta.json:rdm-f0.122-s0.282
weights="$logs/weights.npz"
python benchmarks/reference_loop_dump.py --checkpoint="$ck" --out="$weights"
ours_flags=(--checkpoint="$ck" --setting="$set_" --backend="${BACKEND:-native_batched}"
  --steps="$steps" --threads=1)
ref_flags=(--weights="$weights" --setting="$set_" --steps="$steps")
case "$cores" in
  1)
    ours_b1=(taskset -c "$core" python benchmarks/bench_runners.py "${ours_flags[@]}"
      --runners=map,scheduler)
    ours_b64=("${ours_b1[@]}")
    ref=(taskset -c "$core" "$tp" benchmarks/reference_loop.py "${ref_flags[@]}" --threads=1)
    ;;
  2)
    ours_b1=(taskset -c 0,1 python benchmarks/bench_runners.py "${ours_flags[@]}" --runners=map)
    ours_b64=(env XLA_FLAGS=--xla_force_host_platform_device_count=2 taskset -c 0,1 python
      benchmarks/bench_runners.py "${ours_flags[@]}" --runners=scheduler --shard)
    ref=(taskset -c 0,1 "$tp" benchmarks/reference_loop.py "${ref_flags[@]}" --threads=2)
    ;;
  *)
    echo "CORES=$cores; expected 1 or 2." >&2
    exit 2
    ;;
esac
variant() { # name flags...: ours at batch 64 with the scheduler and flags, in round $r
  local name=$1
  shift
  "${ours_b64[@]}" --batch=64 --runners=scheduler "$@" \
    --json="$out/ours_b64_r${r}_$name.json" >"$logs/ours_b64_r${r}_$name.log" 2>&1
}
for r in $(seq 1 "${ROUNDS:-3}"); do
  "${ours_b1[@]}" --batch=1 --repeats=5 --json="$out/ours_b1_r$r.json" >"$logs/ours_b1_r$r.log" 2>&1
  "${ref[@]}" --episodes=1 --repeats=5 --json="$out/reference_b1_r$r.json" >"$logs/reference_b1_r$r.log" 2>&1
  "${ours_b64[@]}" --batch=64 --json="$out/ours_b64_r$r.json" >"$logs/ours_b64_r$r.log" 2>&1
  if [ "${BF16:-0}" = 1 ]; then
    variant bf16 --matmul_dtype=bfloat16
  fi
  if [ -n "${MIN_ROWS:-}" ]; then
    variant "mr$MIN_ROWS" --min_rows="$MIN_ROWS"
    if [ "${BF16:-0}" = 1 ]; then
      variant "bf16_mr$MIN_ROWS" --min_rows="$MIN_ROWS" --matmul_dtype=bfloat16
    fi
  fi
  "${ref[@]}" --episodes=64 --json="$out/reference_b64_r$r.json" >"$logs/reference_b64_r$r.log" 2>&1
  if [ "$cores" = 2 ]; then
    for p in 0 1; do
      taskset -c "$p" "$tp" benchmarks/reference_loop.py "${ref_flags[@]}" --threads=1 \
        --episodes=32 --seed=$((32 * p)) --json="$out/reference_split_b64_r${r}_p$p.json" \
        >"$logs/reference_split_b64_r${r}_p$p.log" 2>&1 &
    done
    wait
  fi
done
python benchmarks/reference_loop_table.py --out="$out" \
  --command="CORES=$cores BACKEND=${BACKEND:-native_batched} BF16=${BF16:-0}${MIN_ROWS:+ MIN_ROWS=$MIN_ROWS} ROUNDS=${ROUNDS:-3} STEPS=$steps scripts/reference_loop_side_by_side.sh $out"
