"""Tests for rdm_jax.data.sequence: returns-to-go, windows, padding, sampling."""

import logging

import jax
import numpy as np
import pytest
from scipy import stats

from rdm_jax.data.sequence import (
    SequenceConfig,
    discounted_returns_to_go,
    make_sequence_dataset,
    sample_batch,
)
from rdm_jax.data.transitions import TransitionData


def _tagged_data(lengths, end_flags) -> TransitionData:
    """Episodes whose observations are (episode id, step, 0.5 * step) and actions (id, -step).

    end_flags[e] is "terminal" or "timeout" for the last step of episode e.
    """
    obs, act, term, tout = [], [], [], []
    for e, (length, flag) in enumerate(zip(lengths, end_flags, strict=True)):
        t = np.arange(length, dtype=np.float32)
        obs.append(np.stack([np.full(length, e), t, 0.5 * t], axis=1))
        act.append(np.stack([np.full(length, e + 1.0), -t], axis=1))
        last = np.arange(length) == length - 1
        term.append(last & (flag == "terminal"))
        tout.append(last & (flag == "timeout"))
    n = sum(lengths)
    return TransitionData(
        observations=np.concatenate(obs).astype(np.float32),
        actions=np.concatenate(act).astype(np.float32),
        rewards=np.ones(n, np.float32),
        terminals=np.concatenate(term),
        timeouts=np.concatenate(tout),
    )


def _unnorm(ds, batch):
    obs = np.asarray(ds.obs_normalizer.unnormalize(batch.observations))
    act = np.asarray(ds.act_normalizer.unnormalize(batch.actions))
    return np.round(obs, 3), np.round(act, 3)


def test_returns_to_go_golden():
    # Episode A: rewards [1, 2, 3], ends at a true terminal. Episode B: rewards [4, 5],
    # ends at a timeout. discount 0.5, returns_scale 2, termination_penalty -10.
    # A: rewards with penalty [1, 2, -7]; R2 = -7, R1 = 2 + .5 * -7 = -1.5,
    #    R0 = 1 + .5 * -1.5 = 0.25 -> / 2 = [0.125, -0.75, -3.5].
    # B: no penalty (timeout); R1 = 5, R0 = 4 + .5 * 5 = 6.5 -> / 2 = [3.25, 2.5].
    # Padding (length 3 + H - 1 = 4) is 0 after the end.
    data = TransitionData(
        observations=np.arange(10, dtype=np.float32).reshape(5, 2),
        actions=np.zeros((5, 1), np.float32),
        rewards=np.array([1, 2, 3, 4, 5], np.float32),
        terminals=np.array([0, 0, 1, 0, 0], bool),
        timeouts=np.array([0, 0, 0, 0, 1], bool),
    )
    cfg = SequenceConfig(
        horizon=2, max_path_length=10, discount=0.5, returns_scale=2.0, termination_penalty=-10.0
    )
    ds = make_sequence_dataset(data, cfg)
    np.testing.assert_allclose(
        ds.returns_to_go, [[0.125, -0.75, -3.5, 0.0], [3.25, 2.5, 0.0, 0.0]], atol=1e-6
    )
    np.testing.assert_array_equal(ds.lengths, [3, 2])
    # Batch.returns is the stored (scaled) value at the window start.
    batch = sample_batch(ds, jax.random.key(0), 64)
    start_obs = np.round(np.asarray(ds.obs_normalizer.unnormalize(batch.observations[:, 0])))
    flat_rtg = {0: 0.125, 2: -0.75, 4: -3.5, 6: 3.25, 8: 2.5}  # keyed by obs[0] = 2 * index
    want = [flat_rtg[int(o)] for o in start_obs[:, 0]]
    np.testing.assert_allclose(batch.returns[:, 0], want, atol=1e-6)
    assert batch.returns.shape == (64, 1)


def test_discounted_returns_helper():
    # gamma = 1 is a reversed cumsum: [1, 2, 3] -> [6, 5, 3].
    np.testing.assert_allclose(discounted_returns_to_go([1.0, 2.0, 3.0], 1.0), [6, 5, 3])


def test_truncation_warns_and_keeps_full_episode_returns(caplog):
    # One 5-step episode of reward 1, max_path_length 3, gamma .5: R0 over the FULL
    # episode = 1 + .5 + .25 + .125 + .0625 = 1.9375 (truncated would be 1.75);
    # R1 = 1.875, R2 = 1.75.
    data = _tagged_data([5, 2], ["timeout", "timeout"])
    cfg = SequenceConfig(horizon=2, max_path_length=3, discount=0.5, termination_penalty=0.0)
    with caplog.at_level(logging.WARNING, logger="rdm_jax.data.sequence"):
        ds = make_sequence_dataset(data, cfg)
    assert "1 of 2 episodes are longer than max_path_length=3" in caplog.text
    np.testing.assert_array_equal(ds.lengths, [3, 2])
    np.testing.assert_allclose(ds.returns_to_go[0, :3], [1.9375, 1.875, 1.75])


