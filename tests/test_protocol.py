"""The calibrate-then-evaluate protocol (`rdm_jax.protocol`) on the toy oracle planner."""

import dataclasses

import jax
import numpy as np
import pytest
import toys

from rdm_jax import calibration, evaluation, protocol
from rdm_jax.enums import CalibrationSource

LOADED, MODEL, ENV, BASE = toys.EVAL_LOADED, toys.EVAL_MODEL, toys.EVAL_ENV, toys.BASE_CONFIG
FRESH = protocol.CalibrationPlan(seed=11, states=6, future_quantile=0.5, scratch_margin=2.0)


def test_fresh_calibration_is_the_kl_of_plans_from_the_seeds_starts():
    cal = protocol.calibrate(LOADED, ENV, BASE, FRESH, eval_seeds=(3, 4), model=MODEL)
    # The protocol's keys: starts and plans from split(PRNGKey(seed)).
    start_key, plan_key = jax.random.split(jax.random.PRNGKey(11))
    obs, goals = calibration.calibration_starts(ENV, start_key, 6)
    want = calibration.calibrate_thresholds(
        LOADED, BASE, obs, plan_key, goals, future_quantile=0.5, scratch_margin=2.0, model=MODEL
    )
    np.testing.assert_array_equal(cal.kl, want.kl)
    assert cal.kl.shape == (6,) and cal.source == CalibrationSource.FRESH
    assert (cal.future_threshold, cal.scratch_threshold) == (
        want.future_threshold,
        want.scratch_threshold,
    )


def test_in_use_calibration_runs_open_loop_diffuser_episodes_of_the_seed():
    plan = dataclasses.replace(FRESH, source=CalibrationSource.IN_USE, episodes=2, interval=0)
    cal = protocol.calibrate(LOADED, ENV, BASE, plan, eval_seeds=(3,), model=MODEL)
    assert cal.source == CalibrationSource.IN_USE
    keys, _ = evaluation.episode_keys((11,), 2)
    episodes = dataclasses.replace(BASE, method="diffuser", scratch_interval=0)
    rec = calibration.record_in_use_kl(
        LOADED, episodes, ENV, keys, contexts=(BASE.kl_context,), model=MODEL
    )
    kl = rec.kl[..., 0][np.isfinite(rec.kl[..., 0])]  # [B, T, 1]: the steps with a plan
    np.testing.assert_array_equal(np.sort(cal.kl), np.sort(kl))
    assert 0 < cal.kl.size <= 2 * toys.EVAL_T
    want = calibration.in_use_thresholds(rec, BASE.kl_context, 0.5, 0.99, 2.0)
    assert (cal.future_threshold, cal.scratch_threshold) == want


def test_calibration_refuses_a_seed_that_is_an_evaluation_seed():
    with pytest.raises(ValueError, match="also an evaluation seed"):
        protocol.calibrate(LOADED, ENV, BASE, FRESH, eval_seeds=(11,), model=MODEL)


def test_with_thresholds_sets_them_where_the_likelihood_is_used():
    dd = dataclasses.replace(BASE, method="dd", scratch_interval=4, future_interval=2)
    cal = calibration.Calibration(0.25, 0.75, np.zeros(3), forwards=40)
    rdm_out, dd_out = protocol.with_thresholds([BASE, dd], cal)
    assert (rdm_out.future_threshold, rdm_out.scratch_threshold) == (0.25, 0.75)
    assert dd_out == dd
    assert protocol.with_thresholds([BASE, dd], None) == [BASE, dd]
    labels = {"rdm": rdm_out, "dd": dd_out}
    assert protocol.calibration_forwards(labels, cal) == {"rdm": 40, "dd": 0}
    assert protocol.calibration_forwards(labels, None) == {"rdm": 0, "dd": 0}


def test_calibration_meta_records_the_fields_of_its_source():
    cal = calibration.Calibration(0.25, 0.75, np.array([0.5, 1.0]), forwards=8)
    meta = protocol.calibration_meta(FRESH, cal)
    assert (meta["source"], meta["seed"], meta["states"]) == ("fresh", 11, 6)
    assert meta["episodes"] is None and meta["interval"] is None and meta["kl"] == [0.5, 1.0]
    in_use = cal._replace(source=CalibrationSource.IN_USE)
    meta = protocol.calibration_meta(dataclasses.replace(FRESH, episodes=3), in_use)
    assert (meta["states"], meta["episodes"], meta["interval"]) == (None, 3, 0)
    assert protocol.calibration_meta(FRESH, None) is None


def test_a_plan_needs_a_calibration_source():
    with pytest.raises(ValueError, match=r"source='fresh'; expected a CalibrationSource"):
        protocol.CalibrationPlan(source="fresh")
