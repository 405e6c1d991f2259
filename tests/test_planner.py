"""Planner, replanning rules and episode runners on a toy env with a hand-set model.

The hand-set "network" (tests/toys.py, `oracle_model`) is an oracle that knows one
straight-line trajectory x*: it returns the ε that makes its τ⁰ estimate exactly x*.
Sampling then returns x* (inpainted), its KL is 0 for x* and positive for any plan that
deviates, and the inverse dynamics a = s_{t+1} − s_t of the point env follow the plan
exactly.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toys import DIM, IDENTITY, KL_STEPS, POINT, X_STAR, H, N, P, make, oracle_model

from rdm_jax import likelihood, phases, rollout
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import schedule as schedule_lib
from rdm_jax.data import LimitsNormalizer
from rdm_jax.envs import toy
from rdm_jax.envs.wrappers import InterventionWrapper


def run_episode(planner, env, steps, key=0):
    fn = jax.jit(rollout.make_episode_fn(env, planner, steps))
    return jax.tree.map(np.asarray, fn(P, jax.random.PRNGKey(key)))


TELEPORT_AT = 3


def teleport_env(delta):
    target = tuple(float(v) for v in X_STAR[TELEPORT_AT] + jnp.asarray(delta))
    return InterventionWrapper(POINT, schedule=((TELEPORT_AT, "teleport", target),))


def test_perfect_execution_never_replans_after_first_plan():
    log = run_episode(make("rdm"), POINT, H - 1)
    assert log.decision[0] == rp.Decision.SCRATCH
    np.testing.assert_array_equal(log.decision[1:], rp.Decision.KEEP)
    assert np.all(log.kl[1:] < 1e-6)
    np.testing.assert_allclose(log.obs, X_STAR[: H - 1], atol=1e-6)  # plan followed exactly
    # Only the first plan and the likelihood checks cost forwards.
    np.testing.assert_array_equal(log.forwards, [N] + [len(KL_STEPS)] * (H - 2))


def test_exhausted_plan_replans_from_scratch():
    log = run_episode(make("rdm"), POINT, H + 2)
    assert log.decision[H - 1] == rp.Decision.SCRATCH  # index reached H-1: nothing to follow
    assert np.isnan(log.kl[H - 1])


def test_teleport_raises_kl_and_triggers_replan_same_step():
    log = run_episode(make("rdm"), teleport_env([0.3, 0.3]), 6)
    step = TELEPORT_AT  # observed at the start of planner step 3
    assert log.kl[step] > 100 * max(log.kl[1:step].max(), 1e-9)
    assert log.decision[step] == rp.Decision.FUTURE
    np.testing.assert_array_equal(log.decision[1:step], rp.Decision.KEEP)
    big = run_episode(
        make("rdm", future_threshold=0.01, scratch_threshold=0.03), teleport_env([0.3, 0.3]), 6
    )
    assert big.decision[step] == rp.Decision.SCRATCH


def test_future_context_plan_shift_and_current_state_exact():
    plan = jnp.arange(H * DIM, dtype=jnp.float32).reshape(H, DIM)
    shifted = rp.shift_plan(plan, 3)
    np.testing.assert_array_equal(shifted[: H - 3], plan[3:])
    np.testing.assert_array_equal(shifted[H - 3 :], jnp.tile(plan[-1], (3, 1)))  # repeat s_H
    past = rp.shift_plan(plan, 5, keep_before=2)
    np.testing.assert_array_equal(past[:3], plan[3:6])
    # The repaired plan of the future branch keeps the observed state exactly at index 0.
    cfg = make("rdm").spec.config
    planner = planner_lib.make_planner(oracle_model(), IDENTITY, cfg, log_plans=True)
    log = run_episode(planner, teleport_env([0.3, 0.3]), 5)
    s = TELEPORT_AT
    assert log.decision[s] == rp.Decision.FUTURE
    assert log.plan_index[s] == 0
    np.testing.assert_array_equal(log.plan[s, 0], log.obs[s])


def test_periodic_scratch_when_the_horizon_is_used_up():
    # The teleport at step 3 triggers a future-context repair, which resets the plan index
    # to 0: at step H - 1 = 7 the plan is not exhausted (index 4), but H - 1 steps have
    # passed since the scratch plan of step 0, so Algorithm 1 replans from scratch.
    on = run_episode(make("rdm"), teleport_env([0.3, 0.3]), H + 2)
    off = run_episode(make("rdm", periodic_scratch=False), teleport_env([0.3, 0.3]), H + 2)
    for log in (on, off):
        assert log.decision[TELEPORT_AT] == rp.Decision.FUTURE
        assert log.plan_index[H - 2] == H - 2 - TELEPORT_AT  # reset by the repair
    assert on.decision[H - 1] == rp.Decision.SCRATCH
    assert on.forwards[H - 1] == N  # a scratch plan; no likelihood check at this step
    assert off.decision[H - 1] == rp.Decision.KEEP
    assert make("rdm").spec.config.periodic and make("rpdm").spec.config.periodic
    assert not make("dd").spec.config.periodic  # baselines: their intervals decide


def test_escalate_within_turns_a_quick_second_repair_into_a_scratch_plan():
    # Teleports at steps 3 and 5: the first asks for a repair 3 steps after the scratch plan
    # of step 0, the second 2 steps after that repair (since_replan = 2).
    second = 5
    schedule = tuple(
        (t, "teleport", tuple(float(v) for v in X_STAR[t] + 0.3)) for t in (TELEPORT_AT, second)
    )
    env = InterventionWrapper(POINT, schedule=schedule)
    f, s = rp.Decision.FUTURE, rp.Decision.SCRATCH
    cfg = make("rdm").spec.config
    for within, want in ((0, f), (1, f), (2, s)):
        log = run_episode(make("rdm", escalate_within=within), env, 7)
        assert log.decision[TELEPORT_AT] == f, within  # 3 steps after the first plan
        assert log.decision[second] == want, within
        cost = cfg.n_scratch if want == s else cfg.n_future
        assert log.forwards[second] == cost + len(KL_STEPS), within  # the check, then the plan
    with pytest.raises(ValueError, match="escalate_within must be >= 0; got -1"):
        rp.ReplanConfig(method="rdm", escalate_within=-1)


def test_dd_interval_rule_replans_exactly_every_k():
    log = run_episode(make("dd", scratch_interval=4, future_interval=2), POINT, 7)
    s, f, k = rp.Decision.SCRATCH, rp.Decision.FUTURE, rp.Decision.KEEP
    np.testing.assert_array_equal(log.decision, [s, k, f, k, s, k, f])
    np.testing.assert_array_equal(log.forwards, [N, 0, 3, 0, N, 0, 3])
    log = run_episode(make("diffuser", scratch_interval=3), POINT, 7)
    np.testing.assert_array_equal(log.decision, [s, k, k, s, k, k, s])


def test_sdm_fires_exactly_when_distance_crosses_threshold():
    small = run_episode(make("sdm", distance_threshold=0.1), teleport_env([0.05, 0.0]), 5)
    big = run_episode(make("sdm", distance_threshold=0.1), teleport_env([0.15, 0.0]), 5)
    np.testing.assert_allclose(small.distance[TELEPORT_AT], 0.05, atol=1e-6)
    assert small.decision[TELEPORT_AT] == rp.Decision.KEEP
    np.testing.assert_allclose(big.distance[TELEPORT_AT], 0.15, atol=1e-6)
    assert big.decision[TELEPORT_AT] == rp.Decision.FUTURE


def test_rpdm_past_context_keeps_every_executed_state_in_place():
    # The paper's RPDM: after the teleport at step 3 the repair keeps positions 0..3 (the
    # observed states of steps 0..3, in place: no shift) and re-plans positions 4..H-1.
    cfg = make("rpdm").spec.config
    planner = planner_lib.make_planner(oracle_model(), IDENTITY, cfg, log_plans=True)
    log = run_episode(planner, teleport_env([0.3, 0.3]), 5)
    s = TELEPORT_AT
    assert log.decision[s] == rp.Decision.PAST
    assert log.plan_index[s] == s  # the current state stays at its own position
    np.testing.assert_array_equal(log.plan[s, : s + 1], log.obs[: s + 1])  # exact prefix
    # The oracle's future part is x* (inpainting only touches positions <= 3).
    np.testing.assert_allclose(log.plan[s, s + 1 :], X_STAR[s + 1 :], atol=1e-5)


def test_rpdm_windowed_variant_shifts_the_last_states():
    # past_shift=True: the last past_context = 2 executed states and the current one move to
    # the start of the plan.
    cfg = make("rpdm", past_shift=True).spec.config
    planner = planner_lib.make_planner(oracle_model(), IDENTITY, cfg, log_plans=True)
    log = run_episode(planner, teleport_env([0.3, 0.3]), 5)
    s = TELEPORT_AT
    assert log.decision[s] == rp.Decision.PAST
    assert log.plan_index[s] == 2  # min(index 3, past_context 2)
    np.testing.assert_array_equal(log.plan[s, :3], log.obs[s - 2 : s + 1])  # exact prefix


def test_branch_not_taken_does_not_change_state():
    planner = make("rdm")
    state = planner.init(jax.random.PRNGKey(0))
    step = jax.jit(planner.step)
    _, state1, _ = step(P, state, X_STAR[0])
    _, state2, info = step(P, state1, X_STAR[1])
    assert info.decision == rp.Decision.KEEP
    np.testing.assert_array_equal(state2.plan, state1.plan.at[1].set(X_STAR[1]))
    assert int(state2.index) == int(state1.index) + 1
    assert int(state2.forwards) == int(state1.forwards) + len(KL_STEPS)
    np.testing.assert_array_equal(state2.counts, state1.counts.at[0].add(1))


def test_runners_agree_with_python_loop_and_count_forwards():
    env = InterventionWrapper(POINT, random=(0.3, "shift", 0.2))
    planner = make("rdm")
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    by_map = jax.tree.map(np.asarray, rollout.make_runner(env, planner, 9, mode="map")(P, keys))
    by_vmap = jax.tree.map(np.asarray, rollout.make_runner(env, planner, 9, mode="vmap")(P, keys))
    single = jax.jit(rollout.make_episode_fn(env, planner, 9))
    loop = [jax.tree.map(np.asarray, single(P, k)) for k in keys]
    for field in ("obs", "reward", "decision", "forwards", "alive"):
        np.testing.assert_allclose(getattr(by_map, field), getattr(by_vmap, field), atol=1e-5)
        np.testing.assert_allclose(
            getattr(by_map, field), np.stack([getattr(x, field) for x in loop]), atol=1e-5
        )
    assert len(set(by_map.decision.ravel().tolist())) > 1  # the shifts did cause replans
    s_map = rollout.summarize(by_map, planner, "map")
    s_vmap = rollout.summarize(by_vmap, planner, "vmap")
    np.testing.assert_array_equal(s_map.forwards_needed, s_map.forwards_executed)
    assert np.all(s_vmap.forwards_needed <= s_vmap.forwards_executed)
    assert np.all(s_vmap.forwards_needed < s_vmap.forwards_executed)  # vmap pays all branches
    # An episode is its key's, whatever its row: the keys reversed give the episodes reversed.
    flipped = jax.tree.map(
        np.asarray, rollout.make_runner(env, planner, 9, mode="map")(P, keys[::-1])
    )
    np.testing.assert_array_equal(flipped.obs, by_map.obs[::-1])
    assert len({o.tobytes() for o in by_map.obs}) == len(keys)  # other keys => other episodes


def test_done_masks_later_steps():
    env = toy.PointEnv(dim=DIM, bound=0.2)  # x* leaves |s| <= 0.2 after two steps
    log = run_episode(make("rdm"), env, 6)
    first_done = int(np.argmax(log.done > 0))
    assert log.alive[first_done] and not log.alive[first_done + 1 :].any()
    assert np.all(log.reward[first_done + 1 :] == 0)
    assert np.all(log.forwards[first_done + 1 :] == 0)


def test_bad_replan_configs():
    with pytest.raises(ValueError, match="scratch_threshold"):
        rp.ReplanConfig(future_threshold=0.7, scratch_threshold=0.5)
    with pytest.raises(ValueError, match=r"n_future \(N_f=300\) > n_scratch"):
        rp.ReplanConfig(n_future=300, n_scratch=200)
    with pytest.raises(ValueError, match="Unknown replanning method 'rdn'"):
        rp.ReplanConfig(method="rdn")
    with pytest.raises(ValueError, match=r"kl_steps \[11\] are outside \[2, N\]"):
        make("rdm", kl_steps=(2, 11))
    with pytest.raises(ValueError, match=r"kl_steps \[0\] are below 2; expected steps in \[2, N\]"):
        make("rdm", kl_steps=(0, 2))
    # Step 1: β̃_1 = 0, a KL of ~1e20 whatever the plan.
    with pytest.raises(ValueError, match=r"kl_steps \[1\] are below 2; expected steps in \[2, N\]"):
        rp.ReplanConfig(kl_steps=(1, 5))
    with pytest.raises(ValueError, match="KL step 1 is outside \\[2, 10\\]"):
        likelihood.plan_kl(oracle_model().diffusion, {}, jax.random.PRNGKey(0), X_STAR[None], (1,))
    with pytest.raises(ValueError, match="Unknown kl_context 'whole'"):
        rp.ReplanConfig(kl_context="whole")
    with pytest.raises(ValueError, match="past_context=7 leaves no future"):
        make("rpdm", past_context=7, past_shift=True)
    make("rpdm", past_context=7)  # the paper's past context has no window
    with pytest.raises(ValueError, match="exceeds the model's N=10"):
        make("dd", n_scratch=20, n_future=3)
    with pytest.raises(ValueError, match="obs has shape"):
        make("rdm").step(P, make("rdm").init(jax.random.PRNGKey(0)), jnp.zeros(3))


def test_calibration_from_fresh_plans():
    planner = make("rdm")
    starts = jnp.zeros((3, DIM))  # the oracle's x* starts at 0: plans are exact
    kl = planner_lib.fresh_plan_kl(planner, P, starts, jax.random.PRNGKey(0))
    assert kl.shape == (3,)
    assert np.all(np.asarray(kl) < 1e-6)
    with pytest.raises(ValueError, match="computes no likelihood"):
        planner_lib.fresh_plan_kl(make("dd"), P, starts, jax.random.PRNGKey(0))


def test_thresholds_from_kl_quantiles():
    # kl = 0, 1, ..., 100: the q-quantile (linear interpolation) is 100 q.
    f, s = rp.thresholds_from_kl(np.arange(101.0), 0.9, 0.99, scratch_margin=2.0)
    assert f == pytest.approx(90.0)
    assert s == pytest.approx(198.0)
    with pytest.raises(ValueError, match="No finite KL"):
        rp.thresholds_from_kl(np.array([np.nan]))
    with pytest.raises(ValueError, match=r"future_quantile=1\.5"):
        rp.thresholds_from_kl(np.ones(3), future_quantile=1.5)


# --- Traced replanning knobs -------------------------------------------------------------

KL_PAIRS = ((0.05, 50.0), (0.05, 0.06), (0.0, 0.7), (0.5, 0.7))  # (future, scratch)
KNOB_GRID = {  # per method: configs that differ only in knobs (interval 0 = off)
    "rdm": [dict(future_threshold=f, scratch_threshold=s) for f, s in KL_PAIRS],
    "rpdm": [dict(future_threshold=f, scratch_threshold=s) for f, s in KL_PAIRS],
    "dd": [
        dict(scratch_interval=s, future_interval=f) for s, f in ((0, 0), (4, 2), (0, 3), (3, 0))
    ],
    "diffuser": [dict(scratch_interval=s) for s in (0, 1, 3)],
    "sdm": [dict(distance_threshold=d) for d in (0.0, 0.05, 0.1)],
}
for _method, _grid in KNOB_GRID.items():  # periodic scratch flipped from the default (a knob)
    _grid.append(dict(_grid[1], periodic_scratch=_method not in ("rdm", "rpdm")))
for _method in ("rdm", "rpdm"):  # a repair within 2 steps of the last update escalates
    KNOB_GRID[_method].append(dict(KNOB_GRID[_method][1], escalate_within=2))
EPISODE_FIELDS = ("obs", "action", "decision", "kl", "distance", "forwards", "plan")


def test_knobs_and_structure():
    a = rp.ReplanConfig(method="rdm", future_threshold=0.1, scratch_threshold=0.2)
    b = rp.ReplanConfig(method="rdm", future_threshold=0.3, scratch_threshold=0.4)
    assert a != b and a.structure() == b.structure()
    assert hash(a.structure()) == hash(b.structure())
    assert a.structure() != rp.ReplanConfig(method="rdm", n_future=41).structure()
    assert a.structure() != dataclasses.replace(a, method="rpdm").structure()
    k = rp.ReplanConfig(method="dd", scratch_interval=4, future_interval=2).knobs()
    assert (k.scratch_interval, k.future_interval) == (4, 2)
    assert k.scratch_interval.dtype == np.int32 and k.future_threshold.dtype == np.float32
    # Same pytree structure for every config: one jit cache entry serves them all.
    assert jax.tree.structure(a.knobs()) == jax.tree.structure(k)


@pytest.mark.parametrize("method", rp.METHODS)
def test_decide_with_traced_knobs_equals_static_config(method):
    # Every combination of a grid of inputs, including the thresholds' own values (the
    # comparisons are strict: kl == threshold keeps) and NaN (no KL / no plan yet).
    kl = [np.nan, 0.0, 0.04, 0.05, 0.06, 0.5, 0.6, 0.7, 1.0, 60.0]
    dist = [np.nan, 0.0, 0.05, 0.07, 0.1, 0.2]
    two = [False, True]
    grid = np.meshgrid(kl, dist, np.arange(6), np.arange(6), two, two, two)
    kl, dist, since_s, since_r, has_plan, exhausted, used = (g.ravel() for g in grid)
    inputs = dict(
        has_plan=jnp.asarray(has_plan),
        exhausted=jnp.asarray(exhausted),
        kl=jnp.asarray(kl, jnp.float32),
        distance=jnp.asarray(dist, jnp.float32),
        since_scratch=jnp.asarray(since_s, jnp.int32),
        since_replan=jnp.asarray(since_r, jnp.int32),
        horizon_used=jnp.asarray(used),
    )
    configs = [rp.ReplanConfig(method=method, **kw) for kw in KNOB_GRID[method]]
    (structure,) = {c.structure() for c in configs}
    traced = jax.jit(lambda knobs, x: rp.decide(structure, knobs=knobs, **x))
    outs = []
    for cfg in configs:
        static = np.asarray(rp.decide(cfg, **inputs))
        np.testing.assert_array_equal(np.asarray(traced(cfg.knobs(), inputs)), static)
        outs.append(static.tobytes())
    assert traced._cache_size() == 1  # one trace for all knob values
    assert len(set(outs)) == len(configs)  # every knob setting decides differently


def _one_trace_serves_all(env, shared, variants, params_of, build, tol=0.0):
    """One runner of `shared` fed `params_of(v)` equals a planner built for v, for each v.

    Runs 2 episodes of 6 steps per variant; the EPISODE_FIELDS must agree to `tol` (0:
    exactly), and the shared runner must be traced once. Returns (logs, shared runner).
    """
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    counted, traces = _counting(shared)
    runner = rollout.make_runner(env, counted, 6)
    logs, n_traces = [], None
    for v in variants:
        got = jax.tree.map(np.asarray, runner(params_of(v), keys))
        want = jax.tree.map(np.asarray, rollout.make_runner(env, build(v), 6)(P, keys))
        for field in EPISODE_FIELDS:
            a, b = getattr(got, field), getattr(want, field)
            np.testing.assert_allclose(a, b, rtol=tol, atol=tol, equal_nan=True, err_msg=field)
        n_traces = len(traces) if n_traces is None else n_traces
        logs.append(got)
    assert len(traces) == n_traces and runner._cache_size() == 1  # traced once for all
    return logs, runner


def _counting(planner):
    """The planner with a counter of how often its `step` is traced."""
    traces = []

    def step(params, state, obs, goal=None):
        traces.append(1)
        return planner.step(params, state, obs, goal)

    return planner._replace(step=step), traces


@pytest.mark.parametrize(
    "method,kw_a,kw_b,delta",
    [
        ("rdm", {}, dict(future_threshold=0.01, scratch_threshold=0.03), [0.3, 0.3]),
        ("dd", dict(scratch_interval=4, future_interval=2), dict(scratch_interval=3), [0, 0]),
        ("sdm", dict(distance_threshold=0.1), dict(distance_threshold=0.2), [0.15, 0.0]),
    ],
)
def test_structure_planner_with_knobs_equals_planner_of_the_config(method, kw_a, kw_b, delta):
    env = teleport_env(delta)
    cfg_a = make(method, **kw_a).spec.config
    cfg_b = make(method, **kw_b).spec.config
    assert cfg_a.structure() == cfg_b.structure()
    build = lambda cfg: planner_lib.make_planner(oracle_model(), IDENTITY, cfg, log_plans=True)
    (log_a, log_b), _ = _one_trace_serves_all(
        env, build(cfg_a.structure()), [cfg_a, cfg_b], lambda c: P.with_knobs(c.knobs()), build
    )
    assert not np.array_equal(log_a.decision, log_b.decision)  # the knobs mattered


def test_traced_normalizers_plan_as_built_in_ones_with_one_trace():
    # A planner built with IDENTITY but handed other normalizers in its params plans as one
    # built with those, and two normalizer sets share one trace (one compile per
    # architecture, not per checkpoint).
    wide = LimitsNormalizer(mins=-2.0 * jnp.ones(DIM), maxs=3.0 * jnp.ones(DIM))
    other = {"observations": wide, "actions": wide}
    env = teleport_env([0.15, 0.0])
    cfg = make("rdm").spec.config
    build = lambda norms: planner_lib.make_planner(oracle_model(), norms, cfg, log_plans=True)
    (log_a, log_b), runner = _one_trace_serves_all(
        env, build(IDENTITY), [IDENTITY, other], P.with_normalizers, build, tol=1e-6
    )
    assert not np.allclose(log_a.action, log_b.action)  # the normalizers mattered
    with pytest.raises(ValueError, match=r"keys \['observations'\]; .* needs 'actions'"):
        runner(
            P.with_normalizers({"observations": wide}), jax.random.split(jax.random.PRNGKey(1), 2)
        )


@pytest.mark.parametrize("context", rp.KL_CONTEXTS)
def test_likelihood_of_each_context_equals_plan_kl_of_its_plan(context):
    # A plan in use at index 3 whose executed states went off x*: the planner's L_t must be
    # likelihood.plan_kl (a separate implementation) of the plan the context names, with the
    # same key and the current state inpainted.
    planner = make("rdm", kl_context=context)
    state = planner.init(jax.random.PRNGKey(0))
    plan = X_STAR + 0.05 * jnp.arange(H)[:, None] * jnp.array([1.0, -1.0])
    state = state.replace(plan=plan, index=jnp.int32(3), has_plan=jnp.ones((), bool))
    obs = X_STAR[3] + jnp.array([0.1, 0.0])
    ob = phases.observe(planner.spec, P, state, obs, None)
    observed = plan.at[3].set(obs)
    if context == "remaining":  # (s̄_3, s_4, ..., s_7, s_7, s_7, s_7)
        want = jnp.concatenate([obs[None], plan[4:], jnp.tile(plan[-1:], (3, 1))])
    else:
        want = observed
    np.testing.assert_array_equal(ob.scored, want)
    _, _, info = planner.step(P, state, obs)
    mask = jnp.ones((H, DIM)).at[0].set(0.0)  # position 0 is inpainted, not scored
    inpaint = schedule_lib.Inpaint(values=want[None], mask=(mask == 0)[None])
    ref = likelihood.plan_kl(
        oracle_model().diffusion, {}, ob.kl_key, want[None], KL_STEPS, inpaint=inpaint, mask=mask
    )
    np.testing.assert_allclose(info.kl, ref.mean[0], rtol=1e-6)
    assert info.kl > 1e-3  # the deviation is visible
