"""The DDIM sampler (`sampling.ddim_step`, `ReplanConfig.sampler`): math, counts, wiring."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import rollout, sampling, scheduler
from rdm_jax import schedule as schedule_lib
from rdm_jax.envs.wrappers import InterventionWrapper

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
    # The default sampler: every step, tables 0, 1, ..., counts as before.
    base = toys.BASE_CONFIG
    assert base.sampler == "ddpm"
    np.testing.assert_array_equal(base.step_table(rp.Decision.SCRATCH), np.arange(N))
    np.testing.assert_array_equal(rp.forwards_table(base, 1), [0, 3, N, 3])


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(sampler="ddjm"), r"sampler.*'ddjm'.*ddpm.*ddim"),
        (dict(sampler="ddpm", sample_steps=4), r"sample_steps=4 needs sampler='ddim'"),
        (dict(sampler="ddpm", eta=0.5), r"eta=0.5 needs sampler='ddim'"),
        (dict(sampler="ddpm", repair_steps=2), r"repair_steps=2 needs sampler='ddim'"),
        (dict(sampler="ddim", eta=1.5), r"eta must lie in \[0, 1\]; got 1.5"),
        (dict(sampler="ddim", sample_steps=-1), r"sample_steps must be an integer >= 0"),
        (dict(sampler="ddim", repair_steps=-2), r"repair_steps must be an integer >= 0"),
        (dict(sampler="ddim", sample_steps=11), r"sample_steps \(S=11\) exceeds n_scratch"),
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


def test_oracle_ddim_scratch_plan_is_the_oracle_trajectory():
    # The oracle's τ⁰ estimate is x* at every step: a DDIM plan of any S lands on x*.
    planner = toys.make("diffuser", sampler="ddim", sample_steps=3, temperature=1.0, eta=1.0)
    state = planner.init(jax.random.PRNGKey(0))
    _, state, info = jax.jit(planner.step)(toys.P, state, toys.X_STAR[0])
    np.testing.assert_allclose(state.plan, toys.X_STAR, atol=1e-5)
    assert int(info.forwards) == 3


def test_planner_ddim_steps_run_and_count_the_strided_forwards():
    calls = []
    planner = _planner("dd", calls, sampler="ddim", sample_steps=4, scratch_interval=3,
                       future_interval=2, eta=0.5)  # fmt: skip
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


@pytest.mark.parametrize("method,eta", [("rdm", 0.0), ("rpdm", 1.0), ("dd", 0.5)])
def test_scheduler_matches_map_under_ddim(method, eta):
    kw = dict(sampler="ddim", sample_steps=4, eta=eta)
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
                err_msg=f"{method} {field} slots={s}",
            )
        assert int(stats.rows_needed) == int(by_map.forwards[alive].sum())
