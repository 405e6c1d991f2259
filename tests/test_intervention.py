"""`analysis.intervention` and `intervention_files`: the pure pieces of a pushed episode, on
hand-made logs."""

import math
import types

import numpy as np
import pytest

from experiments.configs import locomotion as locomotion_config
from rdm_jax import replan as rp
from rdm_jax import rollout
from rdm_jax.analysis import intervention as iv
from rdm_jax.analysis import intervention_files as files
from rdm_jax.envs import locomotion
from rdm_jax.replan import Decision

T = 8


def _log(**fields) -> rollout.EpisodeLog:
    """One episode's numpy log [T, ...] (obs_dim 4, act_dim 2), zeros unless given."""
    z = np.zeros(T, np.float32)
    base = dict(
        obs=np.zeros((T, 4), np.float32),
        action=np.zeros((T, 2), np.float32),
        reward=z,
        done=z,
        alive=np.ones(T, bool),
        decision=np.zeros(T, np.int32),
        kl=np.full(T, np.nan, np.float32),
        distance=z,
        forwards=np.zeros(T, np.int32),
        plan=np.zeros((T, 0, 0), np.float32),
        plan_index=np.zeros(T, np.int32),
    )
    return rollout.EpisodeLog(**{**base, **fields})


def test_push_payload():
    assert iv.push_payload([1.5], 3) == (1.5, 0.0, 0.0)
    assert iv.push_payload([1, 2, 3], 3) == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError, match=r"push has 2 values .* nv=3"):
        iv.push_payload([1.0, 2.0], 3)


def test_payload_text_names_a_single_entry_or_lists_all():
    assert files.payload_text((0.0, -1.5, 0.0)) == "-1.5 at qvel[1]"
    assert files.payload_text((1.0, 2.0)) == "[1, 2]"
    assert files.payload_text((0.0, 0.0)) == "[0, 0]"  # --push=0: no entry is non-zero


def test_root_x_integrates_the_forward_reward():
    # r_t = Δx/dt + 1 − 1e−3 ‖a‖²: with a = (1, 1) the control cost is 2e−3, so a reward of
    # 1 − 2e−3 + 0.5 is Δx = 0.5 dt.
    dt = 0.008
    action = np.ones((T, 2), np.float32)
    cost = locomotion._CTRL_COST_WEIGHT * 2.0
    reward = np.full(T, locomotion._HEALTHY_REWARD - cost + 0.5)
    x = files.root_x(_log(reward=reward, action=action), dt, x0=0.1)
    np.testing.assert_allclose(x, 0.1 + 0.5 * dt * np.arange(T), rtol=1e-5)


def test_around_push_counts_decisions_and_kl_on_each_side():
    decision = np.full(T, int(Decision.KEEP), np.int32)
    decision[[1, 5]] = int(Decision.SCRATCH)
    decision[6] = int(Decision.FUTURE)
    kl = np.array([np.nan, 1, 2, 3, 10, 20, np.nan, 30], np.float32)
    alive = np.ones(T, bool)
    alive[7] = False  # the episode ended after step 6
    probe = np.arange(T, dtype=np.float64)
    out = iv.around_push(_log(decision=decision, kl=kl, alive=alive), probe, push_step=4, window=3)
    before, after = out["before"], out["after"]  # steps [1, 4) and [4, 7)
    assert out["window"] == 3 and (before["steps"], after["steps"]) == (3, 3)
    assert (before["keep"], before["scratch"], before["future"]) == (2, 1, 0)
    assert (after["keep"], after["scratch"], after["future"], after["past"]) == (1, 1, 1, 0)
    assert before["kl"] == {"n": 3, "mean": 2.0, "max": 3.0}
    assert after["kl"] == {"n": 2, "mean": 15.0, "max": 20.0}  # step 6 NaN, step 7 not alive
    assert after["kl_probe"] == {"n": 3, "mean": 5.0, "max": 6.0}
    empty = iv.around_push(_log(), probe, push_step=0, window=3)["before"]
    assert empty["steps"] == 0 and math.isnan(empty["kl"]["mean"])


def test_push_record_reads_the_observed_velocity_around_the_push():
    obs = np.arange(T * 4, dtype=np.float32).reshape(T, 4)
    alive = np.ones(T, bool)
    alive[5:] = False
    rec = iv.push_record(_log(obs=obs, alive=alive), 5, (0.5, 0.0), obs_dim=4)
    assert rec["payload"] == [0.5, 0.0] and rec["observed_at"] == 5
    assert rec["fired"] and not rec["seen_by_planner"]  # the episode ended at step 4
    assert rec["obs_qvel_before"] == [18.0, 19.0] and rec["obs_qvel_at"] == [22.0, 23.0]


def test_per_step_lists_name_the_decisions():
    decision = np.array([2, 0, 0, 1, 0, 3, 0, 0], np.int32)
    lists = iv.per_step_lists(_log(decision=decision), np.zeros(T))
    assert lists["decision"][:6] == [iv.DECISION_NAMES[int(d)] for d in decision[:6]]
    assert set(iv.DECISION_NAMES.values()) == {"keep", "future", "scratch", "past"}
    assert all(len(v) == T for v in lists.values())


def test_episode_config_and_default_out():
    opts = iv.EpisodeOptions(epsilon=0.1, episode_length=50, calibration_interval=4)
    c = iv.episode_config(locomotion_config.get_config(), "walker2d", opts)
    assert (c.env_name, c.eval.epsilon, c.eval.episode_length) == ("walker2d", 0.1, 50)
    assert c.eval.calibration_interval == 4 and c.eval.env_name == ""
    meta = {"extra": {"dataset_metadata": {"dataset": "hopper-medium"}}}
    assert iv.default_out(meta, "hopper", "rdm").endswith("results/hopper-medium/intervention/rdm")
    assert iv.default_out({}, "hopper", "dd").endswith("results/hopper/intervention/dd")


def test_episode_json_records_paths_and_totals():
    log = _log(forwards=np.ones(T, np.int32))
    rec = types.SimpleNamespace(probe_forwards=7)
    record = {"setting": "rdm", "seed": 1, "episode": 0, "return": 3.0, "length": T}
    ep = iv.PushedEpisode(rec, log, np.zeros(T), record, {"step": 4}, {"window": 3})
    opts = iv.EpisodeOptions(video=False)
    setting = rp.ReplanConfig(method="rdm", future_threshold=0.1, scratch_threshold=0.2)
    out = files.episode_json(
        ep,
        env_name="hopper",
        checkpoint_step=9,
        setting=setting,
        rdm=setting,
        opts=opts,
        out="/elsewhere/run",
        cal_meta=None,
        calibration_forwards=11,
        argv=["intervention_episode.py"],
        timing_s={"total": 1.0},
    )
    assert out["checkpoint"] == "rdm_jax/checkpoints/hopper-medium-expert"  # repo-relative
    assert out["flags"]["out"] == "/elsewhere/run"  # outside the repository: as given
    assert out["totals"] == {
        "return": 3.0,
        "length": T,
        "kl_probe_forwards": 7,
        "calibration_forwards": 11,
    }
    assert sorted(out["files"]) == ["episode.json", "kl_curve.png"]  # no GIF without video
    assert out["thresholds"] == {"future": 0.1, "scratch": 0.2, "used_by_method": True}
