"""`analysis.goal_leaves` (scripts/goal_leaves.py): arrival and leave statistics of mazes."""

import os

import numpy as np
import pytest

from rdm_jax import results_io, rollout
from rdm_jax.analysis import goal_leaves as gl


def test_arrivals_and_leaves_are_counted_from_rewards():
    reward = np.array(
        [
            [0, 0, 1, 1, 1, 1, 1, 1],  # arrives at 2, stays
            [0, 1, 1, 0, 0, 0, 1, 1],  # arrives at 1, leaves at 3 for 3 steps
            [0, 0, 0, 1, 0, 1, 0, 0],  # arrives at 3, leaves at 4 (1 step) and at 6 (to the end)
            [0, 0, 0, 0, 0, 0, 0, 0],  # never arrives
        ],
        float,
    )
    obs = np.zeros((*reward.shape, 4))
    obs[0, 2, 2:] = (3.0, 4.0)  # speed 5 at episode 0's arrival
    s = gl.goal_stats(reward, obs)
    assert s["episodes"] == 4 and s["reached"] == 0.75
    assert s["first_arrival_mean"] == pytest.approx(2.0) and s["first_arrival_median"] == 2.0
    assert s["arrival_speed_mean"] == pytest.approx(5.0 / 3.0)
    assert (s["episodes_leaving"], s["leaves"]) == (2, 3)
    assert s["steps_off_per_leave"] == pytest.approx((3 + 1 + 2) / 3)
    assert s["leave_after_arrival_median"] == 2.0  # 2, 1 and 3 steps after arriving
    none = gl.goal_stats(np.zeros((2, 5)), np.zeros((2, 5, 4)))
    assert none["reached"] == 0.0 and none["first_arrival_mean"] is None
    assert none["leaves"] == 0 and none["steps_off_per_leave"] is None
    with pytest.raises(ValueError, match=r"reward \(2, 5\) and obs \(2, 4, 4\)"):
        gl.goal_stats(np.zeros((2, 5)), np.zeros((2, 4, 4)))


def test_folder_stats_read_each_settings_log(tmp_path):
    e, t = 2, 6
    reward = np.array([[0, 1, 1, 0, 1, 1], [0, 0, 0, 0, 0, 0]], np.float32)  # one leave
    z = np.zeros((e, t), np.float32)
    log = rollout.EpisodeLog(
        obs=np.zeros((e, t, 4), np.float32),
        action=np.zeros((e, t, 2), np.float32),
        reward=reward,
        done=z,
        alive=np.ones((e, t), bool),
        decision=z.astype(np.int32),
        kl=z,
        distance=z,
        forwards=z.astype(np.int32),
        plan=np.zeros((e, t, 0, 0), np.float32),
        plan_index=z.astype(np.int32),
    )
    os.makedirs(tmp_path / "run" / "logs")
    for setting in ("rdm", "dd"):
        results_io.save_log(
            str(tmp_path / "run" / "logs" / f"{setting}.npz"), log, np.zeros((e, 2))
        )
    stats = gl.folder_goal_stats(str(tmp_path / "run"))
    folder = os.path.normpath(str(tmp_path / "run"))
    assert list(stats) == [f"{folder}:dd", f"{folder}:rdm"]  # file-name order
    s = stats[f"{folder}:rdm"]
    assert (s["reached"], s["leaves"], s["steps_off_per_leave"]) == (0.5, 1, 1.0)
    line = gl.format_goal_stats("x:rdm", s)
    assert line.startswith("x:rdm: reached 0.50, first arrival 1.0") and "1 of 2 episodes" in line
    with pytest.raises(FileNotFoundError, match="No logs"):
        gl.folder_goal_stats(str(tmp_path))
