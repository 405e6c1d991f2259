"""MJX Hopper / Walker2d: shapes, gym reward and termination, native-MuJoCo parity.

Compiled functions are built once per env (module-scoped fixture): jit(reset), jit(step) and
jit(is_healthy); rollouts call the compiled step in a Python loop, because every further
compile of the RK4 physics costs ~50 s on one core (BUILD_NOTES "Test suite"), and the
scanned episode loop is covered by the rollout and shipped-planner tests. The two parity
tests share one rollout (`Kit.parity`): under the suite's fast-compile XLA flags
(tests/conftest.py) an MJX step runs slower than at XLA's defaults (~14 vs ~6-11 ms per
hopper step, BUILD_NOTES "Test suite"). The shared envs
have no NaN check (the envs check only shapes; the `FiniteActionCheck` wrapper adds one): a
host callback in a jitted function keeps JAX's persistent compilation cache from storing it,
so every run would recompile. The wrapped hopper is checked eagerly here; the check under
`jit` and `vmap` is tested on the toy env (tests/test_envs_wrappers.py).
"""

from __future__ import annotations

import functools
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.base import Env, State
from mujoco import mjx

from rdm_jax import envs
from rdm_jax.envs import locomotion
from rdm_jax.envs.wrappers import FiniteActionCheck

pytestmark = pytest.mark.slow

ROLLOUT_STEPS = 120
# Max |qpos_mjx - qpos_native| allowed over these ROLLOUT_STEPS random-action steps (reset key
# 1, actions seed 0) with the "gym" physics. MJX runs in float32, native MuJoCo in float64;
# measured on this rollout: 4.5e-6 (hopper), 2.1e-5 (walker2d); one-step errors from native
# states are <= 1e-6 (benchmarks/bench_envs.py). Contact dynamics amplify float32 rounding
# chaotically once the robot falls, so longer rollouts need looser bounds.
PARITY_TOL = {"hopper": 1e-4, "walker2d": 5e-4}
SIZES = {"hopper": (11, 3), "walker2d": (17, 6)}  # (observation_size, action_size)
# Out-of-range first entry: gym's control cost uses the action as given, the physics the
# action clipped to ctrlrange [-1, 1].
KNOWN_ACTION = {
    "hopper": [2.0, -0.5, 0.3],  # ||a||^2 = 4 + 0.25 + 0.09 = 4.34
    "walker2d": [2.0, -0.5, 0.3, 0.0, 0.0, -1.5],  # ||a||^2 = 4.34 + 2.25 = 6.59
}
KNOWN_ACTION_SQNORM = {"hopper": 4.34, "walker2d": 6.59}


class Kit:
    """One env with its compiled functions."""

    def __init__(self, name: str):
        self.name = name
        self.env = locomotion.make_locomotion(name)
        self.reset = jax.jit(self.env.reset)
        self.step = jax.jit(self.env.step)
        self.is_healthy = jax.jit(self.env.is_healthy)

    def rollout(self, state: State, actions) -> tuple[State, dict[str, np.ndarray]]:
        return rollout_with(self.step, state, actions)

    @functools.cached_property
    def parity(self) -> tuple[State, np.ndarray, dict[str, np.ndarray]]:
        """(start state, actions [ROLLOUT_STEPS, nu], rollout) shared by the parity tests."""
        state = self.reset(jax.random.PRNGKey(1))
        actions = random_actions(self.env.action_size)
        return state, actions, self.rollout(state, actions)[1]


def rollout_with(step, state: State, actions) -> tuple[State, dict[str, np.ndarray]]:
    """(state, actions [T, nu]) -> (final state, per-step dict of [T, ...] arrays)."""
    out = {"qpos": [], "reward": [], "done": [], "obs": []}
    for action in jnp.asarray(actions):
        state = step(state, action)
        for name, x in (
            ("qpos", state.pipeline_state.qpos),
            ("reward", state.reward),
            ("done", state.done),
            ("obs", state.obs),
        ):
            out[name].append(np.asarray(x))
    return state, {name: np.stack(xs) for name, xs in out.items()}


@pytest.fixture(scope="module", params=["hopper", "walker2d"])
def kit(request) -> Kit:
    return Kit(request.param)


def with_qpos_qvel(state: State, qpos, qvel) -> State:
    """The state with its physics positions/velocities overwritten (float32)."""
    data = state.pipeline_state.replace(
        qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32)
    )
    return state.replace(pipeline_state=data)


