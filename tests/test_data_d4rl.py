"""Tests for rdm_jax.data.d4rl and transitions: layouts, validation errors, atomic writes."""

import os

import h5py
import numpy as np
import pytest

from rdm_jax.data import d4rl
from rdm_jax.data.d4rl import load_d4rl, write_d4rl
from rdm_jax.data.transitions import InvalidDatasetError, TransitionData, episode_bounds

N, OBS, ACT = 7, 4, 2


def _data(next_obs=True) -> TransitionData:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(N, OBS)).astype(np.float32)
    return TransitionData(
        observations=obs,
        actions=rng.uniform(-1, 1, size=(N, ACT)).astype(np.float32),
        rewards=rng.normal(size=N).astype(np.float32),
        terminals=np.array([0, 0, 1, 0, 0, 0, 0], bool),
        timeouts=np.array([0, 0, 0, 0, 0, 1, 0], bool),
        next_observations=(obs + 1.0) if next_obs else None,
        infos={"goal": rng.normal(size=(N, 2)).astype(np.float32)},
        metadata={"env": "maze2d-umaze", "seed": 3, "noise": 0.25},
    )


def _raw_d4rl_file(path, **overrides):
    """Writes a file with raw h5py in the exact D4RL layout (float terminals, no marker)."""
    rng = np.random.default_rng(1)
    arrays = {
        "observations": rng.normal(size=(N, OBS)).astype(np.float32),
        "actions": rng.normal(size=(N, ACT)).astype(np.float32),
        "rewards": rng.normal(size=N).astype(np.float32),
        "terminals": np.array([0, 0, 1, 0, 0, 0, 0], np.float32),
        "timeouts": np.array([0, 0, 0, 0, 1, 0, 0], bool),
        "infos/goal": rng.normal(size=(N, 2)),
        "infos/qpos": rng.normal(size=(N, 2)),
    }
    arrays.update(overrides)
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            if value is not None:
                f.create_dataset(key, data=value)
        # D4RL v1+ files carry a metadata group: scalar datasets and policy weights.
        f.create_dataset("metadata/algorithm", data=b"SAC")
        f.create_dataset("metadata/iteration", data=np.int64(1000))
        f.create_dataset("metadata/policy/fc0/weight", data=np.zeros((3, 3)))
    return arrays


def _assert_same(a: TransitionData, b: TransitionData):
    for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    if a.next_observations is None:
        assert b.next_observations is None
    else:
        np.testing.assert_array_equal(a.next_observations, b.next_observations)
    assert a.infos.keys() == b.infos.keys()
    for k in a.infos:
        np.testing.assert_array_equal(a.infos[k], b.infos[k])
    assert a.metadata == b.metadata


@pytest.mark.parametrize("next_obs", [True, False])
def test_round_trip(tmp_path, next_obs):
    data = _data(next_obs)
    path = tmp_path / "ds.hdf5"
    write_d4rl(path, data)
    loaded = load_d4rl(path, obs_dim=OBS, act_dim=ACT)
    _assert_same(data, loaded)
    assert loaded.observations.dtype == np.float32 and loaded.terminals.dtype == np.bool_
    assert (loaded.num_transitions, loaded.obs_dim, loaded.act_dim) == (N, OBS, ACT)
    assert os.listdir(tmp_path) == ["ds.hdf5"]  # No temp file left behind.


def test_raw_d4rl_layout_loads(tmp_path):
    path = tmp_path / "maze2d.hdf5"
    raw = _raw_d4rl_file(path)
    data = load_d4rl(path)
    np.testing.assert_array_equal(data.terminals, raw["terminals"] == 1)
    np.testing.assert_array_equal(data.timeouts, raw["timeouts"])
    np.testing.assert_allclose(data.infos["goal"], raw["infos/goal"])
    assert set(data.infos) == {"goal", "qpos"}
    assert data.next_observations is None
    # Scalar D4RL metadata is read; the policy weight array is skipped.
    assert data.metadata == {"algorithm": "SAC", "iteration": 1000}


