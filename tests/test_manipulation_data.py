"""Scripted manipulation demonstrations: layout, episode flags, determinism, dispatch, cards.

Every request uses chunk_size 2 and 200-step episodes, the shapes of the episode runner that
`tests/test_envs_manipulation.py` compiles, so the two modules share one MJX compile.
"""

import json

import numpy as np
import pytest

from rdm_jax.data import cache, card, d4rl, generate, manipulation_data, transitions

pytestmark = pytest.mark.slow

CHUNK = 2
N_STEPS = 450  # 3 episodes of 200 steps, the last one cut at 50.


def _gen(name="close-box-demos", num_steps=N_STEPS, seed=0, **kw):
    return manipulation_data.generate_manipulation_dataset(
        name, num_steps, seed, chunk_size=CHUNK, **kw
    )


@pytest.fixture(scope="module")
def demos():
    return _gen()


def test_layout_flags_and_metadata(demos):
    n = N_STEPS
    assert demos.observations.shape == (n, 12) and demos.actions.shape == (n, 4)
    assert demos.next_observations.shape == (n, 12) and demos.rewards.shape == (n,)
    assert demos.infos["success"].dtype == bool and demos.infos["phase"].dtype == np.int32
    assert not demos.terminals.any()
    np.testing.assert_array_equal(np.flatnonzero(demos.timeouts), [199, 399, 449])
    bounds = transitions.episode_bounds(demos.terminals, demos.timeouts)
    np.testing.assert_array_equal(bounds, [[0, 200], [200, 400], [400, 450]])
    assert np.all(np.abs(demos.actions) <= 1.0)
    for start, end in bounds:  # one continuous episode between the flags
        np.testing.assert_array_equal(
            demos.next_observations[start : end - 1], demos.observations[start + 1 : end]
        )
    # Success flags agree with the recorded angle after the step (close-box: <= 0.15 rad).
    np.testing.assert_array_equal(demos.infos["success"], demos.next_observations[:, 7] <= 0.15)
    phases = demos.infos["phase"]
    assert phases.min() == manipulation_data.REACH and phases.max() <= manipulation_data.RETREAT
    meta = demos.metadata
    assert meta["env"] == "close-box" and meta["physics"] == "mjx"
    assert meta["episodes"] == 3 and meta["steps"] == n and meta["episode_length"] == 200
    assert 0.0 <= meta["final_success_rate"] <= meta["success_rate"] <= 1.0
    assert meta["action_noise"] == 0.3 and meta["waypoint_noise"] == 0.008
    assert "scripted waypoints" in meta["policy"] and "git_commit" in meta


def test_same_seed_same_data_and_prefix_property(demos):
    again = _gen()
    for key in ("observations", "actions", "rewards", "timeouts", "next_observations"):
        np.testing.assert_array_equal(getattr(again, key), getattr(demos, key), err_msg=key)
    other = _gen(seed=1)
    assert not np.array_equal(other.observations, demos.observations)
    # Episode j depends only on (seed, j): a shorter request is a prefix.
    short = _gen(num_steps=200)
    np.testing.assert_array_equal(short.observations, demos.observations[:200])
    assert short.timeouts[-1] and short.metadata["episodes"] == 1


def test_noise_options_change_the_data(demos):
    quiet = _gen(action_noise=0.0, waypoint_noise=0.0)
    assert quiet.metadata["success_rate"] == 1.0  # the noiseless controller succeeds
    assert not np.array_equal(quiet.actions, demos.actions)


def test_dispatch_cache_and_card(tmp_path):
    for name in manipulation_data.MANIPULATION_DATASETS:
        assert name in generate.DATASET_NAMES
        assert generate.DEFAULT_STEPS[name] == 60_000  # 300 episodes of 200 steps
        assert generate.default_physics(name) == "mjx"
        assert generate.generator_version(name) == manipulation_data.GENERATOR_VERSION
    out = tmp_path / "close-fridge-demos.hdf5"
    result = cache.get_or_create(
        "close-fridge-demos", num_steps=200, out=out, chunk_size=CHUNK, action_noise=0.1
    )
    assert result.created and out.is_file()
    loaded = d4rl.load_d4rl(out, obs_dim=12, act_dim=4)
    np.testing.assert_array_equal(loaded.infos["phase"], result.data.infos["phase"])
    with open(card.card_path(out)) as f:
        summary = json.load(f)
    assert summary["episodes"] == 1 and summary["transitions"] == 200
    assert summary["normalized_score"] is None
    assert summary["metadata"]["success_rate"] in (0.0, 1.0)
    assert summary["metadata"]["action_noise"] == 0.1
    reused = cache.get_or_create(
        "close-fridge-demos", num_steps=200, out=out, chunk_size=4, action_noise=0.1
    )
    assert not reused.created  # chunk_size is not part of the request


def test_errors_name_the_bad_value():
    with pytest.raises(ValueError, match="Unknown manipulation dataset 'open-box'"):
        manipulation_data.generate_manipulation_dataset("open-box", 10)
    with pytest.raises(ValueError, match="Unknown manipulation physics 'native'"):
        manipulation_data.generate_manipulation_dataset("open-box-demos", 10, physics="native")
    with pytest.raises(ValueError, match="num_steps and chunk_size must be >= 1; got 0"):
        manipulation_data.generate_manipulation_dataset("open-box-demos", 0)
    with pytest.raises(ValueError, match=r"action_noise=-0\.1"):
        manipulation_data.generate_manipulation_dataset("open-box-demos", 10, action_noise=-0.1)
    with pytest.raises(ValueError, match=r"unknown options \['noise'\]"):
        generate.data_options("close-box-demos", {"noise": 0.1})
