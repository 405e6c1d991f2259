"""The diffusion schedule and forward process: coefficients, noising, posterior, inpainting.

Conventions (the same as Diffuser / Decision Diffuser), shared by `denoiser`, `sampling`
and `likelihood`:

* A schedule has `N` steps. Arrays are indexed by the *network index* `t ∈ [0, N-1]`; the
  paper's step `i ∈ [1, N]` is `t = i - 1`, and `i = 0` is the clean trajectory τ⁰.
  Public functions that take a "step" (`noise_to_step(n=...)`,
  `sampling.sample_from_trajectory(n=...)`, `likelihood.plan_kl(steps=...)`) use the paper's
  numbering.
* Trajectories are `[batch, horizon, transition_dim]` float32 arrays in normalized space.
* Known entries of a trajectory (the current state, a goal) are written in by an `Inpaint`
  after every noising and denoising step.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Schedule:
    """Precomputed diffusion coefficients, each `[N]` float32 (index t = paper step − 1)."""

    betas: jax.Array
    alphas_cumprod: jax.Array  # ᾱ_t
    alphas_cumprod_prev: jax.Array  # ᾱ_{t-1}, with ᾱ_{-1} = 1
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    sqrt_recip_alphas_cumprod: jax.Array  # √(1/ᾱ_t)
    sqrt_recipm1_alphas_cumprod: jax.Array  # √(1/ᾱ_t − 1)
    posterior_variance: jax.Array  # β̃_t
    posterior_log_variance_clipped: jax.Array  # log max(β̃_t, 1e-20)
    posterior_mean_coef1: jax.Array  # multiplies τ⁰
    posterior_mean_coef2: jax.Array  # multiplies τ^t

    @property
    def n_steps(self) -> int:
        """Number of diffusion steps N (static: read from the array shape)."""
        return self.betas.shape[0]


def cosine_betas(n_steps: int, s: float = 0.008) -> np.ndarray:
    """Cosine noise schedule (Nichol & Dhariwal 2021), as Diffuser computes it.

    ᾱ(t) = cos²(((t/N) + s)/(1 + s) · π/2) / ᾱ(0) for t = 0..N;
    β_t = 1 − ᾱ(t+1)/ᾱ(t), clipped to [0, 0.999].

    Returns:
      [N] float64 betas.
    """
    if int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer; got {n_steps!r}.")
    t = np.arange(n_steps + 1, dtype=np.float64) / n_steps
    f = np.cos((t + s) / (1 + s) * np.pi * 0.5) ** 2
    alphas_cumprod = f / f[0]
    betas = 1.0 - alphas_cumprod[1:] / alphas_cumprod[:-1]
    return np.clip(betas, 0.0, 0.999)


def schedule_from_betas(betas: np.ndarray) -> Schedule:
    """Builds every coefficient from `betas [N]` in float64, stored as float32."""
    betas = np.asarray(betas, dtype=np.float64)
    if betas.ndim != 1 or betas.size == 0:
        raise ValueError(f"betas must be a non-empty 1-D array; got shape {betas.shape}.")
    if np.any(betas <= 0) or np.any(betas >= 1):
        raise ValueError("betas must lie in (0, 1).")
    alphas = 1.0 - betas
    ac = np.cumprod(alphas)
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
    f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)
    return Schedule(
        betas=f32(betas),
        alphas_cumprod=f32(ac),
        alphas_cumprod_prev=f32(ac_prev),
        sqrt_alphas_cumprod=f32(np.sqrt(ac)),
        sqrt_one_minus_alphas_cumprod=f32(np.sqrt(1.0 - ac)),
        sqrt_recip_alphas_cumprod=f32(np.sqrt(1.0 / ac)),
        sqrt_recipm1_alphas_cumprod=f32(np.sqrt(1.0 / ac - 1.0)),
        posterior_variance=f32(post_var),
        posterior_log_variance_clipped=f32(np.log(np.maximum(post_var, 1e-20))),
        posterior_mean_coef1=f32(betas * np.sqrt(ac_prev) / (1.0 - ac)),
        posterior_mean_coef2=f32((1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac)),
    )


def cosine_schedule(n_steps: int, s: float = 0.008) -> Schedule:
    """The cosine schedule of `n_steps` steps as a `Schedule`."""
    return schedule_from_betas(cosine_betas(n_steps, s))


def _bcast(coef: jax.Array, t: jax.Array, ndim: int) -> jax.Array:
    """Gathers `coef[t]` for `t [B]` and reshapes to `[B, 1, ..., 1]` (ndim dims)."""
    return coef[t].reshape(t.shape + (1,) * (ndim - t.ndim))


def q_sample(schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward noising: τ^t = √ᾱ_t τ⁰ + √(1−ᾱ_t) ε.

    Args:
      schedule: the diffusion schedule.
      x0: [B, H, D] clean trajectories.
      t: [B] int network indices in [0, N-1].
      noise: [B, H, D] standard normal noise.

    Returns:
      [B, H, D] noised trajectories.
    """
    return (
        _bcast(schedule.sqrt_alphas_cumprod, t, x0.ndim) * x0
        + _bcast(schedule.sqrt_one_minus_alphas_cumprod, t, x0.ndim) * noise
    )