def native_replay(mj_model, qpos0, qvel0, actions) -> np.ndarray:
    """Native MuJoCo: from (qpos0, qvel0), ctrl = clip(a), mj_step(nstep=4); qpos [T, nq]."""
    data = mujoco.MjData(mj_model)
    data.qpos[:], data.qvel[:] = qpos0, qvel0
    mujoco.mj_forward(mj_model, data)
    low, high = mj_model.actuator_ctrlrange.T
    qpos = []
    for action in actions:
        data.ctrl[:] = np.clip(action, low, high)
        mujoco.mj_step(mj_model, data, nstep=locomotion.FRAME_SKIP)
        qpos.append(data.qpos.copy())
    return np.array(qpos)


def random_actions(nu: int, steps: int = ROLLOUT_STEPS, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (steps, nu)).astype(np.float32)


def test_reset_step_smoke_and_shapes(kit):
    env = kit.env
    obs_size, act_size = SIZES[kit.name]
    assert isinstance(env, Env) and env.backend == "mjx" and env.name == kit.name
    assert (env.observation_size, env.action_size) == (obs_size, act_size)
    assert isinstance(env.sys, mjx.Model) and isinstance(env.mj_model, mujoco.MjModel)
    assert env.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert env.dt == pytest.approx(0.008) and locomotion.EPISODE_LENGTH == 1000
    state = kit.reset(jax.random.PRNGKey(0))
    assert isinstance(state.pipeline_state, mjx.Data)
    assert state.obs.shape == (obs_size,) and state.reward.shape == () == state.done.shape
    state = kit.step(state, jnp.zeros(act_size))
    assert state.obs.shape == (obs_size,) and state.obs.dtype == jnp.float32
    assert bool(jnp.isfinite(state.reward)) and float(state.done) == 0.0
    assert {"x_position", "x_velocity", "reward_forward", "reward_ctrl"} <= set(state.metrics)
    # obs = qpos[1:] ⊕ clip(qvel, ±10), and the pure `observation` agrees with the state.
    data = state.pipeline_state
    expected = np.concatenate([data.qpos[1:], np.clip(data.qvel, -10, 10)])
    np.testing.assert_array_equal(state.obs, expected)
    np.testing.assert_array_equal(env.observation(data), state.obs)
    assert bool(env.is_healthy(data)) == bool(kit.is_healthy(data)) is True  # Eager == jit.


def test_reset_noise_and_determinism(kit):
    env = kit.env
    a, c = kit.reset(jax.random.PRNGKey(3)), kit.reset(jax.random.PRNGKey(4))
    assert not np.array_equal(a.obs, c.obs)
    # The observation is the reset state's: qpos[1:] ⊕ clip(qvel, ±10) (to the float32
    # rounding of the fused reset: 5e-10 measured on walker2d).
    ps = a.pipeline_state
    np.testing.assert_allclose(
        a.obs, np.concatenate([ps.qpos[1:], np.clip(ps.qvel, -10.0, 10.0)]), atol=1e-8
    )
    if kit.name == "hopper":  # vmap == stack (one env is enough: ~30 s per compile)
        keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
        batched = jax.jit(jax.vmap(env.reset))(keys)
        np.testing.assert_allclose(batched.obs, np.stack([a.obs, c.obs]), atol=1e-6)
    dq = np.asarray(a.pipeline_state.qpos) - env.mj_model.qpos0
    dv = np.asarray(a.pipeline_state.qvel)
    assert np.all(np.abs(dq) <= 5e-3 + 1e-7) and np.all(np.abs(dv) <= 5e-3 + 1e-7)
    assert np.abs(dq).max() > 1e-4 and np.abs(dv).max() > 1e-4  # Noise is really applied.


def test_hand_computed_reward(kit):
    env = kit.env
    state = kit.reset(jax.random.PRNGKey(0))
    qpos = env.mj_model.qpos0.copy()  # Standing pose: z = 1.25, angle 0 -> healthy.
    qvel = np.zeros(env.mj_model.nv)
    qvel[0] = 1.0  # Forward slide of ~1 m/s so the x displacement is clearly non-zero.
    before = with_qpos_qvel(state, qpos, qvel)
    action = jnp.asarray(KNOWN_ACTION[kit.name])
    after = kit.step(before, action)
    x0 = float(before.pipeline_state.qpos[0])
    x1 = float(after.pipeline_state.qpos[0])
    assert abs(x1 - x0) > 1e-3
    # gym: reward = (x1 - x0) / dt + healthy_reward - 1e-3 * ||a||^2 with dt = 0.002 * 4 and
    # healthy_reward = 1 (paid whenever terminate_when_unhealthy, gym's default).
    expected = (x1 - x0) / 0.008 + 1.0 - 1e-3 * KNOWN_ACTION_SQNORM[kit.name]
    assert float(after.reward) == pytest.approx(expected, abs=1e-5)
    assert float(after.metrics["reward_ctrl"]) == pytest.approx(
        -1e-3 * KNOWN_ACTION_SQNORM[kit.name]
    )
    assert float(after.metrics["x_velocity"]) == pytest.approx((x1 - x0) / 0.008, abs=1e-5)
    assert float(after.done) == 0.0
    # The physics saw the clipped action.
    np.testing.assert_allclose(after.pipeline_state.ctrl, np.clip(KNOWN_ACTION[kit.name], -1, 1))


