#!/usr/bin/env bash
# GPU benchmark of the shipped hopper planner (session 4). Run on the device machine after
# `source scripts/gpu_setup.sh`; writes JSON + logs under $OUT (at most 8 files).
# Each piece runs under `timeout`, capped so that the whole script ends by DEADLINE seconds.
DEADLINE=${DEADLINE:-535}
export PYTHONUNBUFFERED=1
CK=rdm_jax/checkpoints/hopper-medium-expert
MLP='{"architecture":"mlp","horizon":32,"n_diffusion_steps":20,"predict_epsilon":false,"dim":32}'
{ date -u; nvidia-smi; nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
  python3 -c "import jax, jaxlib, mujoco, brax, sys; print(sys.version); print('jax', jax.__version__, 'jaxlib', jaxlib.__version__, jax.devices(), 'mujoco', mujoco.__version__, 'brax', brax.__version__)"
  python3 -m pip show jax-cuda13-plugin 2>/dev/null | head -2; nproc; } > $OUT/nvidia_smi.txt 2>&1
piece() {  # piece LOG CAP_S CMD...: run CMD under timeout, appending stdout+stderr to $OUT/LOG
  local log=$1 cap=$2; shift 2
  local left=$((DEADLINE - SECONDS)); [ "$cap" -gt "$left" ] && cap=$left
  if [ "$cap" -lt 30 ]; then echo "SKIPPED (no time left): $*" | tee -a "$OUT/$log"; return; fi
  echo "=== $(date -u +%T) cap ${cap}s: $*" | tee -a "$OUT/$log"
  local t0=$SECONDS
  timeout -k 5 "$cap" "$@" 2>&1 | tee -a "$OUT/$log"
  echo "=== rc=${PIPESTATUS[0]} wall $((SECONDS - t0))s" | tee -a "$OUT/$log"
}
piece train.log 110 python benchmarks/bench_training.py --config=rdm_locomotion --model="$MLP" \
  --batch=64 --steps_per_call=10 --inv_pairs=256 --steps=2000 --chunks=4 --json=$OUT/train_mlp_b64.json
piece train.log 110 python benchmarks/bench_training.py --config=rdm_locomotion --model="$MLP" \
  --batch=256 --steps_per_call=10 --inv_pairs=256 --steps=2000 --chunks=4 --json=$OUT/train_mlp_b256.json
piece closed_loop_b1.log 180 python benchmarks/bench_runners.py --checkpoint=$CK --batch=1 \
  --steps=1000 --runners=map --json=$OUT/closed_loop_b1.json
piece runners_b64.log 600 python benchmarks/bench_runners.py --checkpoint=$CK --batch=64 \
  --steps=200 --runners=map,scheduler,vmap --json=$OUT/runners_b64.json
nvidia-smi --query-gpu=name,memory.used,clocks.sm --format=csv >> $OUT/nvidia_smi.txt 2>&1
ls -la $OUT
