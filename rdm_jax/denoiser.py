"""A denoiser bound to a schedule, and its estimate of the clean plan τ⁰.

* A denoiser is any function `apply_fn(params, x [B, H, D], t [B], cond [B, C] | None,
  cond_mask [B] | None) -> [B, H, D]` that predicts ε (`predict_epsilon=True`) or τ⁰.
* "Denoiser forwards" count per-sample network evaluations: one guided step of a batch of
  one costs 2 (conditional + unconditional), even though both run as one batched call.

Indices and shapes follow `rdm_jax.schedule`'s conventions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rdm_jax.schedule import Schedule, q_posterior, x0_from_eps

ApplyFn = Callable[..., jax.Array]


@struct.dataclass
class Diffusion:
    """A denoiser bound to a schedule: everything the sampling and likelihood code needs.

    Attributes:
      schedule: the noise schedule (arrays, traced).
      apply_fn: `(params, x [B,H,D], t [B], cond [B,C] | None, cond_mask [B] | None)
        -> [B,H,D]` (static).
      predict_epsilon: the network predicts ε (Decision Diffuser) instead of τ⁰ (Diffuser).
      clip_value: clip the predicted τ⁰ to [−clip_value, clip_value]; None disables.
    """

    schedule: Schedule
    apply_fn: ApplyFn = struct.field(pytree_node=False)
    predict_epsilon: bool = struct.field(pytree_node=False, default=True)
    clip_value: float | None = struct.field(pytree_node=False, default=None)

    @property
    def n_steps(self) -> int:
        """Number of diffusion steps N."""
        return self.schedule.n_steps


def model_x0(
    diffusion: Diffusion,
    params: Any,
    xt: jax.Array,
    t: jax.Array,
    cond: jax.Array | None = None,
    guidance_w: float | None = None,
    guided: jax.Array | None = None,
) -> jax.Array:
    """The model's estimate of τ⁰ from τ^t, with optional classifier-free guidance.

    With `cond` and `guidance_w`, the conditional and unconditional passes run as ONE
    batched forward of size 2B and combine as out_u + w (out_c − out_u) (on ε, or on τ⁰ for
    x0-prediction). With `cond` but no `guidance_w`, only the conditional pass runs.

    Args:
      xt: [B, H, D]; t: [B] network indices; cond: [B, C] or None.
      guided: optional [B] bool, with guidance only: rows where it is False take the
        conditional pass alone (out_c of the same forward); None = every row guided.

    Returns:
      [B, H, D] estimate of τ⁰ (clipped if `diffusion.clip_value` is set).
    """
    b = xt.shape[0]
    if cond is not None and guidance_w is not None:
        x2 = jnp.concatenate([xt, xt], axis=0)
        t2 = jnp.concatenate([t, t], axis=0)
        c2 = jnp.concatenate([cond, cond], axis=0)
        m2 = jnp.concatenate([jnp.ones((b,), xt.dtype), jnp.zeros((b,), xt.dtype)])
        out = diffusion.apply_fn(params, x2, t2, c2, m2)
        out_c, out_u = out[:b], out[b:]
        out = out_u + guidance_w * (out_c - out_u)
        if guided is not None:
            out = jnp.where(guided.reshape((b,) + (1,) * (out.ndim - 1)), out, out_c)
    else:
        mask = None if cond is None else jnp.ones((b,), xt.dtype)
        out = diffusion.apply_fn(params, xt, t, cond, mask)
    x0 = x0_from_eps(diffusion.schedule, xt, t, out) if diffusion.predict_epsilon else out
    if diffusion.clip_value is not None:
        x0 = jnp.clip(x0, -diffusion.clip_value, diffusion.clip_value)
    return x0


def forwards_per_step(cond: jax.Array | None, guidance_w: float | None) -> int:
    """Per-sample denoiser forwards of one denoising step: 2 with guidance, else 1."""
    return 2 if (cond is not None and guidance_w is not None) else 1


def p_mean_variance(
    diffusion: Diffusion,
    params: Any,
    xt: jax.Array,
    t: jax.Array,
    cond: jax.Array | None = None,
    guidance_w: float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Mean `[B, H, D]` and log-variance `[B, 1, 1]` of p_θ(τ^{t-1} | τ^t).

    The variance is the fixed posterior variance β̃_t (Diffuser's choice).
    """
    x0 = model_x0(diffusion, params, xt, t, cond, guidance_w)
    mean, _, log_var = q_posterior(diffusion.schedule, x0, xt, t)
    return mean, log_var
