#!/usr/bin/env bash
# GPU piece 1 (one H100/H200, < 10 min): behavior policies for hopper and walker2d (brax PPO
# on gym_lite MJX physics) and the maze2d-umaze dataset + planner, side by side.
#   source scripts/gpu_setup.sh && bash scripts/gpu_round1.sh "$OUT"
# Everything that comes back is tarred into $OUT (the device returns at most 8 files).
set -u
OUT_DIR=${1:?usage: gpu_round1.sh OUT_DIR}
PPO_S=${PPO_S:-450}      # wall budget of each PPO run (checkpoints land at every eval)
MAZE_END=${MAZE_END:-440} # seconds from now by which maze training stops (export follows)
T0=$(date +%s)
W=/tmp/rdm
mkdir -p "$W/logs" "$W/data"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.28
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$W/logs/gpu.txt"

for env in hopper walker2d; do
  timeout "$PPO_S" python experiments/train_behavior.py --env="$env" --physics=gym_lite \
    --num_timesteps=60000000 --num_evals=31 --num_envs=4096 --out_dir="$W/policies/$env" \
    >"$W/logs/ppo_$env.log" 2>&1 &
done

(
  JAX_PLATFORMS=cpu python experiments/make_dataset.py --dataset=maze2d-umaze \
    --out="$W/data/maze2d-umaze.hdf5"
  echo "maze2d-umaze generated in $(($(date +%s) - T0)) s"
  MAZE_S=$((MAZE_END - ($(date +%s) - T0) - 40))  # 40 s: start-up and compile
  python -m experiments.train --config=experiments/configs/maze2d.py \
    --config.dataset="$W/data/maze2d-umaze.hdf5" --workdir="$W/wd/maze2d-umaze" \
    --config.train.log_every=500 --config.train.save_every=100000 \
    --max_wall_s="$MAZE_S" --export_dir="$W/export/maze2d-umaze"
) >"$W/logs/maze.log" 2>&1 &

wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >>"$W/logs/gpu.txt"
cp "$W/data/maze2d-umaze.hdf5.card.json" "$W/logs/" 2>/dev/null
cp "$W/wd/maze2d-umaze/train_history.json" "$W/logs/maze_train_history.json" 2>/dev/null
tar -C "$W" -czf "$OUT_DIR/policies.tgz" policies
tar -C "$W/export" -cf "$OUT_DIR/maze2d-umaze_export.tar" maze2d-umaze
tar -C "$W" -czf "$OUT_DIR/logs.tgz" logs
for f in "$W"/logs/*.log; do echo "== $f"; grep -v "^W\|absl\|tpu" "$f" | tail -15; done
ls -la "$OUT_DIR"
