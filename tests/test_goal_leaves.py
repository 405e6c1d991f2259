"""scripts/goal_leaves.py: arrival and leave statistics of maze episodes."""

import importlib.util
import os

import numpy as np
import pytest

_SPEC = importlib.util.spec_from_file_location(
    "goal_leaves", os.path.join(os.path.dirname(__file__), "..", "scripts", "goal_leaves.py")
)
gl = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(gl)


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
