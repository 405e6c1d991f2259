#!/usr/bin/env bash
# GPU piece 2 (one H100/H200, < 10 min): GPU benchmarks while the medium-expert datasets are
# generated on the host CPU from the committed behavior policies, then the hopper and walker2d
# planners train side by side (float16 exports come back, tarred).
#   source scripts/gpu_setup.sh && bash scripts/gpu_round2.sh "$OUT"
set -u
OUT_DIR=${1:?usage: gpu_round2.sh OUT_DIR}
TRAIN_END=${TRAIN_END:-500} # seconds from now by which training stops (export follows)
BENCH_S=${BENCH_S:-150}     # wall budget of the GPU benchmarks (they run before training)
T0=$(date +%s)
W=/tmp/rdm
mkdir -p "$W/logs" "$W/data" "$W/bench"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$W/logs/gpu.txt"

for env in hopper walker2d; do
  JAX_PLATFORMS=cpu python experiments/make_dataset.py --dataset="$env-medium-expert" \
    --policy_dir="rdm_jax/policies/$env" --out="$W/data/$env-medium-expert.hdf5" \
    >"$W/logs/data_$env.log" 2>&1 &
done

(
  timeout "$BENCH_S" python benchmarks/bench_planner.py --config=rdm_shipped --batch=1,64 \
    --repeats=5 --json="$W/bench/planner_rdm_shipped_gpu.json"
  timeout "$((BENCH_S - ($(date +%s) - T0)))" python benchmarks/bench_planner.py \
    --config=rdm_locomotion --batch=1,64 --repeats=3 \
    --json="$W/bench/planner_rdm_locomotion_gpu.json"
) >"$W/logs/bench.log" 2>&1
wait  # datasets
echo "datasets and benchmarks done at $(($(date +%s) - T0)) s"

for env in hopper walker2d; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 python -m experiments.train \
    --config=experiments/configs/locomotion.py --config.env_name="$env" \
    --config.dataset="$W/data/$env-medium-expert.hdf5" --workdir="$W/wd/$env-medium-expert" \
    --config.train.log_every=500 --config.train.save_every=1000000 \
    --max_wall_s="$((TRAIN_END - ($(date +%s) - T0) - 40))" \
    --export_dir="$W/export/$env-medium-expert" >"$W/logs/train_$env.log" 2>&1 &
done
wait
cp "$W"/data/*.card.json "$W/logs/" 2>/dev/null
for env in hopper walker2d; do
  cp "$W/wd/$env-medium-expert/train_history.json" "$W/logs/train_history_$env.json" 2>/dev/null
  tar -C "$W/export" -cf "$OUT_DIR/$env-medium-expert_export.tar" "$env-medium-expert"
done
tar -C "$W" -czf "$OUT_DIR/logs.tgz" logs bench
for f in "$W"/logs/*.log; do echo "== $f"; grep -v "^W\|absl\|tpu" "$f" | tail -12; done
ls -la "$OUT_DIR"
