"""The batched scheduler runs the same episodes as the single-episode runners."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import toys
from brax.envs.base import Wrapper

from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import rollout, scheduler
from rdm_jax.enums import PHYSICS_ACTIVE
from rdm_jax.envs import toy
from rdm_jax.envs.wrappers import InterventionWrapper

pytestmark = pytest.mark.slow  # compiles planners / MJX envs; out of the fast lane

T = 9
N_EPISODES = 5
SHIFTED = InterventionWrapper(toys.POINT, random=(0.3, "shift", 0.2))


def _compare(method, knobs=False, slots=(None,), env=SHIFTED, env_slots=None, min_rows=None, **kw):
    """Scheduler (for each S in `slots`) vs map runner on N_EPISODES episodes; with `knobs`,
    the scheduler's planner is built from the config's structure and gets the thresholds /
    intervals as traced `params.knobs`; `env_slots` and `min_rows` go to the scheduler.
    Returns the map log and {S: ScheduleStats}."""
    planner = toys.make(method, **kw)
    keys = jax.random.split(jax.random.PRNGKey(5), N_EPISODES)
    by_map = jax.tree.map(
        np.asarray, rollout.make_runner(env, planner, T, mode="map")(toys.P, keys)
    )
    needed = rollout.summarize(by_map, planner, "map").forwards_needed.sum()
    cfg = planner.spec.config
    sched_planner, params = planner, toys.P
    if knobs:
        sched_planner = planner_lib.make_planner(
            toys.oracle_model(), toys.IDENTITY, cfg.structure()
        )
        params = toys.P.with_knobs(cfg.knobs())
    all_stats = {}
    for s in slots:
        run = scheduler.make_scheduler(
            env, sched_planner, T, slots=s, env_slots=env_slots, min_rows=min_rows
        )
        log, stats = jax.tree.map(np.asarray, run(params, keys))
        np.testing.assert_array_equal(log.alive, by_map.alive, err_msg=f"slots={s}")
        alive = by_map.alive
        for field in ("obs", "action", "reward", "kl", "distance"):
            a, b = getattr(log, field)[alive], getattr(by_map, field)[alive]
            np.testing.assert_allclose(a, b, atol=1e-5, equal_nan=True, err_msg=f"{field} {s}")
        for field in ("decision", "forwards", "plan_index"):
            a, b = getattr(log, field)[alive], getattr(by_map, field)[alive]
            np.testing.assert_array_equal(a, b, err_msg=f"{field} slots={s}")
        in_flight = N_EPISODES if s is None else min(s, N_EPISODES)
        assert int(stats.rows_needed) == int(needed)
        if min_rows is None:
            assert int(stats.rows_executed) == int(stats.ticks) * in_flight
        else:  # narrowed ticks run fewer rows
            assert int(stats.rows_executed) <= int(stats.ticks) * in_flight
        assert int(stats.rows_executed) >= int(stats.rows_needed)
        assert int(stats.episodes_started) == N_EPISODES
        all_stats[s] = stats
    return by_map, all_stats


def test_scheduler_matches_map_runner_rdm():
    # 5 episodes in 2 slots: three waves, the last one a single episode (5 % 2 = 1). A tight
    # bound ends episodes at different steps (the plan moves 0.1 per step in x, the random
    # shifts ±0.2), so slots are freed before T and at different ticks.
    env = InterventionWrapper(toy.PointEnv(dim=toys.DIM, bound=0.45), random=(0.3, "shift", 0.2))
    # (No periodic scratch plan: it would replan at t = H - 1 and keep one episode in bounds.)
    by_map, stats = _compare("rdm", slots=(None, 2, 1), env=env, periodic_scratch=False)
    lengths = by_map.alive.sum(axis=1)
    assert lengths.max() < T and len(set(lengths.tolist())) > 1
    assert len(set(by_map.decision[by_map.alive].tolist())) > 1  # replans happened
    # RDM checks its likelihood every step, so rows are idle only in the tail.
    assert int(stats[None].rows_executed) <= 1.5 * int(stats[None].rows_needed)
    # One slot, refilled in the tick its episode ends, never idles (RDM has no IDLE phase)
    # and has no tail: every tick is one needed row.
    assert int(stats[1].rows_executed) == int(stats[1].rows_needed) == int(stats[1].ticks)
    assert int(stats[2].ticks) > int(stats[None].ticks)  # 2 rows a tick instead of 5


def test_scheduler_matches_map_runner_dd_and_rpdm():
    _compare("dd", slots=(2,), scratch_interval=4, future_interval=2)
    _compare("rpdm", slots=(3,))


def test_scheduler_with_fewer_env_slots_runs_the_same_episodes():
    # One or two env steps per tick: episodes that decided their step wait in ACT (their
    # row idle) for a free env slot, then act with the step they stored. DD keeps its plan
    # without a check (IDLE) on most steps, so several episodes want to act in one tick.
    _, full = _compare("dd", slots=(None, 3), scratch_interval=4, future_interval=2)
    _, one = _compare("dd", slots=(None, 3), env_slots=1, scratch_interval=4, future_interval=2)
    for s in (None, 3):
        assert int(one[s].ticks) > int(full[s].ticks)  # waiting happened
        assert int(one[s].rows_needed) == int(full[s].rows_needed)
    _compare("rdm", slots=(None, 2), env_slots=1, periodic_scratch=False)
    with pytest.raises(ValueError, match="env_slots"):
        scheduler.make_scheduler(SHIFTED, toys.make("rdm"), T, env_slots=0)


def test_scheduler_narrow_ticks_run_the_same_episodes_on_fewer_rows():
    # Episodes end at different steps (a tight bound, as in the first test), so the tail
    # of each run needs fewer rows than the slots: min_rows 1 lets those ticks run 4, 2 or
    # 1 of the 5 rows (N = 5 in flight), or 1 of 2 with 2 slots.
    env = InterventionWrapper(toy.PointEnv(dim=toys.DIM, bound=0.45), random=(0.3, "shift", 0.2))
    _, full = _compare("rdm", slots=(None, 2), env=env, periodic_scratch=False)
    _, narrow = _compare(
        "rdm", slots=(None, 2), env=env, min_rows=1, env_slots=2, periodic_scratch=False
    )
    for s in (None, 2):
        assert int(narrow[s].rows_needed) == int(full[s].rows_needed)
        assert int(narrow[s].rows_executed) < int(full[s].rows_executed)
    with pytest.raises(ValueError, match="min_rows"):
        scheduler.make_scheduler(SHIFTED, toys.make("rdm"), T, min_rows=0)


class _Skipping(Wrapper):
    """An env that honours `enums.PHYSICS_ACTIVE` as host physics does, with a vengeance:
    a row marked inactive gets a NaN next state. Records every mark it sees (host side)."""

    def __init__(self, env):
        super().__init__(env)
        self.marks = []

    def step(self, state, action):
        nxt = self.env.step(state, action)
        active = state.info.get(PHYSICS_ACTIVE)
        if active is None:
            return nxt
        jax.debug.callback(lambda a: self.marks.append(np.asarray(a)), active)
        poison = lambda a: (
            jnp.where(active, a, jnp.nan) if jnp.issubdtype(a.dtype, jnp.floating) else a
        )
        return nxt.replace(
            obs=poison(nxt.obs), pipeline_state=jax.tree.map(poison, nxt.pipeline_state)
        )


def test_scheduler_uses_no_result_of_a_row_it_marks_inactive():
    # With fewer acting episodes than the acting width, padding rows are marked inactive;
    # the episodes must not see their (here NaN) results, and must equal the map runner's
    # (which marks nothing). DD keeps its plan most steps, so the acting counts vary.
    env = _Skipping(SHIFTED)
    _compare("dd", slots=(None, 3), env=env, scratch_interval=4, future_interval=2)
    marks = np.concatenate([m.ravel() for m in env.marks])
    assert marks.any() and not marks.all()  # some rows stepped, some were skipped


def test_scheduler_reads_traced_knobs():
    # Thresholds low enough that the random shifts trigger scratch replans after t = 0.
    by_map, _ = _compare("rdm", knobs=True, future_threshold=0.01, scratch_threshold=0.03)
    assert (by_map.decision[:, 1:][by_map.alive[:, 1:]] == rp.Decision.SCRATCH).any()
    by_map, _ = _compare("dd", knobs=True, scratch_interval=3, future_interval=2)
    assert (by_map.decision == rp.Decision.FUTURE).any()


def test_scheduler_rejects_bad_slots():
    with pytest.raises(ValueError, match="slots"):
        scheduler.make_scheduler(SHIFTED, toys.make("rdm"), T, slots=0)


# --- A denoiser that mixes plan positions ------------------------------------------------
# The oracle above ignores its input, so any iterate gives the same τ⁰ estimate and a step
# that skips the inpainting cannot show. This one's ε also depends on the neighbouring
# positions of its input (a roll along the horizon), so an un-inpainted entry of the first
# iterate leaks into the estimates of its neighbours.
MIX = 0.3


def mixing_model():
    """The oracle of toys.py with ε += MIX · (x[h−1] − x[h]) along the horizon."""
    base = toys.oracle_model()

    def apply(params, x, t, cond, cond_mask):
        eps = base.diffusion.apply_fn(params, x, t, cond, cond_mask)
        return eps + MIX * (jnp.roll(x, 1, axis=1) - x)

    return base.replace(diffusion=base.diffusion.replace(apply_fn=apply))


def _mixing_planner(method, **kw):
    cfg = dataclasses.replace(toys.make(method).spec.config, **kw)
    return planner_lib.make_planner(mixing_model(), toys.IDENTITY, cfg)


@pytest.mark.parametrize(
    "method,kw,repair",
    [
        ("rdm", dict(future_threshold=0.04, scratch_threshold=0.09), rp.Decision.FUTURE),
        ("rpdm", dict(future_threshold=0.04, scratch_threshold=0.09), rp.Decision.PAST),
        ("rpdm", dict(future_threshold=0.04, scratch_threshold=0.09, past_shift=True), None),
        ("rdm", dict(future_threshold=0.3, scratch_threshold=0.6, kl_context="remaining"), None),
    ],
)
def test_scheduler_matches_map_with_a_position_mixing_denoiser(method, kw, repair):
    planner = _mixing_planner(method, **kw)
    keys = jax.random.split(jax.random.PRNGKey(7), N_EPISODES)
    by_map = jax.tree.map(
        np.asarray, rollout.make_runner(SHIFTED, planner, T, mode="map")(toys.P, keys)
    )
    alive = by_map.alive
    decisions = set(by_map.decision[:, 1:][alive[:, 1:]].tolist())
    # Scratch plans after t = 0 and the method's repair both happen in these episodes.
    assert rp.Decision.SCRATCH in decisions, decisions
    assert repair is None or repair in decisions, decisions
    for s in (None, 2):
        run = scheduler.make_scheduler(SHIFTED, planner, T, slots=s)
        log, _ = jax.tree.map(np.asarray, run(toys.P, keys))
        np.testing.assert_array_equal(log.alive, alive)
        np.testing.assert_array_equal(log.decision[alive], by_map.decision[alive])
        for field in ("obs", "action", "kl", "distance"):
            np.testing.assert_allclose(
                getattr(log, field)[alive],
                getattr(by_map, field)[alive],
                atol=1e-6,
                rtol=1e-6,
                equal_nan=True,
                err_msg=f"{method} {kw} {field} slots={s}",
            )


def test_flat_layout_round_trips_every_leaf_shape():
    """The carry's layout helpers: per-slot scalars, plans and zero-size leaves come back
    with their shapes and values from the flat (1-D) and the row ([S, K]) forms."""
    tree = {
        "scalar": jnp.arange(4, dtype=jnp.int32),
        "plan": jnp.arange(4 * 3 * 2, dtype=jnp.float32).reshape(4, 1, 3, 2),
        "empty": jnp.zeros((4, 0, 0)),
    }
    flat, rows = scheduler._flat(tree), scheduler._rows(tree)
    assert all(a.ndim == 1 for a in jax.tree.leaves(flat))
    assert [a.shape for a in jax.tree.leaves(rows)] == [(4, 0), (4, 6), (4, 1)]
    for packed in (flat, rows):
        back = scheduler._unflat(packed, tree)
        jax.tree.map(np.testing.assert_array_equal, back, tree)
    two = scheduler._unflat(jax.tree.map(lambda a: a[:2], rows), tree, lead=2)
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[:2]), two, tree)
