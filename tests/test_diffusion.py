"""Tests of the schedule, forward process, posterior, the denoiser's τ⁰ estimate and sampling.

The plan KL (`rdm_jax.likelihood`) is tested in test_likelihood.py with the same toy model."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toys import linear_apply, linear_diffusion

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import sampling
from rdm_jax import schedule as schedule_lib

B, H, D = 3, 8, 4  # D: the channels of conftest.linear_params


# --- schedule -----------------------------------------------------------------------------


def test_cosine_schedule_golden_n2():
    # N = 2, s = 0.008: f(t) = cos²((t/2 + s)/(1 + s) · π/2) for t = 0, 1, 2.
    # ᾱ(1) = f(1)/f(0); β_0 = 1 − ᾱ(1); ᾱ(2) = f(2)/f(0) = cos²(π/2)/f(0) = 0, so
    # β_1 = 1 − 0 = 1 → clipped to 0.999.
    s = 0.008
    f = lambda t: math.cos((t / 2 + s) / (1 + s) * math.pi / 2) ** 2
    b0 = 1 - f(1) / f(0)
    betas = schedule_lib.cosine_betas(2)
    np.testing.assert_allclose(betas, [b0, 0.999], rtol=1e-12)
    # Numerically: f(0) = cos²(0.0124666) = 0.99984459, f(1) = cos²(0.7916267) = 0.49373...
    assert 0.50 < b0 < 0.51


def test_cosine_schedule_properties():
    betas = schedule_lib.cosine_betas(200)
    assert betas.shape == (200,)
    assert np.all(np.diff(betas) > 0)  # noise increases monotonically
    assert betas[-1] == pytest.approx(0.999)
    sched = schedule_lib.cosine_schedule(200)
    ac = np.asarray(sched.alphas_cumprod)
    np.testing.assert_allclose(ac, np.cumprod(1 - betas), rtol=1e-5)
    assert sched.n_steps == 200


def test_posterior_coefficients_golden():
    # betas = (0.1, 0.2): α = (0.9, 0.8), ᾱ = (0.9, 0.72), ᾱ_prev = (1, 0.9).
    # β̃_t = β_t (1 − ᾱ_prev)/(1 − ᾱ): (0.1·0/0.1, 0.2·0.1/0.28) = (0, 1/14).
    # c1 = β_t √ᾱ_prev/(1 − ᾱ): (0.1·1/0.1, 0.2·√0.9/0.28) = (1, 0.6776309).
    # c2 = (1 − ᾱ_prev) √α_t/(1 − ᾱ): (0, 0.1·√0.8/0.28) = (0, 0.3194383).
    sched = schedule_lib.schedule_from_betas(np.array([0.1, 0.2]))
    np.testing.assert_allclose(sched.alphas_cumprod, [0.9, 0.72], rtol=1e-6)
    np.testing.assert_allclose(sched.alphas_cumprod_prev, [1.0, 0.9], rtol=1e-6)
    np.testing.assert_allclose(sched.posterior_variance, [0.0, 1 / 14], atol=1e-7)
    np.testing.assert_allclose(sched.posterior_mean_coef1, [1.0, 0.6776309], rtol=1e-6)
    np.testing.assert_allclose(sched.posterior_mean_coef2, [0.0, 0.3194383], atol=1e-6)
    # log clamped at 1e-20 where β̃ = 0.
    np.testing.assert_allclose(sched.posterior_log_variance_clipped[0], math.log(1e-20), rtol=1e-6)


def test_q_sample_and_x0_from_eps_invert():
    sched = schedule_lib.cosine_schedule(20)
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    x0 = jax.random.normal(k1, (B, H, D))
    eps = jax.random.normal(k2, (B, H, D))
    t = jnp.array([0, 7, 19])
    xt = schedule_lib.q_sample(sched, x0, t, eps)
    # Golden for one entry: √ᾱ_7 x0 + √(1 − ᾱ_7) ε.
    ac7 = float(sched.alphas_cumprod[7])
    np.testing.assert_allclose(
        xt[1, 2, 3], math.sqrt(ac7) * x0[1, 2, 3] + math.sqrt(1 - ac7) * eps[1, 2, 3], rtol=1e-5
    )
    np.testing.assert_allclose(schedule_lib.x0_from_eps(sched, xt, t, eps), x0, atol=2e-3)


def test_posterior_mean_is_exact_bayes_for_gaussian_prior():
    # With x0 known, q(x_{t-1} | x_t, x0) must be consistent with the forward process:
    # E[x_{t-1} | x0] = √ᾱ_{t-1} x0 when averaging the posterior mean over x_t.
    sched = schedule_lib.cosine_schedule(10)
    x0 = jnp.full((20000, 1, 1), 0.7)
    t = jnp.full((20000,), 5)
    eps = jax.random.normal(jax.random.PRNGKey(2), x0.shape)
    xt = schedule_lib.q_sample(sched, x0, t, eps)
    mean, var, _ = schedule_lib.q_posterior(sched, x0, xt, t)
    np.testing.assert_allclose(
        float(mean.mean()), 0.7 * math.sqrt(float(sched.alphas_cumprod_prev[5])), atol=5e-3
    )
    # The posterior variance does not depend on x0 or x_t: β̃_5 = β_5 (1 − ᾱ_4) / (1 − ᾱ_5).
    betas, ac = schedule_lib.cosine_betas(10), np.cumprod(1 - schedule_lib.cosine_betas(10))
    assert var.shape == (20000, 1, 1)
    np.testing.assert_allclose(var, betas[5] * (1 - ac[4]) / (1 - ac[5]), rtol=1e-5)


# --- sampling ---------------------------------------------------------------------------


def _inpaint():
    start = jnp.arange(B * 2, dtype=jnp.float32).reshape(B, 2) / 7.0
    goal = -jnp.ones((B, 2)) * 0.3
    return schedule_lib.inpaint_states(B, H, D, {0: start, -1: goal}, channel_offset=1)


@pytest.mark.parametrize("predict_epsilon", [True, False])
def test_sampling_keeps_inpainted_entries_exact(linear_params, predict_epsilon):
    dif = linear_diffusion(predict_epsilon=predict_epsilon, clip=1.0)
    inp = _inpaint()
    out = sampling.sample_from_scratch(
        dif, linear_params, jax.random.PRNGKey(0), (B, H, D), inpaint=inp, temperature=0.5
    )
    assert out.x0.shape == (B, H, D)
    np.testing.assert_array_equal(out.x0[:, 0, 1:3], inp.values[:, 0, 1:3])
    np.testing.assert_array_equal(out.x0[:, -1, 1:3], inp.values[:, -1, 1:3])
    assert int(out.n_forwards) == 10
    assert bool(jnp.all(jnp.isfinite(out.x0)))


def test_inpaint_states_bad_shapes():
    with pytest.raises(ValueError, match="shape"):
        schedule_lib.inpaint_states(B, H, D, {0: jnp.zeros((B + 1, 2))})
    with pytest.raises(ValueError, match="channel_offset"):
        schedule_lib.inpaint_states(B, H, D, {0: jnp.zeros((B, 2))}, channel_offset=3)
    with pytest.raises(ValueError, match="outside a horizon"):
        schedule_lib.inpaint_states(B, H, D, {H: jnp.zeros((B, 2))})


def test_the_key_alone_decides_the_sample(linear_params):
    dif = linear_diffusion()
    run = lambda k: (
        sampling.sample_from_scratch(dif, linear_params, k, (B, H, D), temperature=0.7).x0
    )
    a = jax.jit(run)(jax.random.PRNGKey(3))
    # Op by op (another program, traced anew): the same sample, so no draw comes from
    # anything but the key (a trace-time or host-side draw would differ here).
    with jax.disable_jit():
        eager = run(jax.random.PRNGKey(3))
    np.testing.assert_allclose(a, eager, rtol=1e-5, atol=1e-5)
    c = jax.jit(run)(jax.random.PRNGKey(4))
    assert not np.allclose(a, c)
    # Rows of one batch draw their own noise.
    assert not np.allclose(a[0], a[1])


def test_jit_matches_no_jit(linear_params):
    dif = linear_diffusion()
    x0 = jax.random.normal(jax.random.PRNGKey(10), (B, H, D))
    inp = _inpaint()

    def run(key):
        return sampling.sample_from_trajectory(
            dif, linear_params, key, x0, 4, inpaint=inp, temperature=0.5, guidance_w=None
        ).x0

    key = jax.random.PRNGKey(11)
    np.testing.assert_allclose(run(key), jax.jit(run)(key), rtol=1e-5, atol=1e-5)


def test_second_call_does_not_retrace(linear_params):
    dif = linear_diffusion()
    traces = []

    def run(key, x0, n, temperature):
        traces.append(1)
        return sampling.sample_from_trajectory(
            dif, linear_params, key, x0, n, temperature=temperature
        ).x0

    f = jax.jit(run)
    x0 = jnp.zeros((B, H, D))
    f(jax.random.PRNGKey(0), x0, jnp.int32(3), jnp.float32(0.5))
    f(jax.random.PRNGKey(1), x0 + 1, jnp.int32(7), jnp.float32(0.1))
    assert len(traces) == 1


def test_traced_n_matches_static_n(linear_params):
    dif = linear_diffusion()
    x0 = jax.random.normal(jax.random.PRNGKey(12), (B, H, D))
    key = jax.random.PRNGKey(13)
    static = sampling.sample_from_trajectory(dif, linear_params, key, x0, 5).x0
    traced = jax.jit(lambda n: sampling.sample_from_trajectory(dif, linear_params, key, x0, n).x0)(
        jnp.int32(5)
    )
    np.testing.assert_allclose(static, traced, rtol=1e-5, atol=1e-6)


def test_zero_steps_returns_plan_with_inpainting(linear_params):
    dif = linear_diffusion()
    x0 = jax.random.normal(jax.random.PRNGKey(14), (B, H, D))
    inp = _inpaint()
    out = sampling.sample_from_trajectory(
        dif, linear_params, jax.random.PRNGKey(0), x0, 0, inpaint=inp
    )
    np.testing.assert_array_equal(out.x0, inp.apply(x0))
    assert int(out.n_forwards) == 0


def test_step_outside_range_raises(linear_params):
    dif = linear_diffusion(n=10)
    x0 = jnp.zeros((B, H, D))
    with pytest.raises(ValueError, match=r"outside \[0, 10\]"):
        sampling.sample_from_trajectory(dif, linear_params, jax.random.PRNGKey(0), x0, 11)
    with pytest.raises(ValueError, match=r"outside \[0, 10\]"):
        sampling.denoise(dif, linear_params, jax.random.PRNGKey(0), x0, -1)
    with pytest.raises(ValueError, match="integer"):
        sampling.denoise(dif, linear_params, jax.random.PRNGKey(0), x0, 2.5)


def test_guidance_is_one_batched_forward_and_w1_is_conditional(linear_params):
    shapes = []

    def recording(params, x, t, cond, cond_mask):
        shapes.append(x.shape[0])
        return linear_apply(params, x, t, cond, cond_mask)

    dif = linear_diffusion(apply_fn=recording)
    x = jax.random.normal(jax.random.PRNGKey(15), (B, H, D))
    t = jnp.full((B,), 4)
    cond = jnp.full((B, 1), 2.0)
    guided = denoiser_lib.model_x0(dif, linear_params, x, t, cond, guidance_w=1.0)
    assert shapes == [2 * B]
    plain = denoiser_lib.model_x0(dif, linear_params, x, t, cond)
    np.testing.assert_allclose(guided, plain, rtol=1e-5, atol=1e-5)
    strong = denoiser_lib.model_x0(dif, linear_params, x, t, cond, guidance_w=3.0)
    assert not np.allclose(strong, plain)


def test_clip_value_bounds_x0(linear_params):
    dif = linear_diffusion(predict_epsilon=False, clip=0.25)
    x = 10 * jax.random.normal(jax.random.PRNGKey(16), (B, H, D))
    x0 = denoiser_lib.model_x0(
        dif, {**linear_params, "b": linear_params["b"] + 5}, x, jnp.zeros(B, int)
    )
    assert float(jnp.abs(x0).max()) <= 0.25