def test_d4rl_without_timeouts_loads(tmp_path):
    # D4RL v0 files have no 'timeouts'; episodes then end only at terminals.
    path = tmp_path / "v0.hdf5"
    _raw_d4rl_file(path, timeouts=None)
    data = load_d4rl(path)
    assert not data.timeouts.any() and data.timeouts.shape == (N,)


def test_minari_layout_loads(tmp_path):
    # Minari: episode_{i} groups, observations of length T+1, T actions/rewards/flags.
    path = tmp_path / "main_data.hdf5"
    rng = np.random.default_rng(2)
    eps = []
    with h5py.File(path, "w") as f:
        f.attrs["dataset_id"] = "pointmaze/umaze-v2"
        for i, (steps, term) in enumerate([(3, True), (2, False)]):
            obs = rng.normal(size=(steps + 1, OBS))
            act = rng.normal(size=(steps, ACT))
            rew = rng.normal(size=steps)
            g = f.create_group(f"episode_{i}")
            g.create_dataset("observations", data=obs)
            g.create_dataset("actions", data=act)
            g.create_dataset("rewards", data=rew)
            g.create_dataset(
                "terminations",
                data=np.arange(steps) == steps - 1 if term else np.zeros(steps, bool),
            )
            g.create_dataset("truncations", data=np.zeros(steps, bool))
            g.create_dataset("infos/success", data=np.arange(steps + 1) % 2 == 0)
            eps.append((obs, act, rew))
    data = load_d4rl(tmp_path)  # The Minari directory works too.
    np.testing.assert_allclose(
        data.observations, np.concatenate([o[:-1] for o, _, _ in eps]), rtol=1e-6
    )
    np.testing.assert_allclose(
        data.next_observations, np.concatenate([o[1:] for o, _, _ in eps]), rtol=1e-6
    )
    np.testing.assert_allclose(data.actions, np.concatenate([a for _, a, _ in eps]), rtol=1e-6)
    # Episode 0 terminates at its step 2; episode 1 has no flag, so its last step is
    # marked as a timeout to keep the boundary.
    np.testing.assert_array_equal(data.terminals, [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(data.timeouts, [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(data.infos["success"], [1, 0, 1, 1, 0])  # infos[:T] per episode.
    assert data.metadata["dataset_id"] == "pointmaze/umaze-v2"
    np.testing.assert_array_equal(episode_bounds(data.terminals, data.timeouts), [[0, 3], [3, 5]])


def test_missing_file():
    with pytest.raises(FileNotFoundError, match=r"nope\.hdf5"):
        load_d4rl("/nonexistent/nope.hdf5")


def test_not_hdf5(tmp_path):
    path = tmp_path / "text.hdf5"
    path.write_text("hello")
    with pytest.raises(InvalidDatasetError, match=r"text\.hdf5: not an HDF5 file"):
        load_d4rl(path)


def test_missing_key_lists_present_keys(tmp_path):
    path = tmp_path / "f.hdf5"
    _raw_d4rl_file(path, actions=None)
    with pytest.raises(InvalidDatasetError) as err:
        load_d4rl(path)
    msg = str(err.value)
    assert "f.hdf5" in msg and "missing dataset 'actions'" in msg
    assert "'observations'" in msg and "'terminals'" in msg  # Present keys are listed.


def test_mismatched_lengths_named(tmp_path):
    path = tmp_path / "f.hdf5"
    _raw_d4rl_file(path, rewards=np.zeros(N - 2, np.float32))
    with pytest.raises(InvalidDatasetError) as err:
        load_d4rl(path)
    msg = str(err.value)
    assert f"observations={N}" in msg and f"rewards={N - 2}" in msg and "f.hdf5" in msg


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_named(tmp_path, bad):
    obs = np.ones((N, OBS), np.float32)
    obs[4, 1] = bad
    path = tmp_path / "f.hdf5"
    _raw_d4rl_file(path, observations=obs)
    with pytest.raises(InvalidDatasetError, match=r"'observations' contains .* at index \(4, 1\)"):
        load_d4rl(path)


def test_dims_checked(tmp_path):
    path = tmp_path / "f.hdf5"
    _raw_d4rl_file(path)
    with pytest.raises(InvalidDatasetError, match=f"'observations' has dim {OBS}; expected 11"):
        load_d4rl(path, obs_dim=11)
    with pytest.raises(InvalidDatasetError, match=f"'actions' has dim {ACT}; expected 3"):
        load_d4rl(path, act_dim=3)


def test_empty_dataset(tmp_path):
    path = tmp_path / "f.hdf5"
    empty = {k: np.zeros((0, *v.shape[1:]), v.dtype) for k, v in _raw_d4rl_file(path).items()}
    _raw_d4rl_file(path, **empty)
    with pytest.raises(InvalidDatasetError, match="empty"):
        load_d4rl(path)


def test_non_binary_terminals(tmp_path):
    path = tmp_path / "f.hdf5"
    _raw_d4rl_file(path, terminals=np.array([0, 0.5, 0, 0, 0, 0, 0], np.float32))
    with pytest.raises(
        InvalidDatasetError, match=r"'terminals' must be bool or 0/1, found .*0\.5 at index 1"
    ):
        load_d4rl(path)


def test_missing_completion_marker_rejected(tmp_path):
    path = tmp_path / "f.hdf5"
    write_d4rl(path, _data())
    with h5py.File(path, "a") as f:
        del f.attrs[d4rl.COMPLETE_ATTR]
    with pytest.raises(InvalidDatasetError, match="incomplete rdm_jax dataset"):
        load_d4rl(path)


def test_temp_file_name_rejected(tmp_path):
    path = tmp_path / "f.hdf5"
    write_d4rl(path, _data())
    tmp = tmp_path / ".f.hdf5.tmp-123"
    os.rename(path, tmp)
    with pytest.raises(InvalidDatasetError, match="unfinished temporary file"):
        load_d4rl(tmp)


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch, exc):
    calls = []
    real = d4rl._write_array

    def failing(f, key, x):
        calls.append(key)
        if len(calls) == 3:  # Die after two datasets are on disk.
            raise exc("simulated crash")
        real(f, key, x)

    monkeypatch.setattr(d4rl, "_write_array", failing)
    with pytest.raises(exc, match="simulated crash"):
        write_d4rl(tmp_path / "f.hdf5", _data())
    assert len(calls) == 3
    assert os.listdir(tmp_path) == []  # Neither the final file nor the temp file.


def test_interrupted_overwrite_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "f.hdf5"
    old = _data(next_obs=False)
    write_d4rl(path, old)

    def failing(f, key, x):
        raise OSError("disk full")

    monkeypatch.setattr(d4rl, "_write_array", failing)
    with pytest.raises(OSError, match="disk full"):
        write_d4rl(path, _data())
    assert os.listdir(tmp_path) == ["f.hdf5"]
    _assert_same(old, load_d4rl(path))


def test_write_missing_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_d4rl(tmp_path / "no" / "f.hdf5", _data())


def test_transition_data_validates():
    d = _data()
    with pytest.raises(InvalidDatasetError, match="TransitionData: arrays have different lengths"):
        TransitionData(d.observations, d.actions[:3], d.rewards, d.terminals, d.timeouts)
    with pytest.raises(InvalidDatasetError, match=r"metadata\['x'\]"):
        TransitionData(
            d.observations, d.actions, d.rewards, d.terminals, d.timeouts, metadata={"x": [1]}
        )


def test_episode_bounds_golden():
    # Ends (inclusive) at a terminal (2), a timeout (4), and the last index (6) although
    # no flag is set there: [0,3), [3,5), [5,7).
    terminals = np.array([0, 0, 1, 0, 0, 0, 0], bool)
    timeouts = np.array([0, 0, 0, 0, 1, 0, 0], bool)
    np.testing.assert_array_equal(episode_bounds(terminals, timeouts), [[0, 3], [3, 5], [5, 7]])
    # Both flags on one step end one episode, not two.
    np.testing.assert_array_equal(episode_bounds([1, 1], [1, 0]), [[0, 1], [1, 2]])
    with pytest.raises(ValueError, match="expected the same"):
        episode_bounds(np.zeros(3), np.zeros(4))
