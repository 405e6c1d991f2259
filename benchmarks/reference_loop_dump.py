"""Exports a trained planner for `reference_loop.py` (not a test; the JAX side of it).

Writes one .npz with the checkpoint's denoiser and inverse-dynamics weights
('den:<flax path>', 'inv:<flax path>'), the normalizers' quantiles, the model config as
JSON, and one JAX forward of each network on fixed inputs (the PyTorch port checks its
parity against them before it times anything):

  python benchmarks/reference_loop_dump.py \
      --checkpoint=rdm_jax/checkpoints/hopper-medium-expert --out=/tmp/hopper_me.npz
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib

_CHECKPOINT = flags.DEFINE_string(
    "checkpoint", "rdm_jax/checkpoints/hopper-medium-expert", "A trained planner."
)
_OUT = flags.DEFINE_string("out", None, "The .npz to write.", required=True)
_BATCH = flags.DEFINE_integer("batch", 4, "Rows of the parity forwards.")


def _flat(prefix: str, params) -> dict[str, np.ndarray]:
    """{'<prefix>:<module>/<leaf>': array} of a flax parameter dict."""
    leaves = jax.tree_util.tree_flatten_with_path(params["params"])[0]
    return {prefix + ":" + "/".join(k.key for k in keys): np.asarray(v) for keys, v in leaves}


def dump(path: str, out: str, batch: int) -> None:
    """Writes the weights, normalizers, config and parity forwards of checkpoint `path`."""
    loaded = ckpt.load_checkpoint(path)
    mc = loaded.config
    if mc.architecture != "mlp" or not mc.use_inverse_dynamics or mc.include_actions:
        raise ValueError(
            f"{path!r} has architecture={mc.architecture!r}, use_inverse_dynamics="
            f"{mc.use_inverse_dynamics}, include_actions={mc.include_actions}; the PyTorch "
            "loop ports the MLP denoiser with inverse dynamics (a states-only plan)."
        )
    for kind in ("observations", "actions"):
        if loaded.normalizers[kind].kind != "cdf":
            got = loaded.normalizers[kind].kind
            raise ValueError(f"{kind} normalizer is {got!r}; the PyTorch loop ports 'cdf'.")
    model = model_lib.build_model(mc)
    den, inv = loaded.params.denoiser, loaded.params.inverse_dynamics
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    x = jax.random.normal(keys[0], (batch, mc.horizon, mc.transition_dim))  # [B, H, D]
    t = jnp.arange(batch, dtype=jnp.int32) * 7 % mc.n_diffusion_steps  # [B]
    cond = jnp.linspace(0.0, 1.0, batch)[:, None]  # [B, 1]
    mask = (jnp.arange(batch) % 2).astype(jnp.float32)  # [B]: both guidance passes
    s = jax.random.uniform(keys[1], (batch, mc.obs_dim), minval=-1.0, maxval=1.0)
    s_next = jax.random.uniform(keys[2], (batch, mc.obs_dim), minval=-1.0, maxval=1.0)
    arrays = dict(
        model_config=np.asarray(json.dumps(mc.to_dict())),
        checkpoint=np.asarray(path),
        obs_quantiles=np.asarray(loaded.normalizers["observations"].quantiles),
        act_quantiles=np.asarray(loaded.normalizers["actions"].quantiles),
        parity_x=np.asarray(x),
        parity_t=np.asarray(t),
        parity_cond=np.asarray(cond),
        parity_mask=np.asarray(mask),
        parity_den_out=np.asarray(model.diffusion.apply_fn(den, x, t, cond, mask)),
        parity_s=np.asarray(s),
        parity_s_next=np.asarray(s_next),
        parity_inv_out=np.asarray(model.inv_apply(inv, s, s_next)),
    )
    # Normalizers: observations spread over the data's range, actions over [-1.2, 1.2].
    obs_q = loaded.normalizers["observations"].quantiles  # [K, obs_dim]
    u = jax.random.uniform(keys[3], (batch, mc.obs_dim), minval=-0.1, maxval=1.1)
    obs = obs_q[0] + u * (obs_q[-1] - obs_q[0])  # [B, obs_dim]
    act = jax.random.uniform(keys[4], (batch, mc.act_dim), minval=-1.2, maxval=1.2)
    arrays.update(
        parity_obs=np.asarray(obs),
        parity_obs_normalized=np.asarray(loaded.normalizers["observations"].normalize(obs)),
        parity_act=np.asarray(act),
        parity_act_unnormalized=np.asarray(loaded.normalizers["actions"].unnormalize(act)),
    )
    arrays.update(_flat("den", den))
    arrays.update(_flat("inv", inv))
    np.savez(out, **arrays)


def main(argv):
    del argv  # Unused.
    dump(_CHECKPOINT.value, _OUT.value, _BATCH.value)
    print(f"wrote {_OUT.value}")


if __name__ == "__main__":
    app.run(main)