@pytest.mark.parametrize("include_actions", [False, True])
def test_windows_and_padding(include_actions):
    lengths = [6, 2, 4]
    data = _tagged_data(lengths, ["terminal", "timeout", "terminal"])
    cfg = SequenceConfig(horizon=4, max_path_length=10, include_actions=include_actions)
    ds = make_sequence_dataset(data, cfg)
    # With padding every real step starts a window: 6 + 2 + 4 = 12.
    assert ds.num_windows == 12 and ds.observations.shape == (3, 6 + 4 - 1, 3)
    batch = sample_batch(ds, jax.random.key(1), 256)
    obs, act = _unnorm(ds, batch)
    episode = obs[:, 0, 0].astype(int)
    length = np.array(lengths)[episode]
    start = obs[:, 0, 1].astype(int)
    steps = start[:, None] + np.arange(4)[None]
    # Never crosses an episode boundary; valid marks the real steps.
    np.testing.assert_array_equal(obs[..., 0], np.repeat(episode[:, None], 4, axis=1))
    np.testing.assert_array_equal(batch.valid, steps < length[:, None])
    # Real steps follow the episode; padding repeats the last state, actions are 0.
    want_step = np.minimum(steps, length[:, None] - 1)
    np.testing.assert_array_equal(obs[..., 1], want_step)
    np.testing.assert_allclose(obs[..., 2], 0.5 * want_step)
    valid = np.asarray(batch.valid)
    np.testing.assert_allclose(act[..., 1][valid], -steps[valid])
    np.testing.assert_allclose(act[~valid], 0.0, atol=1e-3)
    assert (~valid).any() and valid.all(axis=1).any()  # Both kinds were sampled.
    np.testing.assert_array_equal(batch.goals, batch.observations[:, -1])
    want_dim = 3 + 2 if include_actions else 3
    assert batch.trajectories.shape == (256, 4, want_dim) and ds.transition_dim == want_dim
    if include_actions:
        np.testing.assert_array_equal(batch.trajectories[..., :2], batch.actions)
        np.testing.assert_array_equal(batch.trajectories[..., 2:], batch.observations)


def test_no_padding_windows_inside_episodes(caplog):
    lengths = [6, 2, 4]
    data = _tagged_data(lengths, ["terminal", "timeout", "terminal"])
    cfg = SequenceConfig(horizon=4, max_path_length=10, use_padding=False)
    with caplog.at_level(logging.WARNING, logger="rdm_jax.data.sequence"):
        ds = make_sequence_dataset(data, cfg)
    assert "dropped 1 of 3 episodes shorter than horizon=4" in caplog.text
    # Starts 0..len-H: 3 windows in the 6-step episode, 1 in the 4-step one.
    assert ds.num_windows == 4
    np.testing.assert_array_equal(ds.indices, [[0, 0], [0, 1], [0, 2], [1, 0]])
    batch = sample_batch(ds, jax.random.key(2), 128)
    obs, _ = _unnorm(ds, batch)
    assert bool(batch.valid.all())
    np.testing.assert_array_equal(np.diff(obs[..., 1], axis=1), 1.0)  # Consecutive steps.
    assert set(obs[:, 0, 0].astype(int)) == {0, 2}


def test_sampling_deterministic_and_jit_matches():
    ds = make_sequence_dataset(
        _tagged_data([5, 3], ["terminal", "timeout"]),
        SequenceConfig(horizon=3, max_path_length=8, include_actions=True),
    )
    key = jax.random.key(3)
    a = sample_batch(ds, key, 32)
    with jax.disable_jit():  # Op by op, no compilation: the key alone decides the batch.
        c = sample_batch(ds, key, 32)
    for x, z in zip(a, c, strict=True):
        np.testing.assert_array_equal(x, z)
    other = sample_batch(ds, jax.random.key(4), 32)
    assert not np.array_equal(a.observations, other.observations)
    # A new key (or a new dataset of the same shapes) does not retrace.
    traces = []

    @jax.jit
    def counted(dataset, k):
        traces.append(None)
        return sample_batch(dataset, k, 8)

    counted(ds, jax.random.key(5))
    counted(ds, jax.random.key(6))
    assert len(traces) == 1


