"""Dataset cache (keys, reuse, atomicity) and dataset cards.

Cache logic is tested with a fake, instant generator in place of
`generate.generate_dataset`; one test runs the real Maze2D generator end to end.
"""

import json
import os

import numpy as np
import pytest

from rdm_jax.data import cache, card, d4rl, generate, transitions


def _hand_made(n_steps: int = 8, seed: int = 0) -> transitions.TransitionData:
    """Two episodes: steps 0-4 end in a terminal at 4, steps 5-7 in a timeout at 7."""
    rng = np.random.default_rng(seed)
    terminals = np.zeros(n_steps, bool)
    timeouts = np.zeros(n_steps, bool)
    terminals[4] = True
    timeouts[-1] = True
    return transitions.TransitionData(
        observations=rng.normal(size=(n_steps, 3)),
        actions=rng.uniform(-1, 1, size=(n_steps, 2)),
        rewards=np.arange(n_steps, dtype=np.float32),
        terminals=terminals,
        timeouts=timeouts,
        metadata={"seed": seed},
    )


class FakeGenerator:
    """Counts calls; optionally fails after reporting progress."""

    def __init__(self, fail: bool = False):
        self.calls = 0
        self.fail = fail

    def __call__(self, name, num_steps, seed, physics, progress=None, **options):
        del name, physics, options  # Unused.
        self.calls += 1
        if progress is not None:
            progress(num_steps // 2, num_steps)
        if self.fail:
            raise RuntimeError("generator crashed mid-way")
        return _hand_made(num_steps, seed)


@pytest.fixture()
def fake(monkeypatch):
    gen = FakeGenerator()
    monkeypatch.setattr(generate, "generate_dataset", gen)
    return gen


def _loadable(directory) -> list[str]:
    """Files below `directory` that load_d4rl accepts."""
    ok = []
    for root, _, files in os.walk(directory):
        for f in files:
            try:
                d4rl.load_d4rl(os.path.join(root, f))
                ok.append(f)
            except (ValueError, OSError):
                pass
    return ok


# ---------------------------------------------------------------- keys and paths


def test_cache_dir_from_env(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.ENV_VAR, str(tmp_path / "d"))
    assert cache.cache_dir() == str(tmp_path / "d")
    monkeypatch.setenv(cache.ENV_VAR, "")
    assert cache.cache_dir() == os.path.expanduser("~/.cache/rdm_jax/datasets")
    monkeypatch.delenv(cache.ENV_VAR)
    assert cache.cache_dir() == os.path.expanduser("~/.cache/rdm_jax/datasets")


def test_dataset_path_keys(tmp_path):
    path = lambda **kw: cache.dataset_path("maze2d-umaze", cache_dir=tmp_path, **kw)
    base = path(num_steps=100, seed=0)
    assert base.startswith(str(tmp_path / "maze2d-umaze" / "maze2d-umaze-n100-s0-mjx-"))
    assert base.endswith(".hdf5")
    # Defaults spelled out give the same key; chunking is not part of it.
    assert path(num_steps=100, seed=0, physics="mjx", action_noise=0.5) == base
    assert path(num_steps=100, seed=0, max_segment_steps=300, chunk_size=7) == base
    assert path() == path(num_steps=1_000_000)
    for other in (
        path(num_steps=101),
        path(num_steps=100, seed=1),
        path(num_steps=100, physics="native"),
        path(num_steps=100, action_noise=0.1),
    ):
        assert other != base
    req = cache.request("maze2d-umaze", 100)
    assert req["rdm_jax_version"] and req["generator_version"] >= 1
    with pytest.raises(ValueError, match="Unknown dataset"):
        cache.dataset_path("maze3d", 10)
    with pytest.raises(ValueError, match="unknown options"):
        cache.dataset_path("maze2d-umaze", 10, noise_scale=1.0)
    with pytest.raises(FileNotFoundError, match="train_behavior"):
        cache.dataset_path("hopper-medium", 10, policy_dir=str(tmp_path))


# ---------------------------------------------------------------- reuse and atomicity


def test_second_call_reuses_the_file(fake, tmp_path):
    first = cache.get_or_create("maze2d-umaze", 8, seed=3, cache_dir=tmp_path)
    assert first.created and fake.calls == 1
    mtime = os.stat(first.path).st_mtime_ns
    second = cache.get_or_create("maze2d-umaze", 8, seed=3, cache_dir=tmp_path)
    assert not second.created and fake.calls == 1 and second.path == first.path
    assert os.stat(first.path).st_mtime_ns == mtime
    np.testing.assert_array_equal(second.data.observations, first.data.observations)
    assert second.data.metadata["request_hash"] == cache.request_hash(
        cache.request("maze2d-umaze", 8, seed=3)
    )
    # Another request is another file; overwrite regenerates.
    assert cache.get_or_create("maze2d-umaze", 8, seed=4, cache_dir=tmp_path).created
    assert cache.get_or_create("maze2d-umaze", 8, seed=3, cache_dir=tmp_path, overwrite=True)[2]
    assert fake.calls == 3


def test_failed_generation_leaves_nothing(monkeypatch, tmp_path):
    gen = FakeGenerator(fail=True)
    monkeypatch.setattr(generate, "generate_dataset", gen)
    seen = []
    with pytest.raises(RuntimeError, match="mid-way"):
        cache.get_or_create(
            "maze2d-umaze", 8, cache_dir=tmp_path, progress=lambda *a: seen.append(a)
        )
    assert seen == [(4, 8)]
    assert _loadable(tmp_path) == []
    path = cache.dataset_path("maze2d-umaze", 8, cache_dir=tmp_path)
    assert not os.path.exists(path) and not os.path.exists(card.card_path(path))


def test_interrupted_write_leaves_nothing_loadable_then_recovers(fake, monkeypatch, tmp_path):
    real_write = d4rl._write_array
    written = []

    def failing_write(f, key, x):
        if written:  # The second dataset of the file fails.
            raise OSError("disk full")
        written.append(key)
        real_write(f, key, x)

    monkeypatch.setattr(d4rl, "_write_array", failing_write)
    with pytest.raises(OSError, match="disk full"):
        cache.get_or_create("maze2d-umaze", 8, cache_dir=tmp_path)
    assert _loadable(tmp_path) == []
    assert [f for _, _, fs in os.walk(tmp_path) for f in fs] == []  # temp file removed too
    monkeypatch.setattr(d4rl, "_write_array", real_write)
    again = cache.get_or_create("maze2d-umaze", 8, cache_dir=tmp_path)
    assert again.created and d4rl.load_d4rl(again.path).num_transitions == 8


def test_invalid_or_foreign_file_is_regenerated(fake, tmp_path):
    path = cache.dataset_path("maze2d-umaze", 8, cache_dir=tmp_path)
    os.makedirs(os.path.dirname(path))
    with open(path, "wb") as f:
        f.write(b"not hdf5")
    assert cache.get_or_create("maze2d-umaze", 8, cache_dir=tmp_path).created
    # A valid file made for another request (other seed) copied onto the path.
    other = cache.get_or_create("maze2d-umaze", 8, seed=9, cache_dir=tmp_path)
    os.replace(other.path, path)
    again = cache.get_or_create("maze2d-umaze", 8, cache_dir=tmp_path)
    assert again.created and fake.calls == 3


def test_explicit_out_path_and_card_rewritten_on_reuse(fake, tmp_path):
    out = tmp_path / "mine.hdf5"
    res = cache.get_or_create("maze2d-medium", 8, cache_dir=tmp_path / "c", out=out)
    assert res.path == str(out) and res.created
    with open(card.card_path(out)) as f:
        stored = json.load(f)
    assert stored.pop("file") == card.file_fields(out)  # name, size and SHA-256 of the file
    assert stored == json.loads(json.dumps(card.dataset_card(res.data, "maze2d-medium")))
    os.remove(card.card_path(out))
    assert not cache.get_or_create("maze2d-medium", 8, out=out).created
    assert os.path.isfile(card.card_path(out))


# ---------------------------------------------------------------- cards


def test_card_fields_hand_made():
    data = _hand_made()
    c = card.dataset_card(data, "hopper-medium")
    assert c["transitions"] == 8 and c["episodes"] == 2
    assert c["terminals"] == 1 and c["timeouts"] == 1
    # Rewards are 0..7: episode returns 0+1+2+3+4 = 10 and 5+6+7 = 18, lengths 5 and 3.
    assert c["episode_return"] == {"mean": 14.0, "std": 4.0, "min": 10.0, "max": 18.0}
    assert c["episode_length"] == {"mean": 4.0, "std": 1.0, "min": 3.0, "max": 5.0}
    # Hopper references (D4RL): random -20.272305, expert 3234.3.
    scale = 100.0 / (3234.3 + 20.272305)
    want = [(10 + 20.272305) * scale, (18 + 20.272305) * scale]
    assert c["normalized_score"]["mean"] == pytest.approx(np.mean(want))
    assert c["normalized_score"]["std"] == pytest.approx(np.std(want))
    np.testing.assert_allclose(c["obs_min"], data.observations.min(0), rtol=1e-6)
    np.testing.assert_allclose(c["act_max"], data.actions.max(0), rtol=1e-6)
    assert len(c["obs_max"]) == 3 and len(c["act_min"]) == 2
    assert c["metadata"] == {"seed": 0}
    text = card.format_card(c)
    assert "episodes     2" in text and "14.00 ± 4.00" in text


def test_maze_card_has_no_normalized_score():
    c = card.dataset_card(_hand_made(), "maze2d-umaze")
    assert c["normalized_score"] is None and "segments" in c["normalized_score_note"]
    assert "n/a" in card.format_card(c)


@pytest.mark.slow
def test_real_maze_generation_through_the_cache(tmp_path):
    res = cache.get_or_create("maze2d-umaze", 400, cache_dir=tmp_path, chunk_size=200)
    assert res.created and res.data.timeouts.sum() >= 2
    loaded = d4rl.load_d4rl(res.path)
    np.testing.assert_array_equal(loaded.observations, res.data.observations)
    assert loaded.metadata["physics"] == "mjx" and loaded.metadata["steps"] == 400
    assert not cache.get_or_create("maze2d-umaze", 400, cache_dir=tmp_path).created
