"""Plan jumps: zero for a kept plan, the replaced next state's distance for an update."""

import numpy as np
import pytest

from rdm_jax import rollout
from rdm_jax.analysis import plan_jumps
from rdm_jax.replan_config import Decision


def _log(plans, index, decision, action, done, alive):
    t = len(index)
    return rollout.EpisodeLog(
        obs=np.zeros((1, t, 2), np.float32),
        action=np.asarray(action, np.float32)[None],
        reward=np.zeros((1, t), np.float32),
        done=np.asarray(done, bool)[None],
        alive=np.asarray(alive, bool)[None],
        decision=np.asarray(decision, np.int32)[None],
        kl=np.full((1, t), np.nan, np.float32),
        distance=np.zeros((1, t), np.float32),
        forwards=np.zeros((1, t), np.int32),
        plan=np.asarray(plans, np.float32)[None],
        plan_index=np.asarray(index, np.int32)[None],
    )


def _episode():
    h = 4
    old = np.stack([np.arange(h, dtype=np.float32), np.zeros(h, np.float32)], -1)  # [H, 2]
    new = old + np.array([0.0, 3.0], np.float32)  # the repair moves channel 1 by 3
    plans = [old, old, new, new, new]
    index = [0, 1, 0, 1, 2]
    k, f = int(Decision.KEEP), int(Decision.FUTURE)
    decision = [int(Decision.SCRATCH), k, f, k, k]
    action = [[0.0, 0.0], [1.0, 0.0], [1.0, 4.0], [0.0, 0.0], [0.0, 0.0]]
    done = [0, 0, 0, 1, 0]
    alive = [1, 1, 1, 1, 0]
    return _log(plans, index, decision, action, done, alive)


def test_kept_plans_do_not_jump_and_an_update_jumps_by_its_change():
    j = plan_jumps.plan_jumps(_episode(), horizon=2)
    # Valid steps: t = 1, 2, 3 (t = 4 is not alive).
    np.testing.assert_array_equal(j["t"], [1, 2, 3])
    np.testing.assert_array_equal(j["decision"], [0, 1, 0])
    # t = 2: new next state new[1] = (1, 3); the old plan would have been at old[1 + 2] = (3, 0).
    np.testing.assert_allclose(j["jump"], [0.0, np.hypot(2.0, 3.0), 0.0], rtol=1e-6)
    np.testing.assert_allclose(j["action_change"], [1.0, 4.0, np.hypot(1.0, 4.0)], rtol=1e-6)
    # done at t = 3: within 2 steps of t = 2 and t = 3, not of t = 1.
    np.testing.assert_array_equal(j["ends_soon"], [False, True, True])
    table = plan_jumps.jump_table(j)
    assert set(table) == {"keep", "future"}
    assert table["future"]["steps"] == 1 and table["keep"]["jump"] == 0.0
    assert table["keep"]["share"] == pytest.approx(2 / 3)


def test_normalize_is_applied_before_the_jump():
    j = plan_jumps.plan_jumps(_episode(), normalize=lambda x: 2.0 * x, horizon=2)
    assert j["jump"][1] == pytest.approx(2.0 * np.hypot(2.0, 3.0))


def test_a_log_without_plans_is_refused_with_the_flag_to_set():
    log = _episode()._replace(plan=np.zeros((0, 5, 0, 0), np.float32))
    with pytest.raises(ValueError, match="log_plans=True"):
        plan_jumps.plan_jumps(log)


def test_tracking_by_index_averages_the_distance_per_plan_position():
    log = _episode()._replace(
        distance=np.array([[np.nan, 1.0, 2.0, 3.0, 9.0]], np.float32),
        plan_index=np.array([[0, 1, 0, 1, 2]], np.int32),
    )
    table = plan_jumps.tracking_by_index(log)
    # Step 0 has no distance (NaN), step 4 is not alive: index 0 holds t = 2, index 1 t = 1, 3.
    assert set(table) == {0, 1}
    assert table[0] == {"steps": 1, "distance": 2.0, "distance_p90": 2.0}
    assert table[1]["steps"] == 2 and table[1]["distance"] == pytest.approx(2.0)
