#!/usr/bin/env bash
# One GPU piece (< 10 min): datasets on the host CPU, then planners trained side by side on
# the GPU, each exported as float16 and tarred into OUT_DIR.
#   source scripts/gpu_setup.sh && bash scripts/gpu_planners.sh "$OUT" maze2d-umaze hopper-medium-expert
# Locomotion datasets come from the committed policies (rdm_jax/policies/<env>/).
set -u
OUT_DIR=${1:?usage: gpu_planners.sh OUT_DIR DATASET...}
shift
TRAIN_END=${TRAIN_END:-520} # seconds from now by which training stops (export follows)
T0=$(date +%s)
W=/tmp/rdm
mkdir -p "$W/logs" "$W/data"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$W/logs/gpu.txt"

config_of() {
  case "$1" in
    maze2d-*) echo "experiments/configs/maze2d.py --config.env_name=$1" ;;
    hopper-*) echo "experiments/configs/locomotion.py --config.env_name=hopper" ;;
    walker2d-*) echo "experiments/configs/locomotion.py --config.env_name=walker2d" ;;
  esac
}

# Optional: brax PPO on the GPU too (PPO_ENVS="walker2d"), gym_lite MJX physics.
for env in ${PPO_ENVS:-}; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.2 timeout "$((TRAIN_END + 10))" python \
    experiments/train_behavior.py --env="$env" --physics=gym_lite --num_timesteps=60000000 \
    --num_evals=31 --num_envs=4096 --out_dir="$W/policies/$env" >"$W/logs/ppo_$env.log" 2>&1 &
done

for ds in "$@"; do
  (
    policy=()
    case "$ds" in hopper-* | walker2d-*) policy=(--policy_dir=rdm_jax/policies --num_envs=64) ;; esac
    JAX_PLATFORMS=cpu python experiments/make_dataset.py --dataset="$ds" "${policy[@]}" \
      --out="$W/data/$ds.hdf5"
    echo "$ds generated at $(($(date +%s) - T0)) s"
    frac=$(python -c "print(round(0.7 / $#, 2))")
    # shellcheck disable=SC2046
    XLA_PYTHON_CLIENT_MEM_FRACTION=$frac python -m experiments.train --config=$(config_of "$ds") \
      --config.dataset="$W/data/$ds.hdf5" --workdir="$W/wd/$ds" \
      --config.train.log_every=500 --config.train.save_every=1000000 \
      --max_wall_s="$((TRAIN_END - ($(date +%s) - T0) - 40))" --export_dir="$W/export/$ds"
  ) >"$W/logs/$ds.log" 2>&1 &
done
wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >>"$W/logs/gpu.txt"
for ds in "$@"; do
  cp "$W/data/$ds.hdf5.card.json" "$W/logs/" 2>/dev/null
  cp "$W/wd/$ds/train_history.json" "$W/logs/train_history_$ds.json" 2>/dev/null
  tar -C "$W/export" -cf "$OUT_DIR/$ds.tar" "$ds"
done
[ -n "${PPO_ENVS:-}" ] && tar -C "$W" -czf "$OUT_DIR/policies.tgz" policies
tar -C "$W" -czf "$OUT_DIR/logs.tgz" logs
for f in "$W"/logs/*.log; do echo "== $f"; grep -v "^W\|absl\|tpu" "$f" | tail -8; done
ls -la "$OUT_DIR"
