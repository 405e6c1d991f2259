"""MJX manipulation tasks (open-box, close-box, close-fridge): API, shapes, success, episodes.

All three tasks share one compiled episode runner (`TaskParams` is an argument), the same
one `tests/test_manipulation_data.py` uses (batch 2, 200 steps), so the module pays for one
MJX compile (about 1.5 min cold on the 2-core CPU; seconds with the persistent cache).
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from rdm_jax import envs
from rdm_jax.data import manipulation_data
from rdm_jax.envs import manipulation

pytestmark = pytest.mark.slow

TASKS = manipulation.TASK_NAMES
T = manipulation.EPISODE_LENGTH


@pytest.fixture(scope="module")
def task_envs():
    # No NaN host callback (envs.make's default: JAX does not persist executables with host
    # callbacks); the check is tested eagerly in test_step_api_and_action_errors.
    return {name: envs.make(name) for name in TASKS}


@pytest.fixture(scope="module")
def reset():
    return jax.jit(manipulation.task_reset)


def _episodes(env, indices, action_noise=0.0, waypoint_noise=0.0, seed=0):
    noise = manipulation_data.noise_scales(action_noise, waypoint_noise)
    cfg = manipulation_data.ControllerConfig()
    indices = jnp.asarray(indices, jnp.int32)
    return manipulation_data.run_episodes(
        env.params, cfg, noise, jax.random.PRNGKey(seed), indices, T
    )


@pytest.fixture(scope="module")
def noiseless(task_envs):
    """Two noiseless scripted episodes per task: Record of [2, T, ...] numpy arrays."""
    return {
        name: jax.tree.map(np.asarray, _episodes(env, [0, 1])) for name, env in task_envs.items()
    }


def test_registry_and_unknown_names():
    for name in TASKS:
        assert name in envs.ENV_NAMES and name in envs.MANIPULATION_ENVS
        env = envs.make(name)
        assert isinstance(env, manipulation.ManipulationEnv)
        assert (env.observation_size, env.action_size) == (12, 4)
        assert env.episode_length == 200 and env.dt == pytest.approx(0.04)
    assert envs.env_name_from_dataset("close-fridge-demos") == "close-fridge"
    with pytest.raises(ValueError, match="Unknown environment 'open-boxes'"):
        envs.make("open-boxes")
    with pytest.raises(ValueError, match=r"Unknown manipulation env 'open-drawer'.*close-box"):
        manipulation.make_manipulation("open-drawer")
    with pytest.raises(ValueError, match="Unknown manipulation env 'fridge'"):
        manipulation.load_mj_model("fridge")
    with pytest.raises(ValueError, match="backend='native' exists for"):
        envs.make("open-box", backend="native")
    with pytest.raises(ValueError, match=r"open-box: unknown keyword arguments \['physics'\]"):
        envs.make("open-box", physics="fast")


def test_handle_position_matches_mujoco_kinematics(task_envs):
    for name, env in task_envs.items():
        data = mujoco.MjData(env.mj_model)
        for angle in (0.0, 0.6, 1.5):
            data.qpos[manipulation.HINGE] = angle
            mujoco.mj_forward(env.mj_model, data)
            got = np.asarray(env.handle_position(jnp.float32(angle)))
            np.testing.assert_allclose(got, data.geom("handle").xpos, atol=1e-6, err_msg=name)


def test_reset_shapes_dtypes_ranges_and_key_dependence(task_envs, reset):
    observe = jax.jit(manipulation.task_observation)
    for env in task_envs.values():
        key = jax.random.PRNGKey(3)
        state = reset(env.params, key)
        assert state.obs.shape == (12,) and state.obs.dtype == jnp.float32
        assert state.reward.shape == () and state.done.shape == ()
        assert set(state.metrics) == {"success", "joint_angle", "goal_distance"}
        # The observation is the reset state's (`task_observation` of its data).
        np.testing.assert_allclose(
            state.obs, observe(env.params, state.pipeline_state), rtol=1e-6, atol=1e-7
        )
        other = reset(env.params, jax.random.PRNGKey(4))
        assert not np.array_equal(state.obs, other.obs)
        obs = np.asarray(state.obs)
        lo, hi = env.spec.angle_range
        assert lo <= obs[7] <= hi and obs[8] == 0.0
        start = np.asarray(env.spec.gripper_start)
        assert np.all(np.abs(obs[:3] - start) <= manipulation.START_NOISE + 1e-6)
        assert obs[3] == pytest.approx(2 * manipulation.MAX_FINGER)  # fingers open
        np.testing.assert_allclose(obs[4:7], env.handle_position(obs[7]), atol=1e-6)
        assert float(state.metrics["success"]) == 0.0


def test_vmapped_reset_equals_single_resets(task_envs, reset):
    env = task_envs["close-fridge"]
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    batched = jax.jit(jax.vmap(manipulation.task_reset, in_axes=(None, 0)))(env.params, keys)
    single = np.stack([reset(env.params, k).obs for k in keys])
    np.testing.assert_array_equal(batched.obs, single)


def test_success_is_the_angle_past_the_threshold(task_envs):
    # open-box succeeds at angle >= 1.3 rad, close-box / close-fridge at <= 0.15 rad.
    for name, env in task_envs.items():
        goal, direction = env.spec.goal, env.spec.direction
        for delta, expected in ((0.05, 1.0), (-0.05, 0.0)):
            angle = goal + direction * delta
            qpos = manipulation.initial_qpos(env.params, angle, jnp.array([0.0, -0.2, 0.3]))
            state = env.reset_to(qpos)
            assert float(state.metrics["success"]) == expected, (name, angle)
            distance = max(direction * (goal - angle), 0.0) / float(env.params.arc)
            assert float(state.metrics["goal_distance"]) == pytest.approx(distance, abs=1e-6)


def test_step_api_and_action_errors(task_envs):
    env = task_envs["open-box"]
    state = env.reset_to(manipulation.initial_qpos(env.params, 0.0, jnp.array([0, -0.2, 0.3])))
    out = jax.eval_shape(env.step, state, jnp.zeros(4))
    assert out.obs.shape == (12,) and out.obs.dtype == jnp.float32
    assert out.reward.shape == () and out.reward.dtype == jnp.float32
    assert out.pipeline_state.qpos.shape == (6,)
    with pytest.raises(ValueError, match=r"open-box: action has shape \(3,\); expected \(4,\)"):
        env.step(state, jnp.zeros(3))
    checked = envs.make("close-box", check_finite_actions=True)  # FiniteActionCheck
    with pytest.raises(ValueError, match=r"close-box: action \[.*nan.*\] contains NaN"):
        checked.step(state, jnp.array([0.0, jnp.nan, 0.0, 0.0]))


def test_action_to_ctrl_scales_and_clips(task_envs):
    env = task_envs["close-box"]
    state = env.reset_to(manipulation.initial_qpos(env.params, 0.0, jnp.array([0, -0.2, 0.3])))
    ctrl = manipulation.action_to_ctrl(env.params, state.pipeline_state, jnp.array([1, -2, 0, 1]))
    # Target = grip point + 0.015 a (a clipped to [-1, 1]); fingers shut at a[3] = 1.
    np.testing.assert_allclose(ctrl, [0.015, -0.215, 0.3, 0.0, 0.0], atol=1e-7)
    ctrl = manipulation.action_to_ctrl(env.params, state.pipeline_state, jnp.array([0, 0, 0, -1]))
    np.testing.assert_allclose(ctrl[3:], [manipulation.MAX_FINGER] * 2, atol=1e-7)


def test_noiseless_scripted_episodes_succeed(noiseless):
    """The controller opens / closes the object: every phase runs, success at the end."""
    for name, rec in noiseless.items():
        assert rec.obs.shape == (2, T, 12) and rec.action.shape == (2, T, 4)
        assert rec.obs.dtype == np.float32 and rec.phase.dtype == np.int32
        assert np.all(np.abs(rec.action) <= 1.0)
        assert rec.success[:, -1].all(), name
        assert np.all(rec.phase[:, -1] == manipulation_data.RETREAT), name
        # The return is the progress d(θ_0) - d(θ_T), about 1 from the middle of the range.
        returns = rec.reward.sum(axis=1)
        assert np.all(returns > 0.7) and np.all(returns < 1.3), (name, returns)
        # obs[t + 1] is next_obs[t] (one continuous episode).
        np.testing.assert_array_equal(rec.obs[:, 1:], rec.next_obs[:, :-1])
        # While driving, the gripper holds the handle (within 2 cm).
        drive = rec.phase == manipulation_data.DRIVE
        gap = np.linalg.norm(rec.obs[..., 0:3] - rec.obs[..., 4:7], axis=-1)
        assert drive.sum() > 20 and np.all(gap[drive] < 0.02), name


def test_episodes_are_keyed_per_index_and_batch_independent(task_envs, noiseless):
    env = task_envs["open-box"]
    swapped = jax.tree.map(np.asarray, _episodes(env, [1, 0]))
    for a, b in zip(swapped, noiseless["open-box"], strict=True):
        np.testing.assert_array_equal(a, b[::-1])
    noisy = jax.tree.map(np.asarray, _episodes(env, [0, 1], 0.3, 0.008))
    # The noise of episode j comes from fold_in(root, j), not from its batch row.
    noisy_swapped = jax.tree.map(np.asarray, _episodes(env, [1, 0], 0.3, 0.008))
    np.testing.assert_array_equal(noisy_swapped.obs, noisy.obs[::-1])
    assert not np.array_equal(noisy.obs, noiseless["open-box"].obs)
    other_seed = jax.tree.map(np.asarray, _episodes(env, [0, 1], 0.3, 0.008, seed=1))
    assert not np.array_equal(noisy.obs, other_seed.obs)
