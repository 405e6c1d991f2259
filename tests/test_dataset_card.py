"""A dataset file that differs from its card is refused by name before HDF5 opens it."""

import json
import os
import re
import shutil

import h5py
import numpy as np
import pytest

from experiments import train as train_script
from experiments.configs import tiny
from rdm_jax import integrity
from rdm_jax.data import card, d4rl, transitions

STEPS = 3000  # ~150 kB: well above the 30 kB a truncated copy keeps


def _data() -> transitions.TransitionData:
    rng = np.random.default_rng(0)
    done = np.zeros(STEPS, bool)
    done[299::300] = True
    return transitions.TransitionData(
        observations=rng.uniform(0.5, 3.5, size=(STEPS, 4)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(STEPS, 2)).astype(np.float32),
        rewards=rng.uniform(size=STEPS).astype(np.float32),
        terminals=np.zeros(STEPS, bool),
        timeouts=done,
        infos={"goal": rng.uniform(size=(STEPS, 2)).astype(np.float32)},
        metadata={"env": "maze2d-umaze"},
    )


@pytest.fixture
def carded(tmp_path):
    """A dataset file with its card beside it: (path, card dict)."""
    path = str(tmp_path / "maze2d-umaze-3k.hdf5")
    d4rl.write_d4rl(path, _data())
    card.write_card(path, card.dataset_card(_data(), "maze2d-umaze"))
    with open(card.card_path(path)) as f:
        return path, json.load(f)


def _cut(path: str, keep: int = 30_000) -> None:
    with open(path, "r+b") as f:
        f.truncate(keep)


@pytest.fixture
def no_hdf5(monkeypatch):
    """Makes any use of h5py fail the test: the refusal must come before HDF5 opens the file."""

    def opened(*args, **kwargs):
        raise AssertionError("h5py opened the file before the card check refused it")

    monkeypatch.setattr(h5py, "File", opened)
    monkeypatch.setattr(h5py, "is_hdf5", opened)


def test_card_records_the_file_and_an_intact_file_loads(carded):
    path, c = carded
    assert c["file"] == {
        "name": os.path.basename(path),
        "size": os.path.getsize(path),
        "sha256": integrity.sha256_file(path),
    }
    assert d4rl.check_against_card(path) == card.card_path(path)
    assert d4rl.load_d4rl(path).num_transitions == STEPS


def test_truncated_file_is_refused_by_name_before_hdf5(carded, no_hdf5):
    path, c = carded
    _cut(path)
    with pytest.raises(d4rl.DatasetMismatchError) as e:
        d4rl.load_d4rl(path)
    msg = str(e.value)
    assert msg.startswith(f"{path} has 30000 bytes, but its card {card.card_path(path)}")
    assert f"records {c['file']['size']} bytes (SHA-256 {c['file']['sha256']})" in msg
    assert isinstance(e.value, transitions.InvalidDatasetError)  # the cache regenerates such files


def test_same_size_other_bytes_is_refused_naming_both_digests(carded, no_hdf5):
    path, c = carded
    with open(path, "r+b") as f:
        f.seek(os.path.getsize(path) // 2)
        b = f.read(1)
        f.seek(-1, os.SEEK_CUR)
        f.write(bytes([b[0] ^ 0x01]))
    with pytest.raises(d4rl.DatasetMismatchError) as e:
        d4rl.load_d4rl(path)
    got = integrity.sha256_file(path)
    assert f"{path} has SHA-256 {got}, but its card" in str(e.value)
    assert c["file"]["sha256"] in str(e.value)


def test_train_refuses_a_truncated_dataset_with_our_error(carded, tmp_path):
    path, c = carded
    _cut(path)
    config = tiny.get_config()
    config.dataset = path
    with pytest.raises(d4rl.DatasetMismatchError, match=re.escape(path)) as e:
        train_script.train(config, str(tmp_path / "wd"), tensorboard=False)
    assert str(c["file"]["size"]) in str(e.value) and "30000 bytes" in str(e.value)
    assert not os.path.exists(tmp_path / "wd")  # refused before any work


def test_without_a_card_hdf5_errors_are_ours_naming_the_file(carded):
    path, _ = carded
    os.remove(card.card_path(path))
    _cut(path)
    with pytest.raises(transitions.InvalidDatasetError, match="HDF5 cannot read it") as e:
        d4rl.load_d4rl(path)
    assert str(e.value).startswith(f"{path}: ")
    assert not isinstance(e.value, d4rl.DatasetMismatchError)


def test_card_under_results_datasets_is_found_by_stem(carded, tmp_path):
    path, _ = carded
    shared = tmp_path / "results-datasets"
    shared.mkdir()
    stem = os.path.splitext(os.path.basename(path))[0]
    shutil.move(card.card_path(path), shared / f"{stem}.card.json")
    assert d4rl.find_card(path) is None  # no such stem in the repository's results/datasets
    assert d4rl.find_card(path, str(shared)) == str(shared / f"{stem}.card.json")
    _cut(path)
    with pytest.raises(d4rl.DatasetMismatchError, match=f"its card {shared}"):
        d4rl.check_against_card(path, str(shared))


def test_card_without_file_fields_checks_nothing(carded):
    path, c = carded
    del c["file"]  # a card written before cards recorded the file
    integrity.write_atomic(card.card_path(path), json.dumps(c))
    assert d4rl.check_against_card(path) is None
    assert d4rl.load_d4rl(path).num_transitions == STEPS


def test_unreadable_card_is_named(carded):
    path, _ = carded
    integrity.write_atomic(card.card_path(path), "{not json")
    with pytest.raises(d4rl.DatasetMismatchError, match="is not a readable JSON object"):
        d4rl.load_d4rl(path)
