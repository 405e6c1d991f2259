"""Gaussian diffusion over trajectories: schedule, forward noising, posterior, sampling, KL.

Conventions (the same as Diffuser / Decision Diffuser):

* A schedule has `N` steps. Arrays are indexed by the *network index* `t ∈ [0, N-1]`; the
  paper's step `i ∈ [1, N]` is `t = i - 1`, and `i = 0` is the clean trajectory τ⁰.
  Public functions that take a "step" (`sample_from_trajectory(n=...)`, `plan_kl(steps=...)`)
  use the paper's numbering.
* Trajectories are `[batch, horizon, transition_dim]` float32 arrays in normalized space.
* A denoiser is any function `apply_fn(params, x [B, H, D], t [B], cond [B, C] | None,
  cond_mask [B] | None) -> [B, H, D]` that predicts ε (`predict_epsilon=True`) or τ⁰.
* "Denoiser forwards" count per-sample network evaluations: one guided step of a batch of
  one costs 2 (conditional + unconditional), even though both run as one batched call.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

ApplyFn = Callable[..., jax.Array]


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


def _maybe_inpaint(x: jax.Array, inpaint: Inpaint | None) -> jax.Array:
    return x if inpaint is None else inpaint.apply(x)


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


def reverse_step(
    schedule: Schedule,
    key: jax.Array,
    x0: jax.Array,
    x: jax.Array,
    ti: jax.Array,
    temperature: float | jax.Array = 1.0,
    inpaint: Inpaint | None = None,
) -> jax.Array:
    """One ancestral step τ^t → τ^{t−1} given the model's estimate of τ⁰.

    x_{t−1} = μ̃(x0, x_t) + 1[t > 0] · temperature · √β̃_t · z with z drawn from
    `fold_in(key, t)`, then the inpainting. Used by `denoise` and by schedulers that batch
    the network call of many episodes themselves.

    Args:
      x0: [B, H, D] estimate of τ⁰; x: [B, H, D] current τ^t; ti: int scalar index t.

    Returns:
      [B, H, D] τ^{t−1}.
    """
    t = jnp.full((x.shape[0],), ti, jnp.int32)
    mean, _, log_var = q_posterior(schedule, x0, x, t)
    noise = jax.random.normal(jax.random.fold_in(key, ti), x.shape, x.dtype)
    nonzero = (ti > 0).astype(x.dtype)
    x = mean + nonzero * temperature * jnp.exp(0.5 * log_var) * noise
    return _maybe_inpaint(x, inpaint)


def strided_steps(n: int, k: int) -> np.ndarray:
    """[k] int32 network indices of k evenly spaced reverse steps over [0, n), ascending.

    The "trailing" spacing (Lin et al. 2024, "Common Diffusion Noise Schedules and Sample
    Steps are Flawed", Table 2; `diffusers.DDIMScheduler(timestep_spacing="trailing")`):
    t_i = round(n − i·n/k) − 1 for i = 0, …, k − 1 (halves rounded up, exact integer
    arithmetic). The first step runs at the top index n − 1, the level the iterate is at
    (τ^N for a plan from scratch, τ^{N_f} for a repair), and the last step goes from index
    ≈ n/k − 1 to the clean plan. k = n gives every index n − 1, …, 0 (the full sampler).
    DDIM's own "uniform" skip (`range(0, n, n // k)`, Song et al. 2021, code) starts at
    n − n//k instead, a noise level the iterate is not at.
    """
    n, k = int(n), int(k)
    if n < 1 or not 1 <= k <= n:
        raise ValueError(f"strided_steps needs 1 <= k <= n; got n={n}, k={k}.")
    i = np.arange(k, dtype=np.int64)
    t = (2 * n * (k - i) + k) // (2 * k) - 1  # round(n (k − i) / k) − 1, halves up
    return np.asarray(t[::-1], np.int32)


def ddim_step(
    schedule: Schedule,
    key: jax.Array,
    x0: jax.Array,
    x: jax.Array,
    ti: jax.Array,
    ti_prev: jax.Array,
    eta: float | jax.Array = 0.0,
    temperature: float | jax.Array = 1.0,
    inpaint: Inpaint | None = None,
) -> jax.Array:
    """One DDIM step τ^t → τ^s (Song et al. 2021, eq. 12) from network index t to s < t.

    With ε̂ = (x_t − √ᾱ_t x̂0)/√(1 − ᾱ_t) (the ε consistent with x̂0 and x_t, so one formula
    serves ε- and τ⁰-models, and a clipped x̂0 gives the matching ε: diffusers'
    `use_clipped_model_output`):

      σ² = η² (1 − ᾱ_s)/(1 − ᾱ_t) · (1 − ᾱ_t/ᾱ_s),
      x_s = √ᾱ_s x̂0 + √(1 − ᾱ_s − σ²) ε̂ + temperature · σ · z,

    z drawn from `fold_in(key, t)` (as `reverse_step` draws it), ᾱ_{−1} = 1 (s = −1 is the
    clean plan: x_s = x̂0), then the inpainting. η = 0 is deterministic; η = 1 with s = t − 1
    is `reverse_step`'s ancestral step (σ² = β̃_t and the mean is μ̃(x̂0, x_t)), and with a
    strided s it is the respaced DDPM of Nichol & Dhariwal (2021) with variance β̃.

    Args:
      x0: [B, H, D] estimate of τ⁰; x: [B, H, D] current τ^t; ti: int scalar index t;
      ti_prev: int scalar index s in [−1, t − 1].

    Returns:
      [B, H, D] τ^s.
    """
    ac = schedule.alphas_cumprod
    a_t = ac[ti]
    a_s = jnp.where(ti_prev >= 0, ac[jnp.maximum(ti_prev, 0)], 1.0)
    eps = (x - jnp.sqrt(a_t) * x0) / jnp.sqrt(1.0 - a_t)
    var = jnp.square(eta) * (1.0 - a_s) / (1.0 - a_t) * (1.0 - a_t / a_s)
    noise = jax.random.normal(jax.random.fold_in(key, ti), x.shape, x.dtype)
    dir_coef = jnp.sqrt(jnp.maximum(1.0 - a_s - var, 0.0))
    x = jnp.sqrt(a_s) * x0 + dir_coef * eps + temperature * jnp.sqrt(var) * noise
    return _maybe_inpaint(x, inpaint)


class SampleOutput(NamedTuple):
    """Result of a denoising loop.

    Attributes:
      x0: [B, H, D] denoised trajectories (inpainted entries exact).
      n_forwards: int32 scalar, per-sample denoiser forwards spent (steps × passes).
    """

    x0: jax.Array
    n_forwards: jax.Array


def denoise(
    diffusion: Diffusion,
    params: Any,
    key: jax.Array,
    xn: jax.Array,
    n: int | jax.Array,
    *,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    temperature: float | jax.Array = 1.0,
    guidance_w: float | None = None,
) -> SampleOutput:
    """Runs the reverse process from paper step `n` down to 0.

    Step keys are `fold_in(key, t)` for network index t, so the noise drawn at a given
    index does not depend on where the loop started. No noise is added at t = 0.

    Args:
      xn: [B, H, D] trajectories at step n (inpainting is applied first).
      n: number of denoising steps, in [0, N]; may be traced (the loop becomes a
        while_loop, so one compiled function serves every n).
      cond: [B, C] condition (returns or goal) or None.
      inpaint: known entries, re-applied after every step.
      temperature: scale of the per-step noise (DD: 0.5, RDM's release: 0.1).
      guidance_w: classifier-free guidance weight (needs `cond`).

    Returns:
      SampleOutput with x0 [B, H, D] and the forwards spent.
    """
    check_step(n, diffusion.n_steps, "n")
    b = xn.shape[0]
    x = _maybe_inpaint(xn.astype(jnp.float32), inpaint)

    def body(j, x):
        ti = jnp.asarray(n, jnp.int32) - 1 - j
        t = jnp.full((b,), ti, jnp.int32)
        x0 = model_x0(diffusion, params, x, t, cond, guidance_w)
        return reverse_step(diffusion.schedule, key, x0, x, ti, temperature, inpaint)

    x = jax.lax.fori_loop(0, n, body, x)
    n_fw = jnp.asarray(n, jnp.int32) * forwards_per_step(cond, guidance_w)
    return SampleOutput(x0=x, n_forwards=n_fw)


def denoise_ddim(
    diffusion: Diffusion,
    params: Any,
    key: jax.Array,
    xn: jax.Array,
    steps: Sequence[int] | np.ndarray,
    *,
    eta: float | jax.Array = 0.0,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    temperature: float | jax.Array = 1.0,
    guidance_w: float | None = None,
) -> SampleOutput:
    """Runs DDIM steps at the network indices `steps` (ascending; e.g. `strided_steps`).

    The k = len(steps) steps go steps[k−1] → steps[k−2] → … → steps[0] → the clean plan,
    one denoiser evaluation each (`ddim_step`); `xn` [B, H, D] is at index steps[k−1].
    With steps = 0, …, n − 1 and η = 1 this is `denoise` from paper step n, to float
    rounding. Arguments otherwise as in `denoise`.

    Returns:
      SampleOutput with x0 [B, H, D] and the forwards spent (k × passes).
    """
    table = np.asarray(steps, np.int64)
    if table.ndim != 1 or table.size == 0 or np.any(np.diff(table) <= 0):
        raise ValueError(f"steps must be a non-empty increasing 1-D sequence; got {steps!r}.")
    if table[0] < 0 or table[-1] >= diffusion.n_steps:
        raise ValueError(f"steps must lie in [0, {diffusion.n_steps - 1}]; got {steps!r}.")
    k = int(table.size)
    table = jnp.asarray(table, jnp.int32)
    b = xn.shape[0]
    x = _maybe_inpaint(xn.astype(jnp.float32), inpaint)

    def body(j, x):
        r = k - j  # steps remaining, this one included
        ti = table[r - 1]
        ti_prev = jnp.where(r >= 2, table[jnp.maximum(r - 2, 0)], -1)
        x0 = model_x0(diffusion, params, x, jnp.full((b,), ti, jnp.int32), cond, guidance_w)
        return ddim_step(diffusion.schedule, key, x0, x, ti, ti_prev, eta, temperature, inpaint)

    x = jax.lax.fori_loop(0, k, body, x)
    return SampleOutput(x0=x, n_forwards=jnp.int32(k * forwards_per_step(cond, guidance_w)))


class Start(NamedTuple):
    """The start of a denoising run: its first iterate and the key of its steps.

    Attributes:
      x: [B, H, D] the iterate the first denoising step reads (inpainting applied).
      loop_key: key of the per-step noise (`reverse_step` draws fold_in(loop_key, t)).
    """

    x: jax.Array
    loop_key: jax.Array


def scratch_start(
    key: jax.Array,
    shape: Sequence[int],
    temperature: float | jax.Array = 1.0,
    inpaint: Inpaint | None = None,
) -> Start:
    """The start of a plan from scratch: τ^N ~ N(0, temperature² I) of `shape` (B, H, D).

    The one implementation of a scratch start: `sample_from_scratch` and the planner's
    scratch branch (`planner.PlannerCore.start`) both call it.
    """
    init_key, loop_key = jax.random.split(key)
    xn = temperature * jax.random.normal(init_key, tuple(shape), jnp.float32)
    return Start(_maybe_inpaint(xn, inpaint), loop_key)


def repair_start(
    schedule: Schedule,
    key: jax.Array,
    x0: jax.Array,
    n: int | jax.Array,
    renoise_scale: float | jax.Array = 1.0,
    inpaint: Inpaint | None = None,
) -> Start:
    """The start of a plan repair: the plan x0 [B, H, D] re-noised to paper step n.

    The one implementation of a repair start: `sample_from_trajectory` and the planner's
    future- and past-context branches both call it.
    """
    noise_key, loop_key = jax.random.split(key)
    xn = noise_to_step(schedule, noise_key, x0, n, renoise_scale)
    return Start(_maybe_inpaint(xn, inpaint), loop_key)


def kl_level(
    schedule: Schedule,
    key: jax.Array,
    x0: jax.Array,
    step: int | jax.Array,
    j: int | jax.Array,
    inpaint: Inpaint | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Level j of the likelihood check: (τ^i [B, H, D] inpainted, network index t [B]).

    τ^i ~ q(τ^i | τ⁰ = x0) at paper step i = `step`, its noise drawn from fold_in(key, j),
    so one level can be recomputed alone. The one implementation of a likelihood level:
    `plan_kl` and the planner's check (`planner.PlannerCore.kl_input`) both call it.
    """
    t = jnp.full((x0.shape[0],), jnp.asarray(step, jnp.int32) - 1, jnp.int32)
    noise = jax.random.normal(jax.random.fold_in(key, j), x0.shape, jnp.float32)
    return _maybe_inpaint(q_sample(schedule, x0, t, noise), inpaint), t


def sample_from_scratch(
    diffusion: Diffusion,
    params: Any,
    key: jax.Array,
    shape: Sequence[int],
    *,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    temperature: float | jax.Array = 1.0,
    guidance_w: float | None = None,
) -> SampleOutput:
    """Samples plans from Gaussian noise with all N steps.

    Args:
      shape: (B, H, D). The initial noise is N(0, temperature² I).

    Returns:
      SampleOutput with x0 [B, H, D].
    """
    start = scratch_start(key, shape, temperature, inpaint)
    return denoise(
        diffusion,
        params,
        start.loop_key,
        start.x,
        diffusion.n_steps,
        cond=cond,
        inpaint=inpaint,
        temperature=temperature,
        guidance_w=guidance_w,
    )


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


def sample_from_trajectory(
    diffusion: Diffusion,
    params: Any,
    key: jax.Array,
    x0: jax.Array,
    n: int | jax.Array,
    *,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    temperature: float | jax.Array = 1.0,
    renoise_scale: float | jax.Array = 1.0,
    guidance_w: float | None = None,
) -> SampleOutput:
    """Re-noises an existing plan to step n, then denoises n steps (RDM's plan repair).

    Unlike the public RDM release (which noises to N//3 and then denoises N steps), the
    number of denoising steps equals the noise level n.

    Args:
      x0: [B, H, D] existing plans; n: step in [0, N] (may be traced).
      renoise_scale: scale of the forward noise (1.0 = the true forward process).

    Returns:
      SampleOutput with x0 [B, H, D].
    """
    start = repair_start(diffusion.schedule, key, x0, n, renoise_scale, inpaint)
    return denoise(
        diffusion,
        params,
        start.loop_key,
        start.x,
        n,
        cond=cond,
        inpaint=inpaint,
        temperature=temperature,
        guidance_w=guidance_w,
    )


def step_kl(
    schedule: Schedule,
    x0: jax.Array,
    xt: jax.Array,
    t: jax.Array,
    x0_hat: jax.Array,
    mask: jax.Array | None = None,
) -> jax.Array:
    """KL(q(τ^{t−1}|τ^t, τ⁰) ‖ p_θ(τ^{t−1}|τ^t)) per row, averaged over (masked) elements.

    Both Gaussians have the variance β̃_t, so per element KL = (μ̃ − μ_θ)² / (2 β̃_t) with
    μ̃ = μ(τ⁰, τ^t) and μ_θ = μ(x0_hat, τ^t) (nats).

    Args:
      x0: [R, H, D] the plan; xt: [R, H, D] its noised version; t: [R] indices;
      x0_hat: [R, H, D] the model's τ⁰ estimate from xt; mask: optional [R, H, D] weights.

    Returns:
      [R] KL per row.
    """
    true_mean, var, _ = q_posterior(schedule, x0, xt, t)
    model_mean, _, _ = q_posterior(schedule, x0_hat, xt, t)
    kl = jnp.square(true_mean - model_mean) / (2.0 * jnp.maximum(var, 1e-20))
    if mask is None:
        return kl.mean(axis=(1, 2))
    w = jnp.asarray(mask, jnp.float32)
    return (kl * w).sum(axis=(1, 2)) / jnp.maximum(w.sum(axis=(1, 2)), 1.0)


class PlanKL(NamedTuple):
    """Per-step and mean plan KL, in nats per trajectory element.

    Attributes:
      per_step: [B, K] KL(q(τ^{i−1}|τ^i, τ⁰) ‖ p_θ(τ^{i−1}|τ^i)) for each step i of I,
        averaged over the (masked) elements of the trajectory.
      mean: [B] mean over the K steps (RDM's L_t).
      n_forwards: int32 scalar, per-sample denoiser forwards spent (K, or 2K guided).
    """

    per_step: jax.Array
    mean: jax.Array
    n_forwards: jax.Array


def plan_kl(
    diffusion: Diffusion,
    params: Any,
    key: jax.Array,
    x0: jax.Array,
    steps: Sequence[int],
    *,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    guidance_w: float | None = None,
    mask: jax.Array | None = None,
) -> PlanKL:
    """RDM's likelihood of a plan: KL between forward posterior and model step.

    For each paper step i ∈ `steps`: τ^i ~ q(τ^i | τ⁰), then
    KL(q(τ^{i−1} | τ^i, τ⁰) ‖ p_θ(τ^{i−1} | τ^i)). Both are Gaussians with the same
    variance β̃_i (p_θ uses the fixed posterior variance), so the log-variance terms cancel
    and, per element, KL = (μ̃ − μ_θ)² / (2 β̃_i), in nats. The result is averaged over the
    trajectory's elements (or over `mask`), so it does not grow with H or D. All K steps
    (and both guidance passes) run as one batched forward.

    Step i = 1 is refused: β̃_1 = 0 (clamped to 1e-20), so its KL is ~1e20 whatever the plan.

    Args:
      x0: [B, H, D] plans (normalized).
      steps: the step set I (static), each in [2, N].
      cond, guidance_w: as in `denoise`.
      inpaint: applied to each noised τ^i, as in training and sampling.
      mask: optional [B, H, D] or [H, D] weights of the elements to average over.

    Returns:
      PlanKL with per_step [B, K], mean [B], n_forwards.
    """
    steps = tuple(int(s) for s in steps)
    if not steps:
        raise ValueError("steps must name at least one diffusion step; got ().")
    for s in steps:
        if not 2 <= s <= diffusion.n_steps:
            raise ValueError(
                f"KL step {s} is outside [2, {diffusion.n_steps}] (N = {diffusion.n_steps}); "
                "step 1 has posterior variance β̃_1 = 0, so its KL is ~1e20."
            )
    k = len(steps)
    b, h, d = x0.shape
    sched = diffusion.schedule
    levels = [kl_level(sched, key, x0, s, j, inpaint) for j, s in enumerate(steps)]
    xt = jnp.concatenate([x for x, _ in levels])  # [K*B, H, D], step-major
    t = jnp.concatenate([t for _, t in levels])  # [K*B]
    xk = jnp.tile(x0, (k, 1, 1))  # [K*B, H, D]
    ck = None if cond is None else jnp.tile(cond, (k, 1))
    x0_hat = model_x0(diffusion, params, xt, t, ck, guidance_w)
    w = None if mask is None else jnp.tile(jnp.broadcast_to(mask, (b, h, d)), (k, 1, 1))
    kl = step_kl(sched, xk, xt, t, x0_hat, w)  # [K*B]
    per_step = kl.reshape(k, b).T  # [B, K]
    n_fw = jnp.asarray(k * forwards_per_step(cond, guidance_w), jnp.int32)
    return PlanKL(per_step=per_step, mean=per_step.mean(axis=1), n_forwards=n_fw)
