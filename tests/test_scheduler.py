"""The batched scheduler runs the same episodes as the single-episode runners."""

import jax
import numpy as np
import test_planner as tp

from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import rollout, scheduler
from rdm_jax.envs.wrappers import InterventionWrapper

T = 9


def _compare(method, knobs=False, **kw):
    """Scheduler vs map runner; with `knobs`, the scheduler's planner is built from the
    config's structure and gets the thresholds / intervals as traced `params["knobs"]`."""
    env = InterventionWrapper(tp.POINT, random=(0.3, "shift", 0.2))
    planner = tp.make(method, **kw)
    keys = jax.random.split(jax.random.PRNGKey(5), 5)
    by_map = jax.tree.map(np.asarray, rollout.make_runner(env, planner, T, mode="map")(tp.P, keys))
    cfg = planner.replan_config
    sched_planner, params = planner, tp.P
    if knobs:
        sched_planner = planner_lib.make_planner(tp.oracle_model(), tp.IDENTITY, cfg.structure())
        params = {**tp.P, "knobs": cfg.knobs()}
    log, stats = scheduler.make_scheduler(env, sched_planner, T)(params, keys)
    log = jax.tree.map(np.asarray, log)
    np.testing.assert_array_equal(log.alive, by_map.alive)
    alive = by_map.alive
    for field in ("obs", "action", "reward", "kl", "distance"):
        a, b = getattr(log, field)[alive], getattr(by_map, field)[alive]
        np.testing.assert_allclose(a, b, atol=1e-5, equal_nan=True, err_msg=field)
    for field in ("decision", "forwards", "plan_index"):
        np.testing.assert_array_equal(getattr(log, field)[alive], getattr(by_map, field)[alive])
    needed = rollout.summarize(by_map, planner, "map").forwards_needed.sum()
    assert int(stats.rows_needed) == int(needed)
    assert int(stats.rows_executed) == int(stats.ticks) * len(keys)
    assert int(stats.rows_executed) >= int(stats.rows_needed)
    return by_map, stats


def test_scheduler_matches_map_runner_rdm():
    by_map, stats = _compare("rdm")
    assert len(set(by_map.decision[by_map.alive].tolist())) > 1  # replans happened
    # RDM checks its likelihood every step, so rows are idle only in the tail.
    assert int(stats.rows_executed) <= 1.5 * int(stats.rows_needed)


def test_scheduler_matches_map_runner_dd_and_rpdm():
    _compare("dd", scratch_interval=4, future_interval=2)
    _compare("rpdm")


def test_scheduler_reads_traced_knobs():
    # Thresholds low enough that the random shifts trigger scratch replans after t = 0.
    by_map, _ = _compare("rdm", knobs=True, future_threshold=0.01, scratch_threshold=0.03)
    assert (by_map.decision[:, 1:][by_map.alive[:, 1:]] == rp.Decision.SCRATCH).any()
    by_map, _ = _compare("dd", knobs=True, scratch_interval=3, future_interval=2)
    assert (by_map.decision == rp.Decision.FUTURE).any()
