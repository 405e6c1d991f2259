"""brax's PPO trains on our MJX hopper (tiny settings), with `rdm_jax.compat` installed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax import compat
from rdm_jax.envs import locomotion

pytestmark = pytest.mark.slow


def test_device_put_replicated_replacement():
    x = {"a": jnp.arange(6.0).reshape(2, 3), "b": np.int32(7)}
    devices = jax.local_devices()[:1]
    out = compat.device_put_replicated(x, devices)
    assert out["a"].shape == (1, 2, 3) and out["b"].shape == (1,)
    np.testing.assert_array_equal(out["a"][0], x["a"])
    # brax's `_unpmap` reads the first addressable shard and squeezes the replica axis.
    np.testing.assert_array_equal(out["a"].addressable_shards[0].data.squeeze(0), x["a"])
    assert out["a"].addressable_shards[0].device == devices[0]
    stacked = compat.device_put_sharded([x], devices)
    np.testing.assert_array_equal(stacked["b"], [7])
    with pytest.raises(ValueError, match="one shard per device"):
        compat.device_put_sharded([x, x], devices)
    with pytest.raises(ValueError, match="empty device list"):
        compat.device_put_replicated(x, [])


def test_install_is_idempotent_and_provides_the_functions():
    compat.install_brax_compat()
    assert compat.install_brax_compat() == []  # Nothing left to install.
    assert callable(jax.device_put_replicated) and callable(jax.device_put_sharded)


def test_brax_ppo_trains_on_hopper():
    from brax.training.agents.ppo import train as ppo

    compat.install_brax_compat()
    env = locomotion.make_locomotion("hopper", physics="fast")
    progress = []
    # 4 envs x unroll 5 x (batch 4 x 2 minibatches / 4 envs) = 40 env steps per training
    # step; 80 timesteps -> 2 training steps, evaluated once after them (num_evals=1: brax
    # compiles its evaluation unroll once per evaluation call site, ~46 s each on one core).
    make_policy, params, metrics = ppo.train(
        env,
        num_timesteps=80,
        episode_length=20,
        num_envs=4,
        num_eval_envs=2,
        batch_size=4,
        num_minibatches=2,
        unroll_length=5,
        num_updates_per_batch=1,
        num_evals=1,
        normalize_observations=True,
        seed=0,
        progress_fn=lambda step, m: progress.append((step, m)),
    )
    assert [step for step, _ in progress] == [80]
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    leaves = jax.tree.leaves(params)
    assert leaves and all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in leaves)
    policy = make_policy(params, deterministic=True)
    # Any observation will do (a jitted reset here would compile the physics once more).
    obs = jnp.linspace(-1.0, 1.0, env.observation_size)
    action, _ = policy(obs, jax.random.PRNGKey(1))
    assert action.shape == (env.action_size,)
    assert bool(jnp.all(jnp.abs(action) <= 1.0))
