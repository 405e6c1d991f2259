"""Sampling plans: one reverse step (ancestral, DDIM or DPM-Solver++), the starts, the loops.

* `reverse_step` / `ddim_step` / `dpmpp_2m_step`: one step τ^t → τ^{t−1} (or τ^s) from the
  model's τ⁰ estimate (and, for the multistep solver, the previous step's);
  `strided_steps` / `logsnr_steps`: the network indices of a k-step strided run.
* `scratch_start` / `repair_start`: the first iterate of a plan from noise or of a repair.
* `denoise` / `denoise_ddim` / `denoise_dpmpp_2m`: the loops; `sample_from_scratch` /
  `sample_from_trajectory`: a start and a loop.

Step keys are `fold_in(key, t)` for network index t (`rdm_jax.schedule`'s conventions), so
the noise drawn at an index does not depend on where a loop started.

The planner's plan updates use the same pieces one reverse step per tick (`phases.reverse`
calls `reverse_step` / `ddim_step`, its starts are `scratch_start` / `repair_start`), so a
scheduler can batch one row of many episodes; `denoise` is the whole loop for a batch
[B, H, D] of a bare `Diffusion`. It is not written over `phases`, which sits above this
module and needs a `PlannerSpec`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax.denoiser import Diffusion, forwards_per_step, model_x0
from rdm_jax.schedule import (
    Inpaint,
    Schedule,
    check_step,
    maybe_inpaint,
    noise_to_step,
    q_posterior,
)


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
    return maybe_inpaint(x, inpaint)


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


def logsnr_steps(alphas_cumprod: np.ndarray, n: int, k: int) -> np.ndarray:
    """[k] int32 network indices of k reverse steps over [0, n), evenly spaced in log-SNR.

    λ_t = log(√ᾱ_t / √(1 − ᾱ_t)); the targets λ_(i) run evenly from λ_(n−1) (the top index, the
    level the iterate is at) to λ_0, and each is the index whose λ is nearest. Where two
    targets share an index (λ changes fastest at the top of a cosine schedule, so the
    upper targets crowd its last few indices), later ones move down to the next free index,
    so the k indices are distinct: the top is n − 1 and the last step runs from index 0 (or
    the lowest left) to the clean plan. The uniform-λ steps of DPM-Solver (Lu et al. 2022,
    "DPM-Solver: A Fast ODE Solver for Diffusion Probabilistic Model Sampling in Around 10
    Steps", §3.3; diffusers' `use_lu_lambdas`). k = n gives every index. Ascending.

    Args:
      alphas_cumprod: [N] ᾱ of the schedule (N >= n).
    """
    n, k = int(n), int(k)
    ac = np.asarray(alphas_cumprod, np.float64)
    if n < 1 or not 1 <= k <= n or n > ac.shape[0]:
        raise ValueError(f"logsnr_steps needs 1 <= k <= n <= N = {ac.shape[0]}; got n={n}, k={k}.")
    lam = 0.5 * (np.log(ac[:n]) - np.log1p(-ac[:n]))  # [n], decreasing in t
    targets = np.linspace(lam[n - 1], lam[0], k)  # top first
    t = np.empty(k, np.int64)
    for i, target in enumerate(targets):
        nearest = int(np.argmin(np.abs(lam - target)))
        # Distinct and descending: at most one below the previous, and room for the rest.
        upper = n - 1 if i == 0 else t[i - 1] - 1
        t[i] = max(min(nearest, upper), k - 1 - i)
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
    return maybe_inpaint(x, inpaint)


def dpmpp_2m_step(
    schedule: Schedule,
    x0: jax.Array,
    x: jax.Array,
    ti: jax.Array,
    ti_prev: jax.Array,
    x0_last: jax.Array | None = None,
    ti_last: jax.Array | int = -1,
    inpaint: Inpaint | None = None,
) -> jax.Array:
    """One DPM-Solver++(2M) step τ^t → τ^s from network index t to s < t (deterministic).

    Lu et al. 2022, "DPM-Solver++: Fast Solver for Guided Sampling of Diffusion Probabilistic
    Models", Algorithm 2 (data prediction, multistep, second order). With α_i = √ᾱ_i,
    σ_i = √(1 − ᾱ_i), λ_i = log(α_i / σ_i), h = λ_s − λ_t:

      first order:  D = x̂0                                   (= `ddim_step` at η = 0)
      second order: r = (λ_t − λ_u) / h,  D = (1 + 1/(2r)) x̂0 − 1/(2r) x̂0_u
      x_s = (σ_s / σ_t) x_t − α_s (e^{−h} − 1) D,

    where x̂0_u = `x0_last` is the estimate of the previous step, at index u = `ti_last`.
    The step is first order where there is no previous step (u <= t, e.g. −1: an update's
    first step) and on the last step to the clean plan (s = −1: x_s = x̂0, as
    `diffusers.DPMSolverMultistepScheduler(final_sigmas_type="zero")` ends). No noise is
    drawn. Then the inpainting, as in `ddim_step`; a clipped x̂0 enters as it is (the
    solver's data prediction, thresholded as in the paper's guided sampling).

    Args:
      x0: [B, H, D] estimate of τ⁰ at t; x: [B, H, D] current τ^t; ti: int scalar index t;
      ti_prev: int scalar index s in [−1, t − 1]; x0_last: [B, H, D] the previous step's
      estimate (None: first order); ti_last: int scalar index u of that step (> t).

    Returns:
      [B, H, D] τ^s.
    """
    ac = schedule.alphas_cumprod

    def lam_alpha_sigma(i):
        a = ac[jnp.clip(i, 0, ac.shape[0] - 1)]
        alpha, sigma = jnp.sqrt(a), jnp.sqrt(1.0 - a)
        return jnp.log(alpha) - jnp.log(sigma), alpha, sigma

    lam_t, _, sigma_t = lam_alpha_sigma(ti)
    lam_s, alpha_s, sigma_s = lam_alpha_sigma(ti_prev)
    h = lam_s - lam_t
    final = ti_prev < 0
    d = x0
    if x0_last is not None:
        lam_u, _, _ = lam_alpha_sigma(ti_last)
        second = (jnp.asarray(ti_last) > ti) & ~final
        r = jnp.where(second, (lam_t - lam_u) / h, 1.0)
        d = jnp.where(second, (1.0 + 0.5 / r) * x0 - (0.5 / r) * x0_last, x0)
    x_s = (sigma_s / sigma_t) * x - alpha_s * jnp.expm1(-h) * d
    x = jnp.where(final, x0, x_s)
    return maybe_inpaint(x, inpaint)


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
    x = maybe_inpaint(xn.astype(jnp.float32), inpaint)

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

    def step(x0, x, ti, ti_prev, x0_last, ti_last):
        del x0_last, ti_last  # Unused: one-step method.
        return ddim_step(diffusion.schedule, key, x0, x, ti, ti_prev, eta, temperature, inpaint)

    return _strided_loop(diffusion, params, xn, steps, cond, inpaint, guidance_w, step)


def denoise_dpmpp_2m(
    diffusion: Diffusion,
    params: Any,
    xn: jax.Array,
    steps: Sequence[int] | np.ndarray,
    *,
    cond: jax.Array | None = None,
    inpaint: Inpaint | None = None,
    guidance_w: float | None = None,
) -> SampleOutput:
    """Runs DPM-Solver++(2M) steps at the network indices `steps` (ascending).

    As `denoise_ddim` with `dpmpp_2m_step`: steps[k−1] → … → steps[0] → the clean plan, one
    denoiser evaluation each; the first step and the last are first order. Deterministic,
    so there is no key. `xn` [B, H, D] is at index steps[k−1].

    Returns:
      SampleOutput with x0 [B, H, D] and the forwards spent (k × passes).
    """

    def step(x0, x, ti, ti_prev, x0_last, ti_last):
        return dpmpp_2m_step(diffusion.schedule, x0, x, ti, ti_prev, x0_last, ti_last, inpaint)

    return _strided_loop(diffusion, params, xn, steps, cond, inpaint, guidance_w, step)


def _strided_loop(diffusion, params, xn, steps, cond, inpaint, guidance_w, step) -> SampleOutput:
    """The loop of `denoise_ddim` / `denoise_dpmpp_2m` over the checked table `steps`.

    `step(x0, x, t, s, x0_last, u) -> x_s` is one reverse step from index t to s (−1: the
    clean plan) given the τ⁰ estimate x0 at t, the previous step's estimate x0_last and its
    index u (−1 at the first step, x0_last then zeros).
    """
    table = _check_table(diffusion, steps)
    k = int(table.size)
    table = jnp.asarray(table, jnp.int32)
    b = xn.shape[0]
    x = maybe_inpaint(xn.astype(jnp.float32), inpaint)

    def body(j, carry):
        x, x0_last = carry
        r = k - j  # steps remaining, this one included
        ti = table[r - 1]
        ti_prev = jnp.where(r >= 2, table[jnp.maximum(r - 2, 0)], -1)
        ti_last = jnp.where(r < k, table[jnp.minimum(r, k - 1)], -1)
        x0 = model_x0(diffusion, params, x, jnp.full((b,), ti, jnp.int32), cond, guidance_w)
        return step(x0, x, ti, ti_prev, x0_last, ti_last), x0

    x, _ = jax.lax.fori_loop(0, k, body, (x, jnp.zeros_like(x)))
    return SampleOutput(x0=x, n_forwards=jnp.int32(k * forwards_per_step(cond, guidance_w)))


def _check_table(diffusion: Diffusion, steps) -> np.ndarray:
    """`steps` as an int64 array, checked: non-empty, increasing, within [0, N − 1]."""
    table = np.asarray(steps, np.int64)
    if table.ndim != 1 or table.size == 0 or np.any(np.diff(table) <= 0):
        raise ValueError(f"steps must be a non-empty increasing 1-D sequence; got {steps!r}.")
    if table[0] < 0 or table[-1] >= diffusion.n_steps:
        raise ValueError(f"steps must lie in [0, {diffusion.n_steps - 1}]; got {steps!r}.")
    return table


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
    scratch branch (`phases.start`) both call it.
    """
    init_key, loop_key = jax.random.split(key)
    xn = temperature * jax.random.normal(init_key, tuple(shape), jnp.float32)
    return Start(maybe_inpaint(xn, inpaint), loop_key)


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
    return Start(maybe_inpaint(xn, inpaint), loop_key)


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
