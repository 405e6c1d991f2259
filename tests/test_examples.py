"""The worked examples in examples/ run and do what they say."""

import importlib.util
import os

import jax
import numpy as np
import pytest

from rdm_jax import replan

pytestmark = pytest.mark.slow  # compiles planners / MJX envs; out of the fast lane

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load(name: str):
    """Imports examples/<name>.py as a module (examples/ is not a package)."""
    spec = importlib.util.spec_from_file_location(
        f"examples_{name}", os.path.join(ROOT, "examples", f"{name}.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# Loaded at collection, as other test modules import brax: pytest's per-test warning
# filters would otherwise show jaxopt's import-time DeprecationWarning that rdm_jax hides.
_CUSTOM_ENV = _load("custom_env")


@pytest.fixture(scope="module")
def custom_env():
    return _CUSTOM_ENV


T, B = 24, 2
ARGV = ["--steps=20", f"--episode_length={T}", f"--episodes={B}", "--seed=3"]


@pytest.fixture(scope="module")
def result(custom_env):
    return custom_env.main(ARGV)


def test_custom_env_is_a_brax_env_of_its_own(custom_env):
    assert custom_env.Env.__module__ == "brax.envs.base"
    env = custom_env.PointMass()
    assert isinstance(env, custom_env.Env) and not type(env).__module__.startswith("rdm_jax")
    state = env.reset(jax.random.PRNGKey(0))
    nxt = env.step(state, np.ones(env.action_size, np.float32))
    assert state.obs.shape == nxt.obs.shape == (env.observation_size,)
    # One step from rest (dt 0.1, force 2, damping 1) with a = (1, 1): v' = 0.9·0 + 0.1·2·1
    # = 0.2, p' = p + 0.1·0.2 = p + 0.02, reward −‖p' − goal‖.
    p0 = np.asarray(state.obs[:2])
    assert np.all(np.abs(p0) <= 1.0) and np.all(np.asarray(state.obs[2:]) == 0.0)
    np.testing.assert_allclose(nxt.obs, np.r_[p0 + 0.02, 0.2, 0.2], atol=1e-6)
    want = -np.linalg.norm(p0 + 0.02 - np.asarray(custom_env.GOAL))
    assert float(nxt.reward) == pytest.approx(want, abs=1e-6) and float(nxt.done) == 0.0


def test_custom_env_scan_shapes_and_finite_returns(result):
    for out in (result.rdm, result.open_loop):
        assert out.obs.shape == (B, T, 4) and out.action.shape == (B, T, 2)
        assert out.decision.shape == out.reward.shape == out.forwards.shape == (B, T)
        assert np.all(np.isfinite(out.obs)) and np.all(np.isfinite(out.action))
        assert np.all(np.abs(out.action) <= 1.0 + 1e-6)
    for name in ("rdm", "open_loop"):
        assert result.returns[name].shape == (B,) and np.all(np.isfinite(result.returns[name]))
    np.testing.assert_allclose(result.returns["rdm"], result.rdm.reward.sum(axis=1))
    future, scratch = result.thresholds
    assert np.isfinite(future) and scratch >= future > 0
    assert np.isfinite(result.train_loss)


def test_custom_env_replans_are_counted_consistently(result):
    d = replan.Decision
    for out, kl_fw, n_future in ((result.rdm, 3, 5), (result.open_loop, 0, 0)):
        # The planner state's counters equal the per-step decisions of the user's scan.
        counts = np.stack([(out.decision == k).sum(axis=1) for k in range(4)], axis=1)
        np.testing.assert_array_equal(out.counts, counts)
        assert np.all(out.counts.sum(axis=1) == T) and np.all(out.counts[:, d.PAST] == 0)
        assert np.all(out.decision[:, 0] == d.SCRATCH)  # the first plan is from scratch
        # Forwards: 20 per scratch plan, 5 per future repair, 3 per likelihood check.
        checks = np.isfinite(out.kl).sum(axis=1)
        expect = 20 * counts[:, d.SCRATCH] + n_future * counts[:, d.FUTURE] + kl_fw * checks
        np.testing.assert_array_equal(out.forwards.sum(axis=1), expect)
    # Open loop replans exactly when the H = 16 plan runs out: steps 0 and 15.
    assert np.all(result.open_loop.decision[:, [0, 15]] == d.SCRATCH)
    assert np.all(result.open_loop.counts[:, d.SCRATCH] == 2)
    assert np.all(np.isnan(result.open_loop.kl))  # open loop computes no likelihood


def test_custom_env_rdm_decisions_follow_the_likelihood_rule(result):
    d = replan.Decision
    kl, decision = result.rdm.kl, result.rdm.decision
    future, scratch = (np.float32(v) for v in result.thresholds)  # compared in float32
    checked = np.isfinite(kl)
    # No check only where a scratch plan is due anyway (first step, plan used up, or H - 1
    # steps since the last scratch plan); elsewhere the KL picks keep / future / scratch.
    assert np.all(decision[~checked] == d.SCRATCH) and checked[:, 1:].any()
    assert not checked[:, 0].any()
    expect = np.where(kl > scratch, d.SCRATCH, np.where(kl > future, d.FUTURE, d.KEEP))
    np.testing.assert_array_equal(decision[checked], expect[checked])


def test_custom_env_same_seed_same_result(custom_env, result):
    again = custom_env.main(ARGV)
    for a, b in zip((result.rdm, result.open_loop), (again.rdm, again.open_loop), strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    assert result.thresholds == again.thresholds and result.train_loss == again.train_loss


def test_custom_env_data_depends_on_the_seed_only(custom_env):
    env = custom_env.PointMass()
    a, b, c = (custom_env.collect(env, jax.random.PRNGKey(s), 4, 10) for s in (0, 0, 1))
    assert a.num_transitions == 40 and a.timeouts.sum() == 4 and not a.terminals.any()
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.observations, c.observations)
