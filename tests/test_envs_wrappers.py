"""Random-action and intervention wrappers (and brax's EpisodeWrapper) on the U-Maze env.

One compiled, vmapped rollout of the full wrapper stack serves the statistical, schedule and
episode-limit tests. The NaN/inf action check (`FiniteActionCheck`) is tested on the toy env.
"""

import math
import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax import envs
from rdm_jax.envs import maze2d, toy
from rdm_jax.envs.wrappers import (
    FiniteActionCheck,
    Intervention,
    InterventionWrapper,
    RandomIntervention,
    StochasticActionWrapper,
    with_episode_limit,
)

EPS = 0.25
T = 200
LIMIT = 150
N_EPISODES = 8
ACTION = jnp.array([0.5, -0.5])
TELEPORT = Intervention(5, "teleport", (3.0, 3.0))  # bottom-right cell of the U


@pytest.fixture(scope="module")
def base():
    return maze2d.make_maze("maze2d-umaze")


@pytest.fixture(scope="module")
def stack(base):
    env = StochasticActionWrapper(base, epsilon=EPS)
    schedule = (TELEPORT, Intervention(9, "push", (1.0, -1.0)))
    env = InterventionWrapper(env, schedule=schedule, forward=True)
    return with_episode_limit(env, LIMIT)


@pytest.fixture(scope="module")
def rollouts(stack):
    """Outputs of N_EPISODES episodes of T steps with a constant action, leaves [N, T, ...]."""

    def episode(key):
        def body(s, _):
            s = stack.step(s, ACTION)
            keep = ("random_action", "executed_action", "intervened", "intervention_t")
            xpos = s.pipeline_state.xpos[1, :2]  # body 1 = the particle
            out = {"obs": s.obs, "done": s.done, "xpos": xpos}
            return s, {**out, **{k: s.info[k] for k in keep}}

        return jax.lax.scan(body, stack.reset(key), None, T)[1]

    run = jax.jit(jax.vmap(episode))
    keys = jax.random.split(jax.random.PRNGKey(0), N_EPISODES)
    return {"run": run, "keys": keys, "out": run(keys)}


def test_random_action_frequency_matches_epsilon(rollouts):
    flags = np.asarray(rollouts["out"]["random_action"])
    n = flags.size  # 1600 Bernoulli(0.25) draws
    assert set(np.unique(flags)) <= {0.0, 1.0}
    # Binomial: sd of the mean = sqrt(ε(1-ε)/n) = 0.0108; 5 sd is a 1-in-3.5M false alarm.
    assert abs(flags.mean() - EPS) < 5 * math.sqrt(EPS * (1 - EPS) / n)
    executed = np.asarray(rollouts["out"]["executed_action"])
    kept = flags == 0
    np.testing.assert_array_equal(executed[kept], np.broadcast_to(ACTION, executed[kept].shape))
    replaced = executed[~kept]
    assert np.all(np.abs(replaced) <= 1.0) and not np.any(np.all(replaced == ACTION, axis=-1))
    # Uniform on [-1, 1]: mean 0, variance 1/3 (loose bounds, ~400 draws per coordinate).
    assert abs(replaced.mean()) < 0.15 and abs(replaced.var() - 1 / 3) < 0.1


def test_wrappers_draw_per_key_not_per_batch_row(rollouts):
    # The keys in reverse order give the same episodes in reverse order.
    reversed_run = rollouts["run"](rollouts["keys"][::-1])
    jax.tree.map(
        lambda a, b: np.testing.assert_array_equal(a, b[::-1]), rollouts["out"], reversed_run
    )
    flags = np.asarray(rollouts["out"]["random_action"])
    assert not np.array_equal(flags[0], flags[1])  # different keys, different draws


def test_teleport_happens_exactly_at_the_scheduled_step(rollouts):
    out = rollouts["out"]
    obs = np.asarray(out["obs"])  # index k holds the obs returned by the (k+1)-th step call
    np.testing.assert_array_equal(obs[:, TELEPORT.step - 1], np.tile([3.0, 3.0, 0.0, 0.0], (8, 1)))
    assert not np.any(np.all(obs[:, TELEPORT.step - 2, :2] == [3.0, 3.0], axis=-1))
    # forward=True recomputed the kinematics of the teleported state.
    np.testing.assert_allclose(out["xpos"][:, TELEPORT.step - 1], np.tile([3.0, 3.0], (8, 1)))
    fired = np.asarray(out["intervened"])
    want = np.zeros(T)
    want[[TELEPORT.step - 1, 9 - 1]] = 1.0
    np.testing.assert_array_equal(fired, np.tile(want, (N_EPISODES, 1)))
    np.testing.assert_array_equal(out["intervention_t"][0], np.arange(1, T + 1))


def test_episode_wrapper_sets_done_at_the_limit(rollouts):
    done = np.asarray(rollouts["out"]["done"])
    assert not done[:, : LIMIT - 1].any() and done[:, LIMIT - 1 :].all()


def test_wrapped_reset_keeps_the_inner_reset(base, stack):
    key = jax.random.PRNGKey(7)
    inner, outer = base.reset(key), stack.reset(key)
    np.testing.assert_array_equal(inner.obs, outer.obs)
    assert {"stochastic_key", "random_action", "executed_action"} <= set(outer.info)
    assert {"intervention_t", "intervened", "intervention_key", "steps"} <= set(outer.info)
    assert stack.observation_size == 4 and stack.name == "maze2d-umaze"  # passes through