def x0_from_eps(schedule: Schedule, xt: jax.Array, t: jax.Array, eps: jax.Array) -> jax.Array:
    """τ⁰ = √(1/ᾱ_t) τ^t − √(1/ᾱ_t − 1) ε, for xt, eps `[B, H, D]` and t `[B]`."""
    return (
        _bcast(schedule.sqrt_recip_alphas_cumprod, t, xt.ndim) * xt
        - _bcast(schedule.sqrt_recipm1_alphas_cumprod, t, xt.ndim) * eps
    )


def q_posterior(
    schedule: Schedule, x0: jax.Array, xt: jax.Array, t: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Mean, variance and clipped log-variance of q(τ^{t-1} | τ^t, τ⁰).

    Args:
      x0, xt: [B, H, D]; t: [B] network indices.

    Returns:
      mean [B, H, D], variance [B, 1, 1], log-variance [B, 1, 1].
    """
    mean = (
        _bcast(schedule.posterior_mean_coef1, t, xt.ndim) * x0
        + _bcast(schedule.posterior_mean_coef2, t, xt.ndim) * xt
    )
    var = _bcast(schedule.posterior_variance, t, xt.ndim)
    log_var = _bcast(schedule.posterior_log_variance_clipped, t, xt.ndim)
    return mean, var, log_var


def check_step(n: Any, n_steps: int, what: str = "step") -> None:
    """Raises ValueError if a concrete step `n` lies outside [0, n_steps].

    Traced values cannot be checked here and pass through.
    """
    if isinstance(n, jax.core.Tracer):
        return
    arr = np.asarray(n)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{what} must be an integer; got {n!r} ({arr.dtype}).")
    if np.any(arr < 0) or np.any(arr > n_steps):
        raise ValueError(f"{what} {n!r} is outside [0, {n_steps}] (N = {n_steps}).")


def noise_to_step(
    schedule: Schedule, key: jax.Array, x0: jax.Array, n: int | jax.Array, noise_scale=1.0
) -> jax.Array:
    """Samples τ^n ~ q(τ^n | τ⁰) for paper step n (n = 0 returns x0).

    Args:
      x0: [B, H, D]; n: step in [0, N] (may be traced).
      noise_scale: multiplies the forward noise (1.0 = the true forward process).

    Returns:
      [B, H, D] noised trajectories.
    """
    check_step(n, schedule.n_steps, "n")
    b = x0.shape[0]
    t = jnp.full((b,), jnp.maximum(jnp.asarray(n, jnp.int32) - 1, 0), jnp.int32)
    noise = noise_scale * jax.random.normal(key, x0.shape, jnp.float32)
    return jnp.where(jnp.asarray(n) > 0, q_sample(schedule, x0, t, noise), x0)


@struct.dataclass
class Inpaint:
    """Known entries of a trajectory, overwritten after every noising/denoising step.

    Attributes:
      values: [B, H, D] values to write (only entries where `mask` is True matter).
      mask: [B, H, D] bool, True where the entry is known (any shape that broadcasts to
        [B, H, D], e.g. [1, H, D]).
    """

    values: jax.Array
    mask: jax.Array

    def apply(self, x: jax.Array) -> jax.Array:
        """Returns `x` [B, H, D] with the known entries overwritten."""
        return jnp.where(self.mask, self.values.astype(x.dtype), x)


def inpaint_states(
    batch: int,
    horizon: int,
    transition_dim: int,
    states: dict[int, jax.Array],
    channel_offset: int = 0,
) -> Inpaint:
    """Inpainting conditions that fix whole states at given plan positions.

    Args:
      batch, horizon, transition_dim: the trajectory shape `[B, H, D]`.
      states: plan position (negative counts from the end) → `[B, k]` state values, written
        to channels `[channel_offset, channel_offset + k)`. E.g. `{0: obs}` for the current
        state, `{0: obs, -1: goal}` for Maze2D.
      channel_offset: first channel of the state (Diffuser puts actions first: offset =
        action_dim; Decision Diffuser plans states only: offset 0).

    Returns:
      An `Inpaint` with `[B, H, D]` values and mask.
    """
    values = jnp.zeros((batch, horizon, transition_dim), jnp.float32)
    mask = jnp.zeros((batch, horizon, transition_dim), bool)
    for pos, val in states.items():
        val = jnp.asarray(val, jnp.float32)
        k = val.shape[-1]
        if val.shape != (batch, k) or channel_offset + k > transition_dim:
            raise ValueError(
                f"State at position {pos} has shape {val.shape}; expected ({batch}, k) with "
                f"channel_offset + k <= transition_dim ({channel_offset} + {k} vs "
                f"{transition_dim})."
            )
        if not -horizon <= pos < horizon:
            raise ValueError(f"Plan position {pos} outside a horizon of {horizon}.")
        sl = (slice(None), pos, slice(channel_offset, channel_offset + k))
        values = values.at[sl].set(val)
        mask = mask.at[sl].set(True)
    return Inpaint(values=values, mask=mask)


def maybe_inpaint(x: jax.Array, inpaint: Inpaint | None) -> jax.Array:
    """Returns `x` [B, H, D] with the known entries of `inpaint` written in (None: `x`)."""
    return x if inpaint is None else inpaint.apply(x)
