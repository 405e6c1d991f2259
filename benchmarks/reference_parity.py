"""Checks that the PyTorch reference planner computes our denoiser (not a test).

Writes one JAX forward of a planner configuration (parameters from `init_params`, inputs,
outputs) to an .npz, runs `reference_torch.py --parity_npz` on it with `--torch_python`
and prints the largest |torch − JAX| of the outputs. The timings in the harness's reference
column are only comparable if this is at float32 rounding level.

  python benchmarks/reference_parity.py --torch_python=/path/to/torch/python \
      --configs=diffuser_hopper,rdm_locomotion,dd_hopper
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from planner_configs import CONFIGS

from rdm_jax import model as model_lib

_CONFIGS = flags.DEFINE_list("configs", ["diffuser_hopper", "rdm_locomotion"], "Configs.")
_BATCH = flags.DEFINE_integer("batch", 3, "Rows of the checked forward.")
_TORCH = flags.DEFINE_string("torch_python", "python", "An interpreter with torch and numpy.")
HERE = os.path.dirname(os.path.abspath(__file__))


def dump(config: str, batch: int, path: str) -> None:
    """Writes params ('param:<flax path>'), x, t, cond, mask and the JAX output to `path`."""
    mc = model_lib.ModelConfig(**CONFIGS[config]["model"])
    net = model_lib.build_model(mc)
    params = model_lib.init_params(mc, jax.random.PRNGKey(0)).denoiser
    x = jax.random.normal(jax.random.PRNGKey(1), (batch, mc.horizon, mc.transition_dim))
    t = jnp.arange(batch, dtype=jnp.int32) * 7 % mc.n_diffusion_steps
    arrays = dict(config=np.asarray(config), x=np.asarray(x), t=np.asarray(t))
    cond = mask = None
    if mc.condition == "returns":
        cond = jnp.linspace(0.0, 1.0, batch)[:, None]
        mask = (jnp.arange(batch) % 2).astype(jnp.float32)  # both guidance passes
        arrays.update(cond=np.asarray(cond), mask=np.asarray(mask))
    arrays["out"] = np.asarray(net.diffusion.apply_fn(params, x, t, cond, mask))
    for keys, leaf in jax.tree_util.tree_flatten_with_path(params["params"])[0]:
        arrays["param:" + "/".join(k.key for k in keys)] = np.asarray(leaf)
    np.savez(path, **arrays)


def main(argv):
    del argv  # Unused.
    for config in _CONFIGS.value:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, f"{config}.npz")
            dump(config, _BATCH.value, path)
            script = os.path.join(HERE, "reference_torch.py")
            out = subprocess.run(
                [_TORCH.value, script, f"--config={config}", f"--parity_npz={path}"],
                capture_output=True,
                text=True,
                check=True,
            )
        diff = json.loads(out.stdout.strip().splitlines()[-1])["max_abs_diff"]
        print(f"{config}: max |torch - jax| = {diff:.3g} over a batch of {_BATCH.value}")


if __name__ == "__main__":
    app.run(main)