def test_uniform_window_coverage():
    # 10 windows (lengths 6 + 4, padding); 20000 draws. Under uniform sampling the
    # chi-square statistic has 9 degrees of freedom; reject only below p = 1e-3.
    ds = make_sequence_dataset(
        _tagged_data([6, 4], ["terminal", "terminal"]), SequenceConfig(horizon=3, max_path_length=6)
    )
    batch = sample_batch(ds, jax.random.key(5), batch_size=20000)
    first = np.round(np.asarray(ds.obs_normalizer.unnormalize(batch.observations[:, 0])), 3)
    window_id = (first[:, 0] * 6 + first[:, 1]).astype(int)  # episode * 6 + start
    counts = np.bincount(window_id, minlength=12)[[0, 1, 2, 3, 4, 5, 6, 7, 8, 9]]
    assert counts.sum() == 20000 and (counts > 0).all()
    assert stats.chisquare(counts).pvalue > 1e-3


def test_errors():
    data = _tagged_data([3, 2], ["terminal", "timeout"])
    with pytest.raises(ValueError, match="horizon=8 > max_path_length=5 with use_padding=False"):
        SequenceConfig(horizon=8, max_path_length=5, use_padding=False)
    with pytest.raises(ValueError, match=r"unknown normalizer 'minmax'.*'cdf'"):
        SequenceConfig(horizon=2, max_path_length=5, normalizer="minmax")
    with pytest.raises(ValueError, match=r"discount=1\.5"):
        SequenceConfig(horizon=2, max_path_length=5, discount=1.5)
    with pytest.raises(ValueError, match="no window fits: the longest episode has 3 steps"):
        make_sequence_dataset(data, SequenceConfig(horizon=4, max_path_length=5, use_padding=False))
    ds = make_sequence_dataset(data, SequenceConfig(horizon=2, max_path_length=5))
    with pytest.raises(ValueError, match="batch_size=0"):
        sample_batch(ds, jax.random.key(0), 0)
    with pytest.raises(ValueError, match=r"rest_dims=\(2, 2\); expected distinct"):
        SequenceConfig(horizon=2, max_path_length=5, rest_dims=(2, 2))
    with pytest.raises(ValueError, match=r"rest_dims=\(-1,\)"):
        SequenceConfig(horizon=2, max_path_length=5, rest_dims=(-1,))
    with pytest.raises(ValueError, match=r"rest_dims \[3\] are not observation channels.*\[0, 3\)"):
        make_sequence_dataset(data, SequenceConfig(horizon=2, max_path_length=5, rest_dims=(1, 3)))


def test_rest_padding_zeroes_velocity_channels_of_padded_steps_only():
    """With rest_dims, padded steps keep the last state's other channels and zero those."""
    lengths = [6, 2, 4]
    data = _tagged_data(lengths, ["terminal", "timeout", "terminal"])
    edge = make_sequence_dataset(data, SequenceConfig(horizon=4, max_path_length=10))
    rest = make_sequence_dataset(
        data, SequenceConfig(horizon=4, max_path_length=10, rest_dims=(2,))
    )
    # The same normalizer (fit on real steps only) and windows.
    np.testing.assert_array_equal(rest.indices, edge.indices)
    np.testing.assert_allclose(rest.obs_normalizer.mins, edge.obs_normalizer.mins)
    e_obs = np.asarray(edge.obs_normalizer.unnormalize(edge.observations))
    r_obs = np.asarray(rest.obs_normalizer.unnormalize(rest.observations))
    real = np.arange(e_obs.shape[1])[None, :] < np.array(lengths)[:, None]  # [E, L]
    np.testing.assert_allclose(r_obs[real], e_obs[real], atol=1e-5)
    np.testing.assert_allclose(r_obs[~real][:, :2], e_obs[~real][:, :2], atol=1e-5)
    np.testing.assert_allclose(r_obs[~real][:, 2], 0.0, atol=1e-5)
    assert (np.abs(e_obs[~real][:, 2]) > 0.4).all()  # edge padding kept the last 0.5 * step
    # Goals of windows that end in padding are the rest state too.
    batch = sample_batch(rest, jax.random.key(1), 256)
    goals = np.asarray(rest.obs_normalizer.unnormalize(batch.goals))
    padded_end = ~np.asarray(batch.valid[:, -1])
    assert padded_end.any()
    np.testing.assert_allclose(goals[padded_end, 2], 0.0, atol=1e-5)


def test_gaussian_normalizer_plumbing():
    kind = "gaussian"  # "cdf" goes through the same calls; tests/test_normalizers.py covers it.
    data = _tagged_data([5, 3], ["terminal", "timeout"])
    ds = make_sequence_dataset(data, SequenceConfig(horizon=3, max_path_length=8, normalizer=kind))
    assert type(ds.obs_normalizer).kind == kind
    obs, _ = _unnorm(ds, sample_batch(ds, jax.random.key(6), 16))
    assert set(obs[:, 0, 0].astype(int)) <= {0, 1}
