r"""Trains a brax-PPO behavior policy on the MJX hopper / walker2d and saves its checkpoints.

  # GPU (one H100/H200): the real thing.
  python experiments/train_behavior.py --env=hopper
  python experiments/train_behavior.py --env=walker2d --num_timesteps=100000000
  # CPU (a few cores): native-MuJoCo physics through a host callback.
  python experiments/train_behavior.py --env=hopper --preset=cpu --backend=native
  # CPU smoke run (seconds to minutes).
  python experiments/train_behavior.py --env=hopper --preset=tiny --physics=fast \
      --out_dir=/tmp/hopper_tiny

Writes `<out_dir>/step_<env steps>.msgpack` at every evaluation and `<out_dir>/curve.json`
(the eval-return curve and, at the end, the expert / medium / replay roles that
`rdm_jax.data.locomotion_data` reads). Default out_dir: rdm_jax/policies/<env>.
All logic lives in `rdm_jax.behavior`.
"""

from __future__ import annotations

import json
import os
import time

import jax
from absl import app, flags, logging

from rdm_jax import behavior
from rdm_jax.envs import locomotion, native

_ENV = flags.DEFINE_enum("env", "hopper", ["hopper", "walker2d"], "Locomotion env.")
_PRESET = flags.DEFINE_enum("preset", "gpu", sorted(behavior.PRESETS), "PPOConfig preset.")
_PHYSICS = flags.DEFINE_enum(
    "physics", "gym", sorted(locomotion.PHYSICS), "Env physics to train on (envs.locomotion)."
)
_BACKEND = flags.DEFINE_enum(
    "backend",
    "mjx",
    ["mjx", "native"],
    "Physics backend: MJX (GPU) or native MuJoCo through a host callback (CPU, envs.native).",
)
_THREADS = flags.DEFINE_integer("threads", None, "native: threads stepping a batch.")
_NUM_TIMESTEPS = flags.DEFINE_integer("num_timesteps", None, "Override: env steps.")
_NUM_ENVS = flags.DEFINE_integer("num_envs", None, "Override: parallel envs.")
_NUM_EVALS = flags.DEFINE_integer("num_evals", None, "Override: evaluations (= checkpoints).")
_SEED = flags.DEFINE_integer("seed", 0, "PPO seed.")
_OUT_DIR = flags.DEFINE_string("out_dir", None, "Output dir (default rdm_jax/policies/<env>).")
_MEDIUM_FRACTION = flags.DEFINE_float(
    "medium_fraction", 1.0 / 3.0, "Medium policy = return closest to this x expert's."
)


def main(argv):
    del argv  # Unused.
    overrides = {"env": _ENV.value, "physics": _PHYSICS.value, "seed": _SEED.value}
    for key, flag in (
        ("num_timesteps", _NUM_TIMESTEPS),
        ("num_envs", _NUM_ENVS),
        ("num_evals", _NUM_EVALS),
    ):
        if flag.value is not None:
            overrides[key] = flag.value
    cfg = behavior.preset(_PRESET.value, **overrides)
    out_dir = _OUT_DIR.value or os.path.join(
        os.path.dirname(os.path.abspath(behavior.__file__)), "policies", cfg.env
    )
    logging.info("devices: %s", jax.devices())
    logging.info("config: %s", cfg)
    start = time.perf_counter()
    env = None
    if _BACKEND.value == "native":
        env = native.make_native_locomotion(cfg.env, cfg.physics, num_threads=_THREADS.value)
    curve = behavior.train_ppo(cfg, out_dir, _MEDIUM_FRACTION.value, log=logging.info, env=env)
    wall = time.perf_counter() - start
    logging.info(
        "%s: %d env steps in %.0f s (%.0f env-steps/s incl. compile and evals)",
        cfg.env,
        cfg.num_timesteps,
        wall,
        cfg.num_timesteps / wall,
    )
    print(json.dumps({"out_dir": out_dir, "wall_s": round(wall, 1), **curve["roles"]}, indent=1))
    for c in curve["checkpoints"]:
        print(f"{c['env_steps']:>12d}  {c['eval_return']:9.1f}  {c['file']}")


if __name__ == "__main__":
    app.run(main)