def test_termination_through_step(kit):
    env = kit.env
    state = kit.reset(jax.random.PRNGKey(0))
    zeros = jnp.zeros(env.action_size)
    qvel = np.zeros(env.mj_model.nv)
    tilted = env.mj_model.qpos0.copy()
    tilted[2] = 0.3 if kit.name == "hopper" else 1.1  # Beyond |angle| < 0.2 / < 1.
    assert float(kit.step(with_qpos_qvel(state, tilted, qvel), zeros).done) == 1.0
    fast = qvel.copy()
    fast[0] = 150.0  # Forward slide speed; only hopper bounds velocities (|state| < 100).
    done = float(kit.step(with_qpos_qvel(state, env.mj_model.qpos0, fast), zeros).done)
    assert done == (1.0 if kit.name == "hopper" else 0.0)


@pytest.mark.parametrize(
    ("qpos_index", "value", "qvel_index", "qvel_value", "healthy"),
    [
        # qpos[1] = z, qpos[2] = angle; bounds are open intervals as in gym.
        (1, 0.7, None, 0.0, {"hopper": False, "walker2d": False}),
        (1, 0.75, None, 0.0, {"hopper": True, "walker2d": False}),
        (1, 1.9, None, 0.0, {"hopper": True, "walker2d": True}),
        (1, 2.0, None, 0.0, {"hopper": True, "walker2d": False}),
        # z is not in hopper's state check (gym's state_vector()[2:] starts at qpos[2]).
        (1, 150.0, None, 0.0, {"hopper": True, "walker2d": False}),
        (2, 0.199, None, 0.0, {"hopper": True, "walker2d": True}),
        (2, -0.2, None, 0.0, {"hopper": False, "walker2d": True}),
        (2, 0.999, None, 0.0, {"hopper": False, "walker2d": True}),
        (2, -1.0, None, 0.0, {"hopper": False, "walker2d": False}),
        # Unclipped velocities enter hopper's |state| < 100 check.
        (1, 1.25, 5, 99.0, {"hopper": True, "walker2d": True}),
        (1, 1.25, 5, -100.0, {"hopper": False, "walker2d": True}),
        # NaN fails every comparison; walker2d checks no velocities, so it passes (as in gym).
        (1, 1.25, 0, float("nan"), {"hopper": False, "walker2d": True}),
    ],
)
def test_healthy_ranges(kit, qpos_index, value, qvel_index, qvel_value, healthy):
    env = kit.env
    qpos = env.mj_model.qpos0.copy()
    qpos[qpos_index] = value
    qvel = np.zeros(env.mj_model.nv)
    if qvel_index is not None:
        qvel[qvel_index] = qvel_value
    state = with_qpos_qvel(kit.reset(jax.random.PRNGKey(0)), qpos, qvel)
    assert bool(kit.is_healthy(state.pipeline_state)) == healthy[kit.name]


def test_mjx_matches_native_mujoco(kit):
    env = kit.env
    state, actions, out = kit.parity
    qpos0 = np.asarray(state.pipeline_state.qpos, np.float64)
    qvel0 = np.asarray(state.pipeline_state.qvel, np.float64)
    native = native_replay(env.mj_model, qpos0, qvel0, actions.astype(np.float64))
    err = np.abs(np.asarray(out["qpos"], np.float64) - native).max()
    assert err < PARITY_TOL[kit.name], f"{kit.name}: max |qpos diff| {err:.2e}"
    # Rewards from the native x positions with gym's formula; 1e-2 covers the float32 x
    # (x error ~1e-5 / dt 0.008 ~ 1e-3).
    x = np.concatenate([[qpos0[0]], native[:, 0]])
    native_reward = np.diff(x) / 0.008 + 1.0 - 1e-3 * np.sum(actions.astype(np.float64) ** 2, 1)
    np.testing.assert_allclose(out["reward"], native_reward, atol=1e-2)