def test_scheduled_and_random_maps(base):
    qpos, qvel = jnp.array([1.0, 2.0]), jnp.array([0.5, -0.5])
    schedule = (
        Intervention(2, "push", (1.0, 1.0)),
        Intervention(3, "shift", (0.5, 0.0)),
        Intervention(4, "teleport", (3.0, 1.0, 0.1, 0.2)),
        Intervention(5, "teleport", (3.0, 1.0)),
    )
    env = InterventionWrapper(base, schedule)
    cases = {
        1: ([1.0, 2.0], [0.5, -0.5], False),
        2: ([1.0, 2.0], [1.5, 0.5], True),
        3: ([1.5, 2.0], [0.5, -0.5], True),
        4: ([3.0, 1.0], [0.1, 0.2], True),
        5: ([3.0, 1.0], [0.0, 0.0], True),
    }
    for t, (want_q, want_v, want_fired) in cases.items():
        q, v, fired = env._scheduled(jnp.int32(t), qpos, qvel)
        np.testing.assert_allclose(q, want_q, rtol=1e-6)
        np.testing.assert_allclose(v, want_v, rtol=1e-6)
        assert bool(fired) == want_fired
    key = jax.random.PRNGKey(0)
    always = InterventionWrapper(base, random=RandomIntervention(1.0, "push", 0.5))
    q, v, fired = always._random(key, qpos, qvel)
    assert bool(fired) and np.array_equal(q, qpos) and not np.array_equal(v, qvel)
    never = InterventionWrapper(base, random=RandomIntervention(0.0, "shift", 0.5))
    q, v, fired = never._random(key, qpos, qvel)
    assert not bool(fired) and np.array_equal(q, qpos) and np.array_equal(v, qvel)


def test_bad_arguments_raise(base):
    for eps in (-0.1, 1.1, float("nan")):
        with pytest.raises(ValueError, match="epsilon"):
            StochasticActionWrapper(base, epsilon=eps)
    bad_schedules = {
        "must be >= 1": (Intervention(0, "push", (1.0, 1.0)),),
        "at most one": (Intervention(2, "push", (1.0, 1.0)), Intervention(2, "shift", (0, 0))),
        "Bad intervention": (Intervention(2, "push", (1.0,)),),
        "kind 'push'": (Intervention(2, "spin", (1.0, 1.0)),),
    }
    for message, schedule in bad_schedules.items():
        with pytest.raises(ValueError, match=message):
            InterventionWrapper(base, schedule)
    with pytest.raises(ValueError, match="prob"):
        InterventionWrapper(base, random=RandomIntervention(2.0, "push", 0.1))
    with pytest.raises(ValueError, match="kind"):
        InterventionWrapper(base, random=RandomIntervention(0.1, "teleport", 0.1))
    with pytest.raises(ValueError, match="episode_length"):
        with_episode_limit(base, 0)
    assert with_episode_limit(base).episode_length == 300  # D4RL's U-Maze length


def test_finite_action_check_on_the_toy_env():
    bare = toy.PointEnv(dim=3, reset_noise=0.5)
    env = FiniteActionCheck(bare)
    assert env.env_name == "point" and env.action_size == 3 and env.unwrapped is bare
    state = env.reset(jax.random.PRNGKey(0))
    jax.tree.map(np.testing.assert_array_equal, state, bare.reset(jax.random.PRNGKey(0)))
    action = jnp.array([0.3, -2.0, 0.7])
    # Finite actions: the wrapped step is the bare step, bit for bit, eagerly and under jit.
    jax.tree.map(np.testing.assert_array_equal, env.step(state, action), bare.step(state, action))
    step = jax.jit(env.step)
    want = jax.jit(bare.step)(state, action)
    jax.tree.map(np.testing.assert_array_equal, step(state, action), want)
    # The bare env checks only the shape: a NaN passes through.
    nan_action = action.at[1].set(jnp.nan)
    assert np.isnan(np.asarray(bare.step(state, nan_action).obs[1]))
    for bad in (nan_action, action.at[2].set(jnp.inf)):
        with pytest.raises(ValueError, match=r"point: action \[.*\] contains NaN or inf"):
            env.step(state, bad)  # Eager: raised directly, before the inner step.
        with pytest.raises((ValueError, jax.errors.JaxRuntimeError), match="point: action"):
            jax.block_until_ready(step(state, bad))  # Under jit: the host callback raises.
    # Under vmap (wrap first, then batch) one bad row is enough.
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), 2))
    batch_step = jax.jit(jax.vmap(env.step))
    jax.block_until_ready(batch_step(states, jnp.stack([action, action])))
    with pytest.raises((ValueError, jax.errors.JaxRuntimeError), match="point: action"):
        jax.block_until_ready(batch_step(states, jnp.stack([action, nan_action])))


def test_make_adds_the_finite_check_only_when_asked():
    plain = envs.make("maze2d-umaze")  # default: no check (no host callback)
    checked = envs.make("maze2d-umaze", check_finite_actions=True)
    assert isinstance(plain, maze2d.MazeEnv)
    assert isinstance(checked, FiniteActionCheck) and isinstance(checked.env, maze2d.MazeEnv)
    assert checked.env_name == "maze2d-umaze" and checked.episode_length == plain.episode_length
