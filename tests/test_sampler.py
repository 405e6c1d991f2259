"""The strided samplers (`sampling.ddim_step`, `sampling.dpmpp_2m_step`,
`ReplanConfig.sampler`): math, counts, wiring."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import phases, rollout, sampling, scheduler
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import schedule as schedule_lib
from rdm_jax.envs.wrappers import InterventionWrapper
from rdm_jax.plan_state import ReplanStart

N = 10
SCHED = schedule_lib.cosine_schedule(N)
SHAPE = (2, 6, 3)


def _net(predict_epsilon: bool, clip: float | None = None) -> denoiser_lib.Diffusion:
    """A fixed nonlinear 'network' that mixes positions and depends on t."""

    def apply(params, x, t, cond, cond_mask):
        del params, cond, cond_mask
        tt = t.astype(jnp.float32)[:, None, None]
        return jnp.tanh(0.7 * x + 0.3 * jnp.roll(x, 1, axis=1) + 0.05 * tt) * (1 + 0.02 * tt)

    return denoiser_lib.Diffusion(SCHED, apply, predict_epsilon=predict_epsilon, clip_value=clip)


# --- The strided table -----------------------------------------------------------------------


def test_strided_steps_trailing_golden():
    # t_i = round(n − i n / k) − 1: n = 20, k = 5: 20, 16, 12, 8, 4 minus 1.
    np.testing.assert_array_equal(sampling.strided_steps(20, 5), [3, 7, 11, 15, 19])
    # n = 20, k = 10: a stride of 2 ending at index 1.
    np.testing.assert_array_equal(sampling.strided_steps(20, 10), np.arange(1, 20, 2))
    # n = 256, k = 64 (U-Maze): stride 4 from the top index 255 down to 3.
    np.testing.assert_array_equal(sampling.strided_steps(256, 64), np.arange(3, 256, 4))
    # n = 10, k = 4: 10, 7.5, 5, 2.5 rounded (halves up) = 10, 8, 5, 3; minus 1.
    np.testing.assert_array_equal(sampling.strided_steps(10, 4), [2, 4, 7, 9])
    # k = n: every index (the full sampler).
    np.testing.assert_array_equal(sampling.strided_steps(7, 7), np.arange(7))
    for n in (1, 3, 20, 200, 256):
        for k in range(1, n + 1, max(1, n // 7)):
            t = sampling.strided_steps(n, k)
            assert t.shape == (k,) and t[-1] == n - 1 and t[0] >= 0
            assert np.all(np.diff(t) > 0)


@pytest.mark.parametrize("n,k", [(10, 0), (10, 11), (0, 1)])
def test_strided_steps_rejects_bad_counts(n, k):
    with pytest.raises(ValueError, match=r"1 <= k <= n"):
        sampling.strided_steps(n, k)


def test_logsnr_steps_are_distinct_and_even_in_log_snr():
    ac = np.asarray(schedule_lib.cosine_schedule(256).alphas_cumprod, np.float64)
    lam = 0.5 * np.log(ac / (1 - ac))
    for n, k in [(256, 16), (256, 64), (80, 10), (20, 5), (7, 7), (10, 1), (10, 2)]:
        t = sampling.logsnr_steps(ac, n, k)
        assert t.shape == (k,) and t.dtype == np.int32
        assert t[-1] == n - 1 and np.all(np.diff(t) > 0) and t[0] >= 0
        if k >= 2:
            assert t[0] == 0  # the last step runs from index 0 to the clean plan
    np.testing.assert_array_equal(sampling.logsnr_steps(ac, 7, 7), np.arange(7))
    # Below the crowded top, each index is the nearest to its even-λ target: with k = 16
    # over 256 the targets are λ_255 + i (λ_0 − λ_255)/15.
    t = sampling.logsnr_steps(ac, 256, 16)[::-1]  # top first
    targets = np.linspace(lam[255], lam[0], 16)
    free = t < t.max() - 8  # past the indices the top's targets share
    assert free.sum() >= 8
    for ti, target in zip(t[free], targets[free], strict=True):
        assert ti == np.argmin(np.abs(lam[:256] - target))


@pytest.mark.parametrize("n,k", [(10, 0), (10, 11), (0, 1), (300, 4)])
def test_logsnr_steps_rejects_bad_counts(n, k):
    ac = np.asarray(schedule_lib.cosine_schedule(256).alphas_cumprod)
    with pytest.raises(ValueError, match=r"1 <= k <= n <= N = 256"):
        sampling.logsnr_steps(ac, n, k)


# --- The step ---------------------------------------------------------------------------------


@pytest.mark.parametrize("ti", range(N))
def test_ddim_eta1_one_step_is_the_ancestral_step(ti):
    # With s = t − 1 and η = 1: σ² = (1 − ᾱ_s)/(1 − ᾱ_t) · β_t = β̃_t and
    # √(1 − ᾱ_s − σ²) = (1 − ᾱ_s)√α_t/√(1 − ᾱ_t), so √ᾱ_s x̂0 + √(1 − ᾱ_s − σ²) ε̂ is
    # c1 x̂0 + c2 x_t (the posterior mean): the same step as `reverse_step`, same noise draw.
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(ti), 3)
    x0 = jax.random.normal(k1, SHAPE)
    x = jax.random.normal(k2, SHAPE)
    ddpm = sampling.reverse_step(SCHED, k3, x0, x, jnp.int32(ti), 0.7)
    ddim = sampling.ddim_step(SCHED, k3, x0, x, jnp.int32(ti), jnp.int32(ti - 1), 1.0, 0.7)
    np.testing.assert_allclose(ddim, ddpm, rtol=2e-5, atol=2e-5)


def test_ddim_eta0_with_the_true_x0_follows_the_forward_path():
    # η = 0, x_t = √ᾱ_t x0 + √(1−ᾱ_t) ε exactly: x_s = √ᾱ_s x0 + √(1−ᾱ_s) ε (same ε).
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    x0 = jax.random.normal(k1, SHAPE)
    eps = jax.random.normal(k2, SHAPE)
    t, s = 8, 3
    xt = schedule_lib.q_sample(SCHED, x0, jnp.full((2,), t), eps)
    xs = sampling.ddim_step(SCHED, k1, x0, xt, jnp.int32(t), jnp.int32(s), 0.0, 1.0)
    np.testing.assert_allclose(
        xs, schedule_lib.q_sample(SCHED, x0, jnp.full((2,), s), eps), atol=1e-5
    )
    # The last step (s = −1) returns x̂0 whatever η.
    x_clean = sampling.ddim_step(SCHED, k1, x0, xt, jnp.int32(t), jnp.int32(-1), 1.0, 1.0)
    np.testing.assert_allclose(x_clean, x0, atol=1e-6)


def test_ddim_epsilon_model_recovers_the_network_epsilon():
    # For an ε-model without clipping, ε̂ = (x_t − √ᾱ_t x̂0)/√(1 − ᾱ_t) is the network's ε, so
    # the η = 0 step equals eq. 12 written with the network output directly.
    dif = _net(True)
    x = jax.random.normal(jax.random.PRNGKey(1), SHAPE)
    t, s = 7, 2
    tb = jnp.full((2,), t)
    eps = dif.apply_fn(None, x, tb, None, None)
    x0 = denoiser_lib.model_x0(dif, None, x, tb)
    a_t, a_s = SCHED.alphas_cumprod[t], SCHED.alphas_cumprod[s]
    want = jnp.sqrt(a_s) * (x - jnp.sqrt(1 - a_t) * eps) / jnp.sqrt(a_t) + jnp.sqrt(1 - a_s) * eps
    got = sampling.ddim_step(SCHED, jax.random.PRNGKey(2), x0, x, jnp.int32(t), jnp.int32(s))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("predict_epsilon,clip", [(True, None), (False, 1.0), (True, 1.0)])
def test_ddim_all_steps_eta1_is_denoise(predict_epsilon, clip):
    # Both parameterisations: the full table at η = 1 is the ancestral loop, to rounding.
    dif = _net(predict_epsilon, clip)
    key = jax.random.PRNGKey(3)
    xn = jax.random.normal(jax.random.PRNGKey(4), SHAPE)
    inpaint = schedule_lib.inpaint_states(2, 6, 3, {0: jnp.ones((2, 3)) * 0.3})
    kw = dict(inpaint=inpaint, temperature=0.5)
    ref = sampling.denoise(dif, None, key, xn, N, **kw)
    got = sampling.denoise_ddim(dif, None, key, xn, np.arange(N), eta=1.0, **kw)
    np.testing.assert_allclose(got.x0, ref.x0, rtol=1e-4, atol=1e-4)
    assert int(got.n_forwards) == int(ref.n_forwards) == N
    np.testing.assert_array_equal(got.x0[:, 0], inpaint.values[:, 0])


def test_ddim_eta0_is_deterministic_given_the_start():
    dif = _net(False, 1.0)
    xn = jax.random.normal(jax.random.PRNGKey(4), SHAPE)
    steps = sampling.strided_steps(N, 4)
    a = sampling.denoise_ddim(dif, None, jax.random.PRNGKey(0), xn, steps, eta=0.0)
    b = sampling.denoise_ddim(dif, None, jax.random.PRNGKey(1), xn, steps, eta=0.0)
    np.testing.assert_array_equal(a.x0, b.x0)
    c = sampling.denoise_ddim(dif, None, jax.random.PRNGKey(1), xn, steps, eta=0.5)
    assert not np.allclose(a.x0, c.x0)  # with η > 0 the step key matters
    assert int(a.n_forwards) == 4


@pytest.mark.parametrize("steps", [[], [3, 3], [5, 2], [-1, 2], [2, N]])
def test_denoise_ddim_rejects_bad_tables(steps):
    with pytest.raises(ValueError, match="steps must"):
        sampling.denoise_ddim(_net(True), None, jax.random.PRNGKey(0), jnp.zeros(SHAPE), steps)


# --- DPM-Solver++(2M) --------------------------------------------------------------------------


@pytest.mark.parametrize("t,s", [(9, 5), (4, 0), (7, 6)])
def test_dpmpp_first_order_step_is_ddim_eta0(t, s):
    # Without a previous estimate D = x̂0 and x_s = (σ_s/σ_t) x_t − α_s (e^{−h} − 1) x̂0;
    # e^{−h} = (α_t σ_s)/(σ_t α_s), so the x̂0 coefficient is α_s − σ_s α_t / σ_t: DDIM's
    # √ᾱ_s x̂0 + √(1 − ᾱ_s) ε̂ with ε̂ = (x_t − √ᾱ_t x̂0)/√(1 − ᾱ_t) (eq. 12 at η = 0).
    k1, k2 = jax.random.split(jax.random.PRNGKey(t))
    x0, x = jax.random.normal(k1, SHAPE), jax.random.normal(k2, SHAPE)
    ddim = sampling.ddim_step(SCHED, k1, x0, x, jnp.int32(t), jnp.int32(s), 0.0)
    np.testing.assert_allclose(
        sampling.dpmpp_2m_step(SCHED, x0, x, jnp.int32(t), jnp.int32(s)), ddim, rtol=1e-5, atol=1e-5
    )
    # A previous step at an index not above t is no history: still first order.
    stale = sampling.dpmpp_2m_step(SCHED, x0, x, jnp.int32(t), jnp.int32(s), 5 * x0, jnp.int32(t))
    np.testing.assert_allclose(stale, ddim, rtol=1e-5, atol=1e-5)


def test_dpmpp_second_order_step_golden_and_last_step_is_x0():
    # D = (1 + 1/(2r)) x̂0 − 1/(2r) x̂0_u with r = (λ_t − λ_u)/h, h = λ_s − λ_t, written out
    # in float64 from ᾱ.
    ac = np.asarray(SCHED.alphas_cumprod, np.float64)
    lam = lambda i: 0.5 * np.log(ac[i] / (1 - ac[i]))
    u, t, s = 9, 6, 2
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(5), 3)
    x0, x0_u, x = (jax.random.normal(k, SHAPE) for k in (k1, k2, k3))
    h = lam(s) - lam(t)
    r = (lam(t) - lam(u)) / h
    d = (1 + 0.5 / r) * np.asarray(x0, np.float64) - 0.5 / r * np.asarray(x0_u, np.float64)
    want = (
        np.sqrt((1 - ac[s]) / (1 - ac[t])) * np.asarray(x, np.float64)
        - np.sqrt(ac[s]) * np.expm1(-h) * d
    )
    got = sampling.dpmpp_2m_step(SCHED, x0, x, jnp.int32(t), jnp.int32(s), x0_u, jnp.int32(u))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # The last step (s = −1) is first order to σ = 0: the clean plan is x̂0.
    last = sampling.dpmpp_2m_step(SCHED, x0, x, jnp.int32(1), jnp.int32(-1), x0_u, jnp.int32(4))
    np.testing.assert_allclose(last, x0, atol=1e-6)


def _gaussian_ode_error(solver: str, span: int, k: int) -> float:
    """Max error at index strided_steps(span, k)[0] of `solver` on N(μ, s²) data against the
    exact probability-flow ODE (N = 256 cosine schedule, exact τ⁰ oracle).

    For data N(μ, s²): E[x0 | x_t] = μ + α s² (x_t − α μ)/(α² s² + σ²), and the ODE keeps
    z = (x_t − α_t μ)/√(α_t² s² + σ_t²) fixed along a path. The loop stops before the last
    jump to the clean plan (x̂0 there is a posterior mean, not the ODE's end).
    """
    sched = schedule_lib.cosine_schedule(256)
    ac = np.asarray(sched.alphas_cumprod, np.float64)
    mu, sd = 0.3, 0.8
    z = np.linspace(-2.0, 2.0, 7)
    exact = lambda i: np.sqrt(ac[i]) * mu + np.sqrt(ac[i] * sd**2 + 1 - ac[i]) * z
    steps = sampling.strided_steps(span, k)
    x = jnp.asarray(exact(steps[-1]), jnp.float32)
    x0_last, t_last = None, -1
    for r in range(k, 1, -1):
        t, s = int(steps[r - 1]), int(steps[r - 2])
        al = np.sqrt(ac[t])
        x0 = mu + al * sd**2 / (al**2 * sd**2 + 1 - ac[t]) * (np.asarray(x, np.float64) - al * mu)
        x0 = jnp.asarray(x0, jnp.float32)
        if solver == "ddim":
            x = sampling.ddim_step(sched, jax.random.PRNGKey(0), x0, x, t, s, 0.0)
        else:
            x = sampling.dpmpp_2m_step(sched, x0, x, t, s, x0_last, t_last)
            x0_last, t_last = x0, t
    return float(np.abs(np.asarray(x, np.float64) - exact(int(steps[0]))).max())


def test_dpmpp_is_second_order_on_gaussian_data():
    # Measured (this test's numbers): over the full span at k = 8 / 16 / 32, DDIM's error
    # is 0.19 / 0.11 / 0.058 and DPM-Solver++(2M)'s 0.016 / 0.0089 / 0.0051. Over a span of
    # 128 (a repair's), halving the step from k = 32 to 64 divides DDIM's error by 1.95
    # (first order) and 2M's by 3.2 (second order; its first step, first order at the top
    # of the table, keeps it from 4 at these k). A wrong λ or r breaks both.
    for k in (8, 16, 32):
        assert _gaussian_ode_error("dpmpp", 256, k) < _gaussian_ode_error("ddim", 256, k) / 5
    ddim_rate = _gaussian_ode_error("ddim", 128, 32) / _gaussian_ode_error("ddim", 128, 64)
    dpm_rate = _gaussian_ode_error("dpmpp", 128, 32) / _gaussian_ode_error("dpmpp", 128, 64)
    assert 1.7 < ddim_rate < 2.3, ddim_rate
    assert dpm_rate > 2.8, dpm_rate


def test_denoise_dpmpp_2m_one_step_is_ddim_and_inpaints():
    dif = _net(False, 1.0)
    xn = jax.random.normal(jax.random.PRNGKey(4), SHAPE)
    inpaint = schedule_lib.inpaint_states(2, 6, 3, {0: jnp.ones((2, 3)) * 0.3})
    steps = sampling.strided_steps(N, 4)
    got = sampling.denoise_dpmpp_2m(dif, None, xn, steps, inpaint=inpaint)
    ddim = sampling.denoise_ddim(dif, None, jax.random.PRNGKey(0), xn, steps, inpaint=inpaint)
    assert int(got.n_forwards) == 4
    np.testing.assert_array_equal(got.x0[:, 0], inpaint.values[:, 0])
    assert not np.allclose(got.x0, ddim.x0, atol=1e-3)  # the middle steps are second order
    one = sampling.denoise_dpmpp_2m(dif, None, xn, [7])  # a single step: x̂0 at index 7
    np.testing.assert_allclose(
        one.x0, sampling.denoise_ddim(dif, None, jax.random.PRNGKey(0), xn, [7]).x0, atol=1e-6
    )
    with pytest.raises(ValueError, match="steps must"):
        sampling.denoise_dpmpp_2m(dif, None, xn, [4, 2])


# --- The config ---------------------------------------------------------------------------------


def test_config_step_counts_and_tables():
    cfg = dataclasses.replace(toys.BASE_CONFIG, sampler="ddim", sample_steps=4)
    # Scratch: S = 4 over N_s = 10; repair over N_f = 3 at the scratch stride: ceil(3·4/10).
    assert cfg.update_steps(rp.Decision.SCRATCH) == 4
    assert cfg.update_steps(rp.Decision.FUTURE) == 2
    assert cfg.update_steps(rp.Decision.KEEP) == 0
    np.testing.assert_array_equal(cfg.step_table(rp.Decision.SCRATCH)[:4], [2, 4, 7, 9])
    # n = 3, k = 2: round(3) − 1, round(1.5) − 1 (halves up) = 2, 1.
    np.testing.assert_array_equal(cfg.step_table(rp.Decision.FUTURE)[:2], [1, 2])
    np.testing.assert_array_equal(rp.forwards_table(cfg, 2), [0, 4, 8, 4])
    explicit = dataclasses.replace(cfg, repair_steps=5)  # capped at the span N_f = 3
    assert explicit.update_steps(rp.Decision.FUTURE) == 3
    # sample_steps = 0: every step of n_scratch (the DDIM table is then 0..N−1).
    full = dataclasses.replace(cfg, sample_steps=0)
    assert full.update_steps(rp.Decision.SCRATCH) == N
    assert full.update_steps(rp.Decision.FUTURE) == 3
    # log-SNR spacing: the same counts, tables from the schedule (which it needs).
    lsnr = dataclasses.replace(cfg, step_spacing="logsnr")
    ac = np.asarray(SCHED.alphas_cumprod)
    np.testing.assert_array_equal(
        lsnr.step_table(rp.Decision.SCRATCH, ac)[:4], sampling.logsnr_steps(ac, N, 4)
    )
    np.testing.assert_array_equal(
        lsnr.step_table(rp.Decision.FUTURE, ac)[:2], sampling.logsnr_steps(ac, 3, 2)
    )
    assert lsnr.update_steps(rp.Decision.FUTURE) == 2
    with pytest.raises(ValueError, match="pass alphas_cumprod"):
        lsnr.step_table(rp.Decision.SCRATCH)
    # The default sampler: every step, tables 0, 1, ..., counts as before.
    base = toys.BASE_CONFIG
    assert base.sampler == "ddpm"
    np.testing.assert_array_equal(base.step_table(rp.Decision.SCRATCH), np.arange(N))
    np.testing.assert_array_equal(rp.forwards_table(base, 1), [0, 3, N, 3])


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(sampler="ddjm"), r"sampler.*'ddjm'.*ddpm.*ddim.*dpmpp_2m"),
        (dict(sampler="ddpm", sample_steps=4), r"sample_steps=4 needs sampler='ddim'"),
        (dict(sampler="ddpm", eta=0.5), r"eta=0.5 needs sampler='ddim'"),
        (dict(sampler="ddpm", repair_steps=2), r"repair_steps=2 needs sampler='ddim'"),
        (dict(sampler="ddim", eta=1.5), r"eta must lie in \[0, 1\]; got 1.5"),
        (dict(sampler="ddim", sample_steps=-1), r"sample_steps must be an integer >= 0"),
        (dict(sampler="ddim", repair_steps=-2), r"repair_steps must be an integer >= 0"),
        (dict(sampler="ddim", sample_steps=11), r"sample_steps \(S=11\) exceeds n_scratch"),
        (dict(sampler="dpmpp_2m", eta=0.5), r"eta=0.5 needs sampler='ddim'; .*'dpmpp_2m' draws"),
        (dict(step_spacing="logsnr"), r"step_spacing='logsnr' needs a strided sampler"),
        (dict(sampler="ddim", step_spacing="even"), r"step_spacing.*'even'.*trailing.*logsnr"),
        (dict(sampler="dpmpp_2m", sample_steps=11), r"sample_steps \(S=11\) exceeds"),
    ],
)
def test_config_rejects_bad_sampler_values(kw, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(toys.BASE_CONFIG, **kw)


# --- The planner and the scheduler ---------------------------------------------------------


MIX = 0.3
T = 9
N_EPISODES = 4
SHIFTED = InterventionWrapper(toys.POINT, random=(0.3, "shift", 0.2))


def _mixing_model(calls=None):
    """The oracle with ε += MIX · (x[h−1] − x[h]); `calls` counts executed forwards."""
    base = toys.oracle_model()

    def apply(params, x, t, cond, cond_mask):
        if calls is not None:
            jax.debug.callback(lambda n: calls.append(int(n)), x.shape[0])
        eps = base.diffusion.apply_fn(params, x, t, cond, cond_mask)
        return eps + MIX * (jnp.roll(x, 1, axis=1) - x)

    return base.replace(diffusion=base.diffusion.replace(apply_fn=apply))


def _planner(method="rdm", calls=None, **kw):
    cfg = dataclasses.replace(
        toys.BASE_CONFIG, method=method, future_threshold=0.04, scratch_threshold=0.09, **kw
    )
    return planner_lib.make_planner(_mixing_model(calls), toys.IDENTITY, cfg)


def _episodes(planner, key=7):
    keys = jax.random.split(jax.random.PRNGKey(key), N_EPISODES)
    run = rollout.make_runner(SHIFTED, planner, T, mode="map")
    return jax.tree.map(np.asarray, run(toys.P, keys))


@pytest.mark.parametrize("sampler,eta", [("ddim", 1.0), ("dpmpp_2m", 0.0)])
def test_oracle_strided_scratch_plan_is_the_oracle_trajectory(sampler, eta):
    # The oracle's τ⁰ estimate is x* at every step: a strided plan of any S lands on x*
    # (DPM-Solver++'s D = (1 + 1/(2r)) x* − 1/(2r) x* = x* too).
    planner = toys.make("diffuser", sampler=sampler, sample_steps=3, temperature=1.0, eta=eta)
    state = planner.init(jax.random.PRNGKey(0))
    _, state, info = jax.jit(planner.step)(toys.P, state, toys.X_STAR[0])
    np.testing.assert_allclose(state.plan, toys.X_STAR, atol=1e-5)
    assert int(info.forwards) == 3


@pytest.mark.parametrize("sampler,eta", [("ddim", 0.5), ("dpmpp_2m", 0.0)])
def test_planner_strided_steps_run_and_count_the_strided_forwards(sampler, eta):
    calls = []
    planner = _planner("dd", calls, sampler=sampler, sample_steps=4, scratch_interval=3,
                       future_interval=2, eta=eta)  # fmt: skip
    if sampler == "dpmpp_2m":  # the log-SNR tables too (the same counts)
        lsnr = _planner("dd", sampler=sampler, sample_steps=4, step_spacing="logsnr")
        ac = np.asarray(lsnr.spec.model.diffusion.schedule.alphas_cumprod)
        scratch = np.asarray(lsnr.spec.arrays.tables[int(rp.Decision.SCRATCH)])
        np.testing.assert_array_equal(scratch[:4], sampling.logsnr_steps(ac, N, 4))
    assert list(planner.spec.branch_forwards) == [0, 2, 4]  # keep, future ceil(3·4/10), scratch
    state = planner.init(jax.random.PRNGKey(1))
    step = jax.jit(planner.step)
    obs = toys.X_STAR[0]
    total = 0
    for _ in range(5):
        calls.clear()
        _, state, info = step(toys.P, state, obs)
        jax.effects_barrier()
        # Forwards executed (callback per network call of batch 1) = forwards counted.
        assert sum(calls) == int(info.forwards), (calls, info)
        total += int(info.forwards)
    assert total == int(state.forwards)
    assert np.asarray(state.counts)[[1, 2]].sum() >= 2  # repairs and scratch plans ran


def test_planner_ddim_all_steps_eta1_equals_ddpm():
    # Same keys, S = N, η = 1: every plan update is the ancestral one, to rounding, so the
    # episodes (decisions, states, actions) agree with the default sampler's.
    ddpm = _episodes(_planner("rdm"))
    ddim = _episodes(_planner("rdm", sampler="ddim", sample_steps=N, repair_steps=3, eta=1.0))
    decisions = set(ddpm.decision[ddpm.alive].tolist())
    assert {rp.Decision.SCRATCH, rp.Decision.FUTURE} <= decisions, decisions
    np.testing.assert_array_equal(ddim.decision, ddpm.decision)
    np.testing.assert_array_equal(ddim.forwards, ddpm.forwards)
    for field in ("obs", "action", "kl"):
        np.testing.assert_allclose(
            getattr(ddim, field), getattr(ddpm, field), atol=1e-4, equal_nan=True
        )


@pytest.mark.parametrize(
    "method,sampler,eta",
    [
        ("rdm", "ddim", 0.0),
        ("rpdm", "ddim", 1.0),
        ("dd", "ddim", 0.5),
        ("rdm", "dpmpp_2m", 0.0),
        ("dd", "dpmpp_2m", 0.0),
        ("rdm", "dpmpp_2m_logsnr", 0.0),
    ],
)
def test_scheduler_matches_map_under_strided_samplers(method, sampler, eta):
    kw = dict(sampler=sampler, sample_steps=4, eta=eta)
    if sampler.endswith("_logsnr"):
        kw.update(sampler=sampler.removesuffix("_logsnr"), step_spacing="logsnr")
    if method == "dd":
        kw.update(scratch_interval=4, future_interval=2)
    planner = _planner(method, **kw)
    keys = jax.random.split(jax.random.PRNGKey(7), N_EPISODES)
    by_map = _episodes(planner)
    alive = by_map.alive
    assert rp.Decision.SCRATCH in set(by_map.decision[:, 1:][alive[:, 1:]].tolist())
    for s in (None, 2):
        log, stats = jax.tree.map(
            np.asarray, scheduler.make_scheduler(SHIFTED, planner, T, slots=s)(toys.P, keys)
        )
        np.testing.assert_array_equal(log.alive, alive)
        np.testing.assert_array_equal(log.decision[alive], by_map.decision[alive])
        np.testing.assert_array_equal(log.forwards[alive], by_map.forwards[alive])
        for field in ("obs", "action", "kl", "distance"):
            np.testing.assert_allclose(
                getattr(log, field)[alive],
                getattr(by_map, field)[alive],
                # Float rounding of differently shaped batches (vmapped slots vs one row),
                # which DDIM's ε̂ = (x_t − √ᾱ_t x̂0)/√(1 − ᾱ_t) enlarges: measured up to
                # 1.2e-5 absolute (8e-5 relative) here; a wrong step index would be O(0.1).
                atol=2e-5,
                rtol=2e-4,
                equal_nan=True,
                err_msg=f"{method} {sampler} {field} slots={s}",
            )
        assert int(stats.rows_needed) == int(by_map.forwards[alive].sum())


def test_dpmpp_update_starts_first_order_whatever_the_history():
    # An update's first step (r = update_steps) has no previous step: `step_table` pads
    # past the k entries with the top index, so entry r is not above entry r − 1, and the
    # step is DDIM's at η = 0 even with a stale estimate in `x0_last`. Later steps read it.
    planner = _planner("rdm", sampler="dpmpp_2m", sample_steps=4)
    spec = planner.spec
    k = spec.config.update_steps(rp.Decision.SCRATCH)
    table = jnp.asarray(spec.config.step_table(rp.Decision.SCRATCH))
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(2), 3)
    h, d = spec.horizon, spec.model.config.transition_dim
    x, x0, stale = (jax.random.normal(kk, (1, h, d)) for kk in (k1, k2, k3))
    inpaint = schedule_lib.Inpaint(values=jnp.zeros((1, h, d)), mask=jnp.zeros((1, h, d), bool))
    assert phases.history(spec).shape == (1, h, d)
    start = ReplanStart(x, jnp.int32(k), inpaint, k1, jnp.int32(0), table, stale)
    sched = spec.model.diffusion.schedule
    first = phases.reverse(spec, start, x0, x, jnp.int32(k))
    want = sampling.ddim_step(sched, k1, x0, x, table[k - 1], table[k - 2], 0.0)
    np.testing.assert_allclose(first, want, rtol=1e-5, atol=1e-5)
    second = phases.reverse(spec, start, x0, x, jnp.int32(k - 1))
    want2 = sampling.dpmpp_2m_step(sched, x0, x, table[k - 2], table[k - 3], stale, table[k - 1])
    np.testing.assert_allclose(second, want2, rtol=1e-6, atol=1e-6)
    assert not np.allclose(second, sampling.ddim_step(sched, k1, x0, x, table[k - 2],
                                                      table[k - 3], 0.0), atol=1e-3)  # fmt: skip
    # Other samplers carry nothing.
    for kw in (dict(sampler="ddim", sample_steps=4), {}):
        assert phases.history(_planner("rdm", **kw).spec).shape == (0,)
