#!/usr/bin/env bash
# Downloads (here, where PyPI is reachable) the wheels the GPU machine lacks, into .whl/
# (git-ignored). The GPU machine runs Python 3.12 with jax, flax, optax, orbax, h5py and
# matplotlib preinstalled; MuJoCo (4.2.0: `native_batched` needs `mujoco.batch`), MJX, brax and
# ml_collections travel. The wheels take ~23 MB (~20 MB without glfw / pyopengl, which only
# rendering needs) and count with the tree against a trip's 64 MiB: with the tracked tree at
# ~61 MB, leave large checkpoints out of the index for the trip (`git rm -r -q --cached` them,
# list them in .git/info/exclude, and `git reset -q HEAD -- <paths>` after; never commit
# while they are out).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
for pkg in mujoco==4.2.0 mujoco-core==4.2.0 mujoco-mjx==4.2.0 brax==0.14.2 \
    ml-collections==1.1.0 trimesh==5.2.5 jaxopt==0.8.5 tensorboardx==2.6.5 \
    gymnasium==1.4.0 farama-notifications==0.0.6 glfw==2.11.1 pyopengl==3.1.10; do
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform any \
    -d .whl "$pkg"
done
ls .whl
