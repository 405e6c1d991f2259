"""`failure_prediction.separation_report` (scripts/kl_separation.py) on a hand-made run."""

import math

import numpy as np
import pytest

from rdm_jax import failure_prediction as fp
from rdm_jax import rollout
from rdm_jax.calibration import InUseKL


def _run(kl: np.ndarray, done: np.ndarray) -> InUseKL:
    """A recorded run of B episodes, T steps, one context; alive until the first done."""
    b, t = done.shape
    alive = np.cumsum(np.concatenate([np.zeros((b, 1)), done[:, :-1]], axis=1), axis=1) == 0
    z = np.zeros((b, t), np.float32)
    log = rollout.EpisodeLog(
        obs=np.zeros((b, t, 2), np.float32),
        action=np.zeros((b, t, 1), np.float32),
        reward=z,
        done=done.astype(np.float32),
        alive=alive,
        decision=z.astype(np.int32),
        kl=z,
        distance=z,
        forwards=np.ones((b, t), np.int32),
        plan=np.zeros((b, t, 0, 0), np.float32),
        plan_index=z.astype(np.int32),
    )
    age = np.tile(np.arange(1, t + 1), (b, 1))
    return InUseKL(("observed_prefix",), kl[..., None], age, age, log, probe_forwards=5)


def test_a_fall_predicted_by_the_kl_has_auc_one():
    # Episode 0 falls at step 4 (its KL rises from step 2 on); episode 1 lives all 8 steps.
    done = np.zeros((2, 8))
    done[0, 4] = 1
    nan = np.nan  # no KL after the episode ended
    kl = np.array(
        [[0.1, 0.1, 0.9, 0.8, 0.9, nan, nan, nan], [0.1, 0.2, 0.1, 0.2, 0.1, 0.2, 0.1, 0.2]]
    )
    rep = fp.separation_report(_run(kl, done), "hopper", ks=[2], age_edges=[1, 4, 9])
    rows = {(r["failure"], r["context"]): r for r in rep["separation"]}
    assert set(rows) == {("fall", "observed_prefix"), ("fall", "observed_prefix/age")}
    raw = rows["fall", "observed_prefix"]
    # Labels "a fall within steps t+1, t+2": episode 0 steps 2, 3 positive, 0, 1 negative,
    # 4 unknown (its window leaves the episode); episode 1 steps 0..5 negative, 6, 7 unknown.
    assert (raw["k"], raw["n"], raw["positives"]) == (2, 10, 2)
    assert raw["auc"] == 1.0
    assert rep["steps"] == 5 + 8
    assert rep["failure_rate"] == {"fall": pytest.approx(1 / 13)}
    assert rep["forwards"] == 2 * 8 + 5 and rep["probe_forwards"] == 5  # the log's + the probe's
    bins = rep["kl_quantiles_by_age"]["observed_prefix"][0.5]
    assert [(q["age_from"], q["age_to"], q["n"]) for q in bins] == [(1, 4, 6), (4, 9, 7)]
    assert (
        "tracking" in rep["failure_definition"] and "None" in rep["failure_definition"]["tracking"]
    )
    text = fp.format_separation(rep["separation"])
    assert text.splitlines()[0].split() == ["failure", "context", "k", "n", "pos", "AUC"]
    assert "observed_prefix/age" in text and "1.000" in text


def test_no_positive_gives_nan_auc_and_episode_failures_of_locomotion_are_falls():
    done = np.zeros((1, 6))
    rep = fp.separation_report(_run(np.full((1, 6), 0.3), done), "walker2d", [1], [1, 7])
    assert all(math.isnan(r["auc"]) and r["positives"] == 0 for r in rep["separation"])
    failures, tracking = fp.episode_failures(_run(np.zeros((1, 6)), done).log, "hopper")
    assert set(failures) == {"fall"} and tracking is None and not failures["fall"].any()
