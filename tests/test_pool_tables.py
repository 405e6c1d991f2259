"""Pooling (`rdm_jax.analysis.pooling`, `scripts/pool_tables.py`): pieces of one table pooled by
recorded setting, not by label."""

import dataclasses
import importlib.util
import json
import math
import os
import re
import sys

import pytest
from absl import flags
from absl.testing import flagsaver

from rdm_jax import provenance, records
from rdm_jax import replan as rp
from rdm_jax.analysis import pooling

_ROOT = os.path.join(os.path.dirname(__file__), "..")
_SPEC = importlib.util.spec_from_file_location(
    "pool_tables", os.path.join(_ROOT, "scripts", "pool_tables.py")
)
pt = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(pt)

RDM = rp.ReplanConfig(method="rdm", future_threshold=0.02, scratch_threshold=0.05)
RDM_ESC = dataclasses.replace(RDM, escalate_within=4)  # the same short label as RDM
DD = rp.ReplanConfig(method="dd", scratch_interval=32, future_interval=8)


def _piece(
    path, settings, seeds, episodes, score, checkpoint="ck/maze", drop=(), step=None, push=None
):
    """Writes an evaluate-like folder: {label: config} settings, one record per episode
    (without the metrics in `drop`, as records written before those metrics existed)."""
    os.makedirs(path)
    recs = [
        {
            "setting": label,
            "method": str(cfg.method),
            "seed": s,
            "episode": e,
            **{m: score(label, s, e) for m in records.SUMMARY_METRICS if m not in drop},
            "success": None,  # a maze: JSON null for NaN
        }
        for label, cfg in settings.items()
        for s in seeds
        for e in episodes
    ]
    meta = dict(
        checkpoint=checkpoint,
        checkpoint_step=step,
        env_name="maze2d-large",
        episode_length=800,
        push=push,
        settings={k: dataclasses.asdict(v) for k, v in settings.items()},
    )
    for name, obj in (("episodes", recs), ("summary", []), ("meta", meta)):
        with open(os.path.join(path, f"{name}.json"), "w") as f:
            json.dump(obj, f)
    return str(path)


def _score(label, seed, episode):
    return 10.0 * seed + episode + (0.5 if "esc" in label else 0.0)


def test_pool_matches_one_run_and_keeps_colliding_labels_apart(tmp_path):
    a = _piece(tmp_path / "a", {"rdm-f0.02-s0.05": RDM, "dd-s32-f8": DD}, [1, 2], [0, 1], _score)
    # Another run gave its escalating RDM the same short label as a's RDM.
    b = _piece(tmp_path / "b", {"rdm-f0.02-s0.05": RDM_ESC}, [1, 2], [0, 1], lambda *_: 7.0)
    c = _piece(tmp_path / "c", {"dd-s32-f8": DD}, [3], [0, 1], _score, drop=("kl_forwards",))
    # DD with RDM's thresholds set (evaluate sets them for every method): the same DD setting.
    dd_t = dataclasses.replace(DD, future_threshold=0.01, scratch_threshold=0.02)
    d = _piece(tmp_path / "d", {"dd-s32-f8": dd_t}, [4], [0, 1], _score)
    episodes, rows = pooling.pool([a, b, c, d])
    by = {r["setting"]: r for r in rows}
    assert set(by) == {
        "rdm-f0.02-s0.05-escalate_within=0",
        "rdm-f0.02-s0.05-escalate_within=4",
        "dd-s32-f8",
    }
    dd = by["dd-s32-f8"]
    assert (dd["n_seeds"], dd["n_episodes"]) == (4, 8)  # a's seeds 1, 2, c's 3 and d's 4
    per_seed = [10.0 * s + 0.5 for s in (1, 2, 3, 4)]  # mean of episodes 0 and 1
    assert dd["normalized_score_mean"] == pytest.approx(sum(per_seed) / 4)
    assert math.isnan(dd["kl_forwards_mean"])  # c's records predate the metric
    assert by["rdm-f0.02-s0.05-escalate_within=4"]["normalized_score_mean"] == 7.0
    assert by["rdm-f0.02-s0.05-escalate_within=0"]["n_seeds"] == 2
    assert all(math.isnan(e["success"]) for e in episodes)


