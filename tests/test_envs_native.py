"""Native-MuJoCo locomotion env (`envs.native`): parity, batching inside scans, determinism."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_wrappers

from rdm_jax.envs import locomotion, native


@pytest.fixture(scope="module")
def hopper():
    return native.make_native_locomotion("hopper", num_threads=2)


def test_matches_sequential_native_stepping(hopper):
    """Same trajectory as stepping the gym XML with mj_step (float32 state, float64 sim)."""
    state = hopper.reset(jax.random.PRNGKey(0))
    data = mujoco.MjData(hopper.mj_model)
    data.qpos[:] = np.asarray(state.pipeline_state.qpos)
    data.qvel[:] = np.asarray(state.pipeline_state.qvel)
    step = jax.jit(hopper.step)
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (60, 3)).astype(np.float32)
    for a in actions:
        x_before = data.qpos[0]
        state = step(state, jnp.asarray(a))
        data.ctrl[:] = a
        mujoco.mj_step(hopper.mj_model, data, nstep=locomotion.FRAME_SKIP)
        # The carried state is float32, so agreement is to float32 rounding, not bits.
        np.testing.assert_allclose(state.pipeline_state.qpos, data.qpos, atol=2e-5)
        np.testing.assert_allclose(state.pipeline_state.qvel, data.qvel, atol=2e-4)
        reward = (data.qpos[0] - x_before) / hopper.dt + 1.0 - 1e-3 * np.sum(a**2)
        np.testing.assert_allclose(float(state.reward), reward, rtol=1e-3, atol=2e-3)
    assert hopper.backend == "native"
    assert state.obs.shape == (11,)


def test_batched_in_brax_training_wrappers_and_deterministic(hopper):
    """vmap + scan through brax's training wrappers (what PPO compiles); same key, same run."""
    env = brax_wrappers.EvalWrapper(brax_wrappers.wrap(hopper, episode_length=50, action_repeat=1))
    b = 8  # > 2 × num_threads: the batch is split over the threads

    def rollout(key):
        state = env.reset(jax.random.split(key, b))

        def body(s, k):
            a = jax.random.uniform(k, (b, 3), minval=-1.0, maxval=1.0)
            return env.step(s, a), s.obs

        return jax.lax.scan(body, state, jax.random.split(key, 80))

    run = jax.jit(rollout)
    final, obs = run(jax.random.PRNGKey(1))
    _, obs2 = run(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(obs, obs2)
    _, obs3 = run(jax.random.PRNGKey(2))  # another key: other resets, so other starts
    assert not np.allclose(obs3[0], obs[0])
    assert obs.shape == (80, b, 11) and np.all(np.isfinite(obs))
    # Random actions topple the hopper: episodes end and auto-reset inside the scan.
    assert float(final.info["eval_metrics"].episode_steps.sum()) > 0
    # Each env of the batch followed its own trajectory.
    assert np.unique(np.asarray(obs[-1, :, 0])).size == b
    # One env alone gives the same steps as its row of the batch (batch order is kept).
    single = jax.jit(hopper.step)
    s1 = jax.tree.map(
        lambda x: x[3], jax.jit(jax.vmap(hopper.reset))(jax.random.split(jax.random.PRNGKey(2), b))
    )
    batch = jax.jit(jax.vmap(hopper.reset))(jax.random.split(jax.random.PRNGKey(2), b))
    a = jnp.linspace(-0.5, 0.5, b * 3).reshape(b, 3)
    np.testing.assert_array_equal(
        single(s1, a[3]).obs, jax.jit(jax.vmap(hopper.step))(batch, a).obs[3]
    )


def test_unknown_env_is_refused():
    with pytest.raises(ValueError, match="ant"):
        native.make_native_locomotion("ant")


def test_make_selects_the_backend_and_refuses_bad_ones():
    from rdm_jax import envs

    env = envs.make("walker2d-medium-expert", backend="native", num_threads=1)
    assert isinstance(env, native.NativeLocomotionEnv) and env.backend == "native"
    assert not isinstance(envs.make("hopper"), native.NativeLocomotionEnv)
    with pytest.raises(ValueError, match="backend='warp'"):
        envs.make("hopper", backend="warp")
    with pytest.raises(ValueError, match="maze2d-umaze"):
        envs.make("maze2d-umaze", backend="native")