def test_matches_gymnasium_env(kit):
    # gymnasium's own Hopper-v4 / Walker2d-v4 (native MuJoCo, float64) from the same state:
    # measured max errors on this rollout: obs 6.7e-5 / 2.0e-4 (velocities), reward 3.3e-6 /
    # 1.9e-5; the done flags agree at every step (hopper first done at step 25, walker2d 63).
    gym_id = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}[kit.name]
    state, actions, out = kit.parity
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Hopper-v4 is out of date" deprecation notice.
        reference = gymnasium.make(gym_id).unwrapped
        reference.reset(seed=0)
    reference.set_state(
        np.asarray(state.pipeline_state.qpos, np.float64),
        np.asarray(state.pipeline_state.qvel, np.float64),
    )
    steps = [reference.step(a.astype(np.float64)) for a in actions]
    obs, reward, terminated = (np.array([s[i] for s in steps]) for i in range(3))
    np.testing.assert_allclose(out["obs"], obs, atol=2e-3)
    np.testing.assert_allclose(out["reward"], reward, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(out["done"]) > 0, terminated)
    assert 0 < terminated.sum() < len(actions)  # The rollout covers both cases.


def test_rollout_depends_on_actions_and_start(kit):
    state = kit.reset(jax.random.PRNGKey(2))
    actions = jnp.asarray(random_actions(kit.env.action_size, steps=20, seed=1))
    _, out_a = kit.rollout(state, actions)
    # Other actions, another rollout from the first step on.
    other = jnp.asarray(random_actions(kit.env.action_size, steps=20, seed=2))
    _, out_c = kit.rollout(state, other)
    assert not np.allclose(out_c["obs"][0], out_a["obs"][0], atol=1e-4)
    # Another start, the same actions: another rollout (the step reads its state).
    _, out_s = kit.rollout(kit.reset(jax.random.PRNGKey(5)), actions)
    assert not np.allclose(out_s["obs"][0], out_a["obs"][0], atol=1e-4)
    # Each step's obs is its state's, qpos[1:] ⊕ clipped qvel (qpos logged, qvel via obs).
    np.testing.assert_array_equal(
        out_a["obs"][:, : state.pipeline_state.qpos.size - 1], out_a["qpos"][:, 1:]
    )


def test_wrong_action_shape_raises(kit):
    env = kit.env
    state = kit.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=rf"shape \({env.action_size + 1},\)"):
        kit.step(state, jnp.zeros(env.action_size + 1))  # Raised while tracing.
    with pytest.raises(ValueError, match=rf"expected \({env.action_size},\)"):
        kit.step(state, jnp.zeros((2, env.action_size)))


def test_nan_action_raises(kit):
    env = envs.make(kit.name, check_finite_actions=True)
    assert isinstance(env, FiniteActionCheck) and isinstance(env.env, locomotion.LocomotionEnv)
    assert env.env_name == kit.name
    state = kit.reset(jax.random.PRNGKey(0))
    nan_action = jnp.zeros(env.action_size).at[1].set(jnp.nan)
    with pytest.raises(ValueError, match=rf"{kit.name}: action .*nan.* contains NaN"):
        env.step(state, nan_action)  # Eager: raised before any physics runs.
    inf_action = jnp.zeros(env.action_size).at[0].set(jnp.inf)
    with pytest.raises(ValueError, match=rf"{kit.name}: action .*inf.* contains NaN or inf"):
        env.step(state, inf_action)


def test_fast_physics_matches_its_native_model():
    env = locomotion.make_locomotion("hopper", physics="fast")
    assert env.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations) == (8, 4)
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))
    actions = random_actions(env.action_size, steps=50)
    _, out = rollout_with(jax.jit(env.step), state, actions)
    qpos0 = np.asarray(state.pipeline_state.qpos, np.float64)
    qvel0 = np.asarray(state.pipeline_state.qvel, np.float64)
    native = native_replay(env.mj_model, qpos0, qvel0, actions.astype(np.float64))
    assert np.abs(np.asarray(out["qpos"]) - native).max() < 1e-4


def test_registry_options_and_errors():
    env = envs.make("hopper-medium-expert", physics="fast")
    assert isinstance(env, locomotion.LocomotionEnv) and env.name == "hopper"
    lite = locomotion.make_locomotion("walker2d", physics="gym_lite").mj_model.opt
    assert lite.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert (lite.iterations, lite.ls_iterations) == (8, 4)
    gym = locomotion.load_mj_model("walker2d", "gym").opt  # The XML's own options.
    assert (gym.timestep, gym.iterations, gym.ls_iterations) == (0.002, 100, 50)
    with pytest.raises(ValueError, match="fast"):
        locomotion.make_locomotion("hopper", physics="slow")
    with pytest.raises(ValueError, match="walker2d"):
        locomotion.make_locomotion("cheetah")
    with pytest.raises(ValueError, match="frame_skip"):
        locomotion.make_locomotion("hopper", frame_skip=2)
