"""Tests of the plan KL (`rdm_jax.likelihood`): closed form, an independent NumPy oracle,
batching, masks and bad steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys
from toys import linear_apply, linear_diffusion

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import likelihood
from rdm_jax import model as model_lib
from rdm_jax import schedule as schedule_lib

B, H, D = 3, 8, 4  # D: the channels of conftest.linear_params


def test_kl_closed_form_matches_monte_carlo(linear_params):
    dif = linear_diffusion(n=20, predict_epsilon=True)
    n_mc = 4000
    x0 = jnp.tile(jax.random.normal(jax.random.PRNGKey(3), (1, H, D)) * 0.5, (n_mc, 1, 1))
    step = 6
    kl = likelihood.plan_kl(dif, linear_params, jax.random.PRNGKey(4), x0, (step,))
    closed = float(kl.per_step.mean())  # E over τ^i of the closed-form KL
    # Independent Monte-Carlo estimate of E_{τ^i} E_{y~q}[log q(y) − log p(y)].
    t = jnp.full((n_mc,), step - 1)
    ka, kb = jax.random.split(jax.random.PRNGKey(5))
    xt = schedule_lib.q_sample(dif.schedule, x0, t, jax.random.normal(ka, x0.shape))
    q_mean, q_var, _ = schedule_lib.q_posterior(dif.schedule, x0, xt, t)
    p_mean, p_logvar = denoiser_lib.p_mean_variance(dif, linear_params, xt, t)
    y = q_mean + jnp.sqrt(q_var) * jax.random.normal(kb, x0.shape)
    logq = -0.5 * (jnp.square(y - q_mean) / q_var + jnp.log(2 * jnp.pi * q_var))
    p_var = jnp.exp(p_logvar)
    logp = -0.5 * (jnp.square(y - p_mean) / p_var + jnp.log(2 * jnp.pi * p_var))
    mc = float((logq - logp).mean())
    assert closed > 0.05  # the hand-set model is wrong, so the KL is clearly positive
    assert mc == pytest.approx(closed, rel=0.05)


def test_kl_zero_for_true_posterior_mean():
    # A "network" that knows τ⁰ returns the exact ε for any τ^t, so μ_θ = μ̃ and KL = 0.
    dif_sched = schedule_lib.cosine_schedule(20)
    x0_true = jax.random.normal(jax.random.PRNGKey(6), (B, H, D)) * 0.5

    def oracle(params, x, t, cond, cond_mask):
        del params, cond, cond_mask
        ac = dif_sched.alphas_cumprod[t][:, None, None]
        x0 = jnp.tile(x0_true, (x.shape[0] // B, 1, 1))  # plan_kl stacks the K steps
        return (x - jnp.sqrt(ac) * x0) / jnp.sqrt(1 - ac)

    dif = denoiser_lib.Diffusion(schedule=dif_sched, apply_fn=oracle, predict_epsilon=True)
    kl = likelihood.plan_kl(dif, None, jax.random.PRNGKey(7), x0_true, (5, 10, 15))
    assert kl.per_step.shape == (B, 3)
    assert kl.mean.shape == (B,)
    np.testing.assert_allclose(kl.per_step, 0.0, atol=1e-6)
    assert int(kl.n_forwards) == 3
    # A different plan under the same oracle has a clearly positive KL.
    kl_other = likelihood.plan_kl(dif, None, jax.random.PRNGKey(7), x0_true + 0.5, (5, 10, 15))
    assert float(kl_other.mean.min()) > 1e-2


def test_kl_is_one_batched_forward_and_counts_guidance(linear_params):
    calls = []

    def recording(params, x, t, cond, cond_mask):
        calls.append(x.shape[0])
        return linear_apply(params, x, t, cond, cond_mask)

    dif = linear_diffusion(apply_fn=recording)
    x0 = jnp.zeros((B, H, D))
    cond = jnp.ones((B, 1))
    out = likelihood.plan_kl(
        dif, linear_params, jax.random.PRNGKey(0), x0, (2, 4, 6), cond=cond, guidance_w=1.2
    )
    assert calls == [2 * 3 * B]  # one call: 3 steps × (cond + uncond) × batch
    assert int(out.n_forwards) == 6


def test_kl_mask_averages_over_selected_entries(linear_params):
    dif = linear_diffusion()
    x0 = jax.random.normal(jax.random.PRNGKey(8), (B, H, D))
    key = jax.random.PRNGKey(9)
    full = likelihood.plan_kl(dif, linear_params, key, x0, (3,))
    ones = likelihood.plan_kl(dif, linear_params, key, x0, (3,), mask=jnp.ones((H, D)))
    np.testing.assert_allclose(full.per_step, ones.per_step, rtol=1e-6)
    first = likelihood.plan_kl(
        dif, linear_params, key, x0, (3,), mask=jnp.zeros((H, D)).at[0].set(1)
    )
    assert not np.allclose(first.per_step, full.per_step)


def test_kl_bad_steps(linear_params):
    dif = linear_diffusion(n=10)
    x0 = jnp.zeros((B, H, D))
    with pytest.raises(ValueError, match=r"KL step 11 is outside \[2, 10\]"):
        likelihood.plan_kl(dif, linear_params, jax.random.PRNGKey(0), x0, (5, 11))
    with pytest.raises(ValueError, match=r"KL step 0"):
        likelihood.plan_kl(dif, linear_params, jax.random.PRNGKey(0), x0, (0,))
    # β̃_1 = 0: step 1's KL would be ~1e20 whatever the plan.
    with pytest.raises(ValueError, match=r"KL step 1 is outside \[2, 10\].*β̃_1 = 0"):
        likelihood.plan_kl(dif, linear_params, jax.random.PRNGKey(0), x0, (1, 5))
    with pytest.raises(ValueError, match="at least one"):
        likelihood.plan_kl(dif, linear_params, jax.random.PRNGKey(0), x0, ())


# --- an independent NumPy oracle of plan_kl ------------------------------------------------


def _numpy_cosine_coefficients(n: int, s: float = 0.008) -> dict[str, np.ndarray]:
    """The cosine schedule's coefficients, written out in float64 NumPy.

    f(u) = cos²((u/N + s)/(1 + s) · π/2), u = 0..N;  β_t = min(1 − f(t+1)/f(t), 0.999);
    α_t = 1 − β_t;  ᾱ_t = ∏_{u≤t} α_u;  ᾱ_{t−1} with ᾱ_{−1} = 1;
    q(τ^{t−1} | τ^t, τ⁰) = N(c1_t τ⁰ + c2_t τ^t, β̃_t) with
    β̃_t = β_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t), c1_t = β_t √ᾱ_{t−1} / (1 − ᾱ_t),
    c2_t = (1 − ᾱ_{t−1}) √α_t / (1 − ᾱ_t)  (Ho et al. 2020, eq. 7).
    """
    u = np.arange(n + 1, dtype=np.float64)
    f = np.cos((u / n + s) / (1 + s) * np.pi / 2) ** 2
    beta = np.minimum(1.0 - f[1:] / f[:-1], 0.999)
    alpha = 1.0 - beta
    abar = np.cumprod(alpha)
    abar_prev = np.concatenate([[1.0], abar[:-1]])
    return dict(
        abar=abar,
        var=beta * (1.0 - abar_prev) / (1.0 - abar),
        c1=beta * np.sqrt(abar_prev) / (1.0 - abar),
        c2=(1.0 - abar_prev) * np.sqrt(alpha) / (1.0 - abar),
    )


def _numpy_plan_kl(apply_fn, params, key, x0, steps, n, *, cond, w, known, values, weights, clip):
    """[B, K] KL(q(τ^{i−1}|τ^i, τ⁰) ‖ p_θ(τ^{i−1}|τ^i)) per element, averaged over `weights`.

    Takes from the library only the documented noise of level j (standard normal from
    fold_in(key, j), kl_level's contract) and the network's raw output (`apply_fn`); the
    schedule, noising, inpainting, τ⁰ estimate (ε-prediction, classifier-free guidance
    ε_u + w (ε_c − ε_u), clipping), both posterior means and variances and the Gaussian KL
    are NumPy. The KL is the general one, log(σ_p/σ_q) + (σ_q² + (μ_q − μ_p)²)/(2σ_p²) − ½,
    so the test also checks that the variances cancel.
    """
    c = _numpy_cosine_coefficients(n)
    x0 = np.asarray(x0, np.float64)  # [B, H, D]
    b = x0.shape[0]
    out = np.zeros((b, len(steps)))
    for j, i in enumerate(steps):
        t = i - 1  # network index of paper step i
        eps = np.asarray(jax.random.normal(jax.random.fold_in(key, j), x0.shape), np.float64)
        xt = np.sqrt(c["abar"][t]) * x0 + np.sqrt(1.0 - c["abar"][t]) * eps
        xt = np.where(known, values, xt)  # inpainting
        tt = jnp.full((b,), t, jnp.int32)
        x32 = jnp.asarray(xt, jnp.float32)
        ones, zeros = jnp.ones((b,)), jnp.zeros((b,))
        e_c = np.asarray(apply_fn(params, x32, tt, cond, ones), np.float64)
        e_u = np.asarray(apply_fn(params, x32, tt, cond, zeros), np.float64)
        e = e_u + w * (e_c - e_u)
        x0_hat = np.sqrt(1.0 / c["abar"][t]) * xt - np.sqrt(1.0 / c["abar"][t] - 1.0) * e
        x0_hat = np.clip(x0_hat, -clip, clip)
        mu_q = c["c1"][t] * x0 + c["c2"][t] * xt
        mu_p = c["c1"][t] * x0_hat + c["c2"][t] * xt
        var_q = var_p = c["var"][t]
        kl = 0.5 * np.log(var_p / var_q) + (var_q + np.square(mu_q - mu_p)) / (2.0 * var_p) - 0.5
        out[:, j] = (kl * weights).sum(axis=(1, 2)) / weights.sum(axis=(1, 2))
    return out


@pytest.fixture(scope="module")
def random_mlp():
    """A randomly initialized tiny residual-MLP denoiser with returns conditioning."""
    mc = toys.tiny_model(architecture="mlp", mlp_width=32, mlp_depth=1, dim=8, horizon=8)
    model = model_lib.build_model(mc)
    params = model_lib.init_params(mc, jax.random.PRNGKey(21)).denoiser
    return mc, model.diffusion, params


@pytest.mark.parametrize("guidance_w", [None, 1.8])
def test_plan_kl_matches_an_independent_numpy_oracle(random_mlp, guidance_w):
    mc, dif, params = random_mlp
    b, h, d, n = 4, mc.horizon, mc.transition_dim, mc.n_diffusion_steps
    steps = (2, 5, 9, n)
    k_plan, k_cond, k_kl = jax.random.split(jax.random.PRNGKey(22), 3)
    x0 = 0.6 * jax.random.normal(k_plan, (b, h, d))
    cond = jax.random.uniform(k_cond, (b, mc.cond_dim))
    start = 0.1 * jnp.arange(b * d, dtype=jnp.float32).reshape(b, d)
    inpaint = schedule_lib.inpaint_states(b, h, d, {0: start})
    weights = np.ones((b, h, d))
    weights[:, 0] = 0.0  # average over the entries that are not inpainted
    got = likelihood.plan_kl(
        dif,
        params,
        k_kl,
        x0,
        steps,
        cond=cond,
        inpaint=inpaint,
        guidance_w=guidance_w,
        mask=jnp.asarray(weights),
    )
    want = _numpy_plan_kl(
        dif.apply_fn,
        params,
        k_kl,
        x0,
        steps,
        n,
        cond=cond,
        w=1.0 if guidance_w is None else guidance_w,  # w = 1: the conditional pass alone
        known=np.asarray(jnp.broadcast_to(inpaint.mask, (b, h, d))),
        values=np.asarray(inpaint.values, np.float64),
        weights=weights,
        clip=1.0,  # tiny_model's clip_denoised
    )
    assert got.per_step.shape == (b, len(steps)) and got.mean.shape == (b,)
    assert want.min() > 1e-3  # a random network is far from the posterior: the KL is not 0
    np.testing.assert_allclose(np.asarray(got.per_step), want, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(got.mean), want.mean(axis=1), rtol=1e-5)
    assert int(got.n_forwards) == len(steps) * (1 if guidance_w is None else 2)
