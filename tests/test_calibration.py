"""In-use likelihood records, thresholds from them, failure labels and ROC AUC (toy env).

The planner is the oracle of toys.py, which knows one trajectory x* in absolute plan
positions: a plan that follows x* from position 0 has KL 0, and the same plan shifted
(the "remaining" context re-anchors the plan at the current state) does not.
"""

import math

import jax
import numpy as np
import pytest
import toys

from rdm_jax import calibration, evaluation, failure_prediction, rollout
from rdm_jax import checkpoint as ckpt
from rdm_jax import replan as rp
from rdm_jax.envs import mazes
from rdm_jax.envs.wrappers import InterventionWrapper

T = 9
SHIFTED = InterventionWrapper(toys.POINT, random=(0.3, "shift", 0.2))


MODEL = toys.oracle_model()
LOADED = ckpt.Checkpoint(MODEL.config, toys.P, toys.IDENTITY, {"step": 0})


def _record(method, env, n=3, **kw):
    cfg = toys.make(method, **kw).spec.config
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    eval_env = evaluation.EvalEnv(env, "point", T, None)
    rec = calibration.record_in_use_kl(LOADED, cfg, eval_env, keys, log_plans=True, model=MODEL)
    return rec, cfg, keys


def test_open_loop_records_every_age_and_both_contexts():
    # Open loop on the exact env: one scratch plan at t = 0, followed exactly, exhausted at
    # t = H - 1 = 7, a new scratch plan there. Ages are steps since the last plan.
    rec, _, _ = _record("diffuser", toys.POINT, n=1, scratch_interval=0)
    np.testing.assert_array_equal(rec.age[0], [0, 1, 2, 3, 4, 5, 6, 7, 1])
    np.testing.assert_array_equal(rec.log.decision[0, [0, 7]], rp.Decision.SCRATCH)
    prefix, remaining = rec.context_kl("observed_prefix"), rec.context_kl("remaining")
    checked = [1, 2, 3, 4, 5, 6, 8]  # no KL before the first plan or on an exhausted plan
    assert np.isnan(prefix[0, [0, 7]]).all() and np.isnan(remaining[0, [0, 7]]).all()
    assert np.all(prefix[0, checked] < 1e-6)  # x* followed exactly, in place
    assert np.all(remaining[0, checked] > 1e-2)  # x* shifted is not x*
    # The probe's checks: one per checked step and context, |I| forwards each.
    assert rec.probe_forwards == 2 * len(checked) * len(toys.KL_STEPS)
    assert rec.forwards == int(rec.log.forwards.sum()) + rec.probe_forwards


def test_probe_records_the_planners_own_kl_and_leaves_the_episode_unchanged():
    rec, _, keys = _record("rdm", SHIFTED)
    planner = toys.make("rdm")
    plain = jax.tree.map(np.asarray, rollout.make_runner(SHIFTED, planner, T)(toys.P, keys))
    for field in ("obs", "action", "decision", "forwards", "kl"):
        np.testing.assert_array_equal(getattr(rec.log, field), getattr(plain, field))
    own = plain.kl  # the planner's L_t (observed_prefix): the same key, the same plan
    ok = np.isfinite(own)
    assert ok.sum() > 10 and len(set(plain.decision[ok].tolist())) > 1
    np.testing.assert_allclose(rec.context_kl("observed_prefix")[ok], own[ok], rtol=1e-6)


def test_in_use_thresholds_and_quantiles_by_age():
    kl = np.full((1, 6, 1), np.nan)
    kl[0, 1:, 0] = [1.0, 2.0, 3.0, 4.0, 5.0]
    age = np.array([[0, 1, 2, 3, 1, 2]])
    rec = calibration.InUseKL(("remaining",), kl, age, age, None, 0)
    # Quantiles of [1, 2, 3, 4, 5] (linear): q0.5 = 3, q0.75 = 4.
    assert calibration.in_use_thresholds(rec, "remaining", 0.5, 0.75) == (3.0, 4.0)
    rows = calibration.quantiles_by_age(rec, "remaining", 0.5, [1, 2, 4])
    # age 1: KL {1, 4} -> median 2.5; ages 2-3: KL {2, 3, 5} -> median 3.
    assert [(r["n"], r["quantile"]) for r in rows] == [(2, 2.5), (3, 3.0)]
    # Divided by the median of the age bin: age 1 -> 1/2.5, 4/2.5; ages 2-3 -> 2/3, 1, 5/3.
    norm = calibration.with_age_normalized(rec, [1, 2, 4]).context_kl("remaining/age")
    np.testing.assert_allclose(norm[0, 1:], [0.4, 2 / 3, 1.0, 1.6, 5 / 3])
    assert np.isnan(norm[0, 0])
    with pytest.raises(ValueError, match="'observed_prefix' was not recorded"):
        rec.context_kl("observed_prefix")
    with pytest.raises(ValueError, match="strictly increasing"):
        calibration.quantiles_by_age(rec, "remaining", 0.5, [2, 2])