def test_pool_rejects_repeated_episodes_and_other_checkpoints(tmp_path):
    a = _piece(tmp_path / "a", {"dd-s32-f8": DD}, [1], [0, 1], _score)
    again = _piece(tmp_path / "again", {"dd": DD}, [1], [1], _score)
    with pytest.raises(ValueError, match=r"\('dd-s32-f8', 1, 1\) is in both"):
        pooling.pool([a, again])
    other = _piece(tmp_path / "other", {"dd-s32-f8": DD}, [2], [0], _score, checkpoint="ck/x")
    with pytest.raises(ValueError, match="ck/x"):
        pooling.pool([a, other])
    # A retrained planner at the same path: its step tells the pieces apart.
    retrained = _piece(tmp_path / "retrained", {"dd-s32-f8": DD}, [2], [0], _score, step=9)
    with pytest.raises(ValueError, match=r"'ck/maze', 9,"):
        pooling.pool([a, retrained])
    # Pieces with random pushes are another experiment (older metas have no "push" key).
    pushed = _piece(tmp_path / "pushed", {"dd-s32-f8": DD}, [2], [0], _score, push={"prob": 0.1})
    with pytest.raises(ValueError, match="pushes"):
        pooling.pool([a, pushed])
    with pytest.raises(ValueError, match="No results folders"):
        pooling.pool([])


def test_paired_difference_over_shared_episodes_with_se_over_seeds(tmp_path):
    rdm_score = {(1, 0): 5.0, (1, 1): 7.0, (2, 0): 1.0, (2, 1): 3.0, (3, 0): 9.0}
    a = _piece(
        tmp_path / "a", {"rdm": RDM}, [1, 2, 3], [0, 1], lambda _, s, e: rdm_score.get((s, e), 0)
    )
    b = _piece(tmp_path / "b", {"dd": DD}, [1, 2], [0, 1], lambda _, s, e: float(e))
    episodes, _ = pooling.pool([a, b])
    d = pooling.paired_difference(episodes, "rdm", "dd")
    # Seed 3 has no DD episode; seed 1: (5 - 0 + 7 - 1) / 2 = 5.5, seed 2: (1 + 2) / 2 = 1.5.
    assert (d["n_seeds"], d["n_episodes"]) == (2, 4)
    assert d["mean"] == pytest.approx(3.5)
    assert d["se"] == pytest.approx(2.0)  # std(ddof=1) of (5.5, 1.5) / sqrt(2)
    with pytest.raises(ValueError, match="'sdm' has settings \\[\\]"):
        pooling.paired_difference(episodes, "sdm", "dd")
    two = _piece(tmp_path / "two", {"rdm-esc": RDM_ESC}, [1], [5], _score)
    pooled = pooling.pool([a, b, two])[0]
    with pytest.raises(ValueError, match="expected exactly one"):
        pooling.paired_difference(pooled, "rdm", "dd")
    # A setting label names one of the two RDM settings.
    plain = next(r["setting"] for r in pooled if r["method"] == "rdm" and r["episode"] != 5)
    assert pooling.paired_difference(pooled, plain, "dd")["mean"] == pytest.approx(3.5)


def test_main_writes_the_pooled_table_with_its_command_in_meta(tmp_path, monkeypatch):
    a = _piece(tmp_path / "a", {"rdm": RDM}, [1, 2], [0, 1], _score)
    b = _piece(tmp_path / "b", {"dd": DD}, [1, 2], [0, 1], _score)
    out = str(tmp_path / "pooled")
    script = os.path.join(provenance.REPO_ROOT, "scripts", "pool_tables.py")
    argv = [script, f"--out={out}", "--paired=rdm:dd", a, b]
    monkeypatch.setattr(sys, "argv", argv)
    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
    with flagsaver.flagsaver(out=out, paired=["rdm:dd"], overwrite=False):
        pt.main([script, a, b])
    for name in ("summary.json", "summary.csv", "episodes.json", "sources.json", "paired.json"):
        assert os.path.isfile(os.path.join(out, name))
    with open(os.path.join(out, "meta.json")) as f:
        meta = json.load(f)
    # Paths outside the repository (tmp_path) are recorded as given.
    assert meta["argv"] == {
        "module": "scripts.pool_tables",
        "args": argv[1:],
        "cwd": provenance.repo_path(os.getcwd()),
    }
    assert set(meta["git"]) == {"sha", "dirty"}
    assert {"versions", "machine", "env"} <= set(meta)


def test_parse_pairs_and_refusing_to_overwrite(tmp_path):
    assert pooling.parse_pairs(["rdm:dd", "dd:diffuser"]) == [("rdm", "dd"), ("dd", "diffuser")]
    for bad in ("rdm", "rdm:", ":dd"):
        with pytest.raises(ValueError, match=re.escape(f"--paired entry {bad!r} is not A:B")):
            pooling.parse_pairs([bad])
    a = _piece(tmp_path / "a", {"rdm": RDM}, [1], [0], _score)
    out = str(tmp_path / "pooled")
    _, rows = pooling.write_pooled(out, [a], argv=["pool_tables.py"])
    assert [r["setting"] for r in rows] == ["rdm-f0.02-s0.05"]
    pooling.write_paired(out, [])
    assert not os.path.exists(os.path.join(out, "paired.json"))
    with pytest.raises(FileExistsError, match=r"summary\.json' exists"):
        pooling.write_pooled(out, [a])
    pooling.write_pooled(out, [a], overwrite=True)
