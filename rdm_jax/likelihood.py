"""RDM's likelihood of a plan: the KL between the forward posterior and the model's step.

* `kl_level`: the noised plan τ^i of one level of the check (its noise from
  fold_in(key, j));
* `step_kl`: KL(q(τ^{t−1}|τ^t, τ⁰) ‖ p_θ(τ^{t−1}|τ^t)) per row, given the model's τ⁰
  estimate;
* `plan_kl`: every level of a step set in one batched forward (`PlanKL`).

`plan_kl` and the planner's check (`phases.likelihood`) are two uses of these pieces, not
two implementations: the check is `plan_kl` of one plan with the planner's inpainting,
element mask and guidance (tests/test_step.py). `plan_kl` is not written over `phases`,
which sits above this module and needs a `PlannerSpec` (a replanning config, goal handling,
condition mask); `plan_kl` scores any batch of plans [B, H, D] of a bare `Diffusion`.

Indices follow `rdm_jax.schedule`'s conventions; KLs are in nats per trajectory element.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rdm_jax.denoiser import Diffusion, forwards_per_step, model_x0
from rdm_jax.schedule import Inpaint, Schedule, maybe_inpaint, q_posterior, q_sample


def kl_level(
    schedule: Schedule,
    key: jax.Array,
    x0: jax.Array,
    step: int | jax.Array,
    j: int | jax.Array,
    inpaint: Inpaint | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Level j of the likelihood check: (τ^i [B, H, D] inpainted, network index t [B]).

    τ^i ~ q(τ^i | τ⁰ = x0) for the plans x0 [B, H, D] at paper step i = `step` (in [1, N]),
    its noise drawn from fold_in(key, j), so one level can be recomputed alone. The one
    implementation of a likelihood level: `plan_kl` and the planner's check
    (`phases.kl_input`) both call it.
    """
    t = jnp.full((x0.shape[0],), jnp.asarray(step, jnp.int32) - 1, jnp.int32)
    noise = jax.random.normal(jax.random.fold_in(key, j), x0.shape, jnp.float32)
    return maybe_inpaint(q_sample(schedule, x0, t, noise), inpaint), t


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