def test_failure_within_next_k_steps():
    fail = np.array([[0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 1, 0]], bool)
    alive = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 0]], bool)
    label, known = failure_prediction.failure_within(fail, alive, 2)
    # Row 0: steps 0, 1 see the failure at 2 within 2 steps; steps 4, 5 have a window that
    # leaves the 6-step episode. Row 1 (5 steps): steps 2, 3 see step 4; 3 and 4 are cut.
    np.testing.assert_array_equal(label, [[1, 1, 0, 0, 0, 0], [0, 0, 1, 1, 0, 0]])
    np.testing.assert_array_equal(known, [[1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 0, 0]])
    with pytest.raises(ValueError, match="k=0"):
        failure_prediction.failure_within(fail, alive, 0)


def test_roc_auc_golden():
    # Positives score 0.35, 0.8; negatives 0.1, 0.4: of the 4 pairs, 3 are ordered right.
    assert failure_prediction.roc_auc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == 0.75
    assert failure_prediction.roc_auc([1.0, 1.0], [1, 0]) == 0.5  # a tie counts one half
    assert failure_prediction.roc_auc([3.0, 2.0, 1.0], [1, 0, 0]) == 1.0
    assert math.isnan(failure_prediction.roc_auc([1.0, 2.0], [1, 1]))
    with pytest.raises(ValueError, match="finite"):
        failure_prediction.roc_auc([np.nan, 1.0], [1, 0])


def test_wall_distance_in_the_umaze():
    maze = mazes.get_maze("umaze")
    # Cell (1, 1) spans [0.3, 1.3]^2 with walls on three sides: its centre is 0.5 from them.
    d = mazes.wall_distance(maze, [[0.8, 0.8], [0.4, 0.8], [0.0, 0.8], [0.8, 1.8]])
    np.testing.assert_allclose(d, [0.5, 0.1, 0.0, 0.5], atol=1e-6)


def test_calibrate_in_use_counts_its_forwards():
    # One open-loop episode on the exact env (H = 8, T = 9): scratch plans at t = 0 and 7
    # (N = 10 each), likelihood checks at t = 1..6 and 8 (|I| = 3 each): 20 + 21 forwards.
    base = toys.make("rdm").spec.config
    eval_env = evaluation.EvalEnv(toys.POINT, "point", T, None)
    keys = jax.random.split(jax.random.PRNGKey(2), 1)
    cal = calibration.calibrate_in_use(
        LOADED, base, eval_env, keys, future_quantile=0.5, scratch_quantile=1.0, model=MODEL
    )
    assert cal.source == "in_use" and cal.kl.shape == (7,)
    assert cal.forwards == 2 * toys.N + 7 * len(toys.KL_STEPS)
    assert np.all(cal.kl < 1e-6)  # x* followed exactly: a healthy plan at every age
    assert cal.future_threshold == pytest.approx(float(np.median(cal.kl)))
    assert cal.scratch_threshold == pytest.approx(float(cal.kl.max()))


def test_maze_failures_wall_contact_and_tracking_error():
    # Step 0 at a cell centre (0.5 from the walls), step 1 at 0.1 from a wall (within the
    # particle radius 0.1 + margin 0.02), step 2 inside a wall, step 3 not taken.
    obs = np.array([[[0.8, 0.8, 0, 0], [0.4, 0.8, 0, 0], [0.0, 0.8, 0, 0], [0.4, 0.8, 0, 0]]])
    dist = np.array([[np.nan, 0.1, 0.3, 0.9]])
    alive = np.array([[True, True, True, False]])
    zeros = np.zeros((1, 4))
    log = rollout.EpisodeLog(
        obs, zeros, zeros, zeros, alive, zeros, zeros, dist, zeros, zeros, zeros
    )
    fails, thr = failure_prediction.maze_failures(log, "maze2d-umaze", tracking_error=0.2)
    np.testing.assert_array_equal(fails["wall"], [[False, True, True, False]])
    np.testing.assert_array_equal(fails["tracking"], [[False, False, True, False]])
    np.testing.assert_array_equal(fails["any"], [[False, True, True, False]])
    assert thr == 0.2
    # Without an absolute threshold: the median of the taken steps' distances {0.1, 0.3}.
    fails, thr = failure_prediction.maze_failures(log, "maze2d-umaze", tracking_quantile=0.5)
    assert thr == pytest.approx(0.2)
    np.testing.assert_array_equal(fails["tracking"], [[False, False, True, False]])
