"""The math of each phase of a planner step, as pure functions of a static `PlannerSpec`.

observe → likelihood (`kl_input` → `model_x0` → `kl_value`, or `likelihood` for all
levels at once) → `decide` → `start` → n × (`model_x0` → `reverse`) → `finish`. The phase
machine (`rdm_jax.step`) sequences these for `planner.step` and the batched scheduler;
calibration calls `likelihood` directly.

Plans live in normalized space, shape [H, D]; the batch dimension of the diffusion calls
is the rows of one network call (1 for a reverse step, |I| for a whole check).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import likelihood as likelihood_lib
from rdm_jax import replan as rp
from rdm_jax import sampling, tasks
from rdm_jax import schedule as schedule_lib
from rdm_jax.enums import Condition, Controller, KLContext, Sampler, parse
from rdm_jax.plan_spec import PlannerSpec
from rdm_jax.plan_state import Observed, PlannerState, ReplanStart, StepInfo, step_index


def traced_normalizers(params) -> dict[str, Any] | None:
    """`params.normalizers` (`PlannerParams.with_normalizers`), or None when unset."""
    return getattr(params, "normalizers", None)  # hand-set params may be plain dicts


def norms(spec: PlannerSpec, params) -> tuple[Any, Any]:
    """(observation, action) normalizers: `params.normalizers` when set, else the built."""
    traced = traced_normalizers(params)
    if traced is None:
        return spec.obs_norm, spec.act_norm
    if spec.controller != Controller.PD and traced.get("actions") is None:
        raise ValueError(
            f"params.normalizers has keys {sorted(traced)}; controller {spec.controller!r} "
            "needs 'actions' too."
        )
    return traced["observations"], traced.get("actions")


def _channels(spec: PlannerSpec) -> jax.Array:
    """[D] bool: the observation channels of a plan row."""
    mc = spec.model.config
    d, o = mc.transition_dim, mc.obs_offset
    return (jnp.arange(d) >= o) & (jnp.arange(d) < o + mc.obs_dim)


def goal_mask(spec: PlannerSpec, goal_from: jax.Array | int) -> jax.Array:
    """[H, D] bool: the observation channels of positions >= goal_from."""
    return (jnp.arange(spec.horizon)[:, None] >= goal_from) & _channels(spec)[None, :]


def inpaint_for(
    spec: PlannerSpec, x: jax.Array, fixed_until: jax.Array | int, goal: jax.Array, goal_from=None
) -> schedule_lib.Inpaint:
    """Inpaint [1, H, D] of plan x [H, D]: obs channels of positions <= fixed_until, and the
    goal [obs_dim] at positions >= goal_from (H−1 unless `goal_timing` is "kept")."""
    h = spec.horizon
    pos = jnp.arange(h)[:, None]
    mask = (pos <= fixed_until) & _channels(spec)[None, :]
    values = x
    if spec.model.config.condition == Condition.GOAL:
        if spec.goal_kept:
            at_goal = goal_mask(spec, h - 1 if goal_from is None else goal_from)
            values = jnp.where(at_goal, jnp.zeros_like(x).at[:, spec.obs_slice].set(goal), x)
            mask = mask | at_goal
        else:
            values = values.at[h - 1, spec.obs_slice].set(goal)
            mask = mask | spec.arrays.cmask
    return schedule_lib.Inpaint(values=values[None], mask=mask[None])


def new_goal_index(
    spec: PlannerSpec, kind: rp.Decision, state: PlannerState, ob: Observed
) -> jax.Array:
    """[] int32: the goal's position in the plan that update `kind` makes.

    "end": H−1. "kept": the current plan's arrival, shifted as the update shifts the
    plan, no earlier than `min_goal_steps` after the new plan's current position (a
    first plan: H−1); with `late_goal_radius` > 0, a plan from scratch whose kept arrival
    is clipped (the current plan is late) while the observation is farther than the radius
    from the goal puts it `late_goal_steps` ahead (0: at H−1).
    """
    h, config = spec.horizon, spec.config
    if not spec.goal_kept or kind == rp.Decision.KEEP:
        return state.goal_index if kind == rp.Decision.KEEP else jnp.int32(h - 1)
    gi, k = state.goal_index, state.index
    if kind in (rp.Decision.SCRATCH, rp.Decision.FUTURE):
        shift, now = k, jnp.int32(0)
    elif config.past_shift:  # PAST, windowed: shifted to keep the last p states
        p = jnp.minimum(k, config.past_context).astype(jnp.int32)
        shift, now = k - p, p
    else:  # PAST, the paper's: in place
        shift, now = jnp.int32(0), k
    at = jnp.clip(gi - shift, now + config.min_goal_steps, h - 1)
    if kind == rp.Decision.SCRATCH and config.late_goal_radius > 0:
        late = (gi - shift < now + config.min_goal_steps) & (
            ob.goal_distance > config.late_goal_radius
        )
        ahead = h - 1 if config.late_goal_steps == 0 else now + config.late_goal_steps
        at = jnp.where(late, jnp.minimum(ahead, h - 1), at)
    return jnp.where(state.has_plan, at, h - 1).astype(jnp.int32)


def init(spec: PlannerSpec, key: jax.Array) -> PlannerState:
    """The state before an episode's first step (no plan yet); key: this episode's key."""
    h, d = spec.horizon, spec.model.config.transition_dim
    return PlannerState(
        plan=jnp.zeros((h, d), jnp.float32),
        index=jnp.zeros((), jnp.int32),
        has_plan=jnp.zeros((), bool),
        kl=jnp.full((), jnp.nan, jnp.float32),
        since_scratch=jnp.zeros((), jnp.int32),
        since_replan=jnp.zeros((), jnp.int32),
        forwards=jnp.zeros((), jnp.int32),
        counts=jnp.zeros((len(rp.Decision),), jnp.int32),
        t=jnp.zeros((), jnp.int32),
        key=key,
        goal_index=jnp.full((), h - 1, jnp.int32),
    )


def periodic_due(spec: PlannerSpec, params, state: PlannerState) -> jax.Array:
    """bool: periodic scratch is on and H − 1 steps have passed since the last one."""
    knobs = params.knobs
    on = spec.config.periodic if knobs is None else knobs.periodic_scratch
    return on & (state.since_scratch >= spec.horizon - 1)


def observe(
    spec: PlannerSpec, params, state: PlannerState, obs: jax.Array, goal: jax.Array | None
) -> Observed:
    """The observation phase: obs [obs_dim] (and goal [obs_dim]) → `Observed`."""
    mc, config, h, sl = spec.model.config, spec.config, spec.horizon, spec.obs_slice
    if obs.shape != (mc.obs_dim,):
        raise ValueError(f"obs has shape {obs.shape}; expected ({mc.obs_dim},) (one env).")
    if mc.condition == Condition.GOAL and goal is None:
        raise ValueError("This planner is goal-conditioned: pass goal [obs_dim].")
    obs_n, _ = norms(spec, params)
    s = obs_n.normalize(obs.astype(jnp.float32))  # [obs]
    g = jnp.zeros_like(s) if goal is None else obs_n.normalize(goal.astype(jnp.float32))
    kl_key, plan_key = jax.random.split(jax.random.fold_in(state.key, state.t))
    planned = state.plan[state.index, sl]
    exhausted = state.index >= h - 1
    plan = state.plan.at[state.index, sl].set(s)
    if not config.replan_when_exhausted:
        # Open loop past the plan's end: the last waypoint stays the tracker's target.
        plan = jnp.where(exhausted & state.has_plan, state.plan, plan)
    return Observed(
        obs=obs.astype(jnp.float32),
        s=s,
        g=g,
        plan=plan,
        scored=scored_plan(spec, plan, state.index, s),
        distance=jnp.where(state.has_plan, jnp.linalg.norm(s - planned), jnp.nan),
        exhausted=exhausted,
        # No check where a scratch plan is due anyway (Algorithm 1 checks only then).
        check=state.has_plan
        & ~exhausted
        & ~periodic_due(spec, params, state)
        & config.uses_likelihood,
        kl_key=kl_key,
        plan_key=plan_key,
        goal_index=state.goal_index,
        goal_distance=goal_distance(spec, obs, goal),
    )


def goal_distance(spec: PlannerSpec, obs: jax.Array, goal: jax.Array | None) -> jax.Array:
    """[] raw ‖obs − goal‖ over the task's `goal_dims` (every dim for an unregistered env or
    a task without them); NaN without a goal. obs, goal: [obs_dim]."""
    if goal is None:
        return jnp.full((), jnp.nan, jnp.float32)
    task = tasks.find(spec.model.config.env_name)
    dims = jnp.asarray(task.goal_dims) if task is not None and task.goal_dims else slice(None)
    diff = obs.astype(jnp.float32) - goal.astype(jnp.float32)
    return jnp.linalg.norm(diff[dims])


def scored_plan(
    spec: PlannerSpec, plan: jax.Array, index: jax.Array, s: jax.Array, context=None
) -> jax.Array:
    """[H, D] the plan a likelihood of `context` (default `config.kl_context`) scores."""
    context = spec.config.kl_context if context is None else parse(KLContext, context, "context")
    if context == KLContext.REMAINING:
        return rp.shift_plan(plan, index).at[0, spec.obs_slice].set(s)
    return plan


def kl_input(spec: PlannerSpec, ob: Observed, j: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Noised, inpainted plan [1, H, D] and network index [1] of likelihood level j.

    Level j's noise is drawn from fold_in(kl_key, j), as `likelihood.plan_kl` draws it.
    """
    step = jnp.asarray(spec.config.kl_steps, jnp.int32)[j]
    inpaint = inpaint_for(spec, ob.scored, 0, ob.g, ob.goal_index)
    return likelihood_lib.kl_level(
        spec.model.diffusion.schedule, ob.kl_key, ob.scored[None], step, j, inpaint
    )


def kl_value(
    spec: PlannerSpec, ob: Observed, xt: jax.Array, t: jax.Array, x0_hat: jax.Array
) -> jax.Array:
    """[R] KL of each row (levels) of xt [R, H, D] at t [R] from τ⁰ estimates x0_hat."""
    weights = (~spec.arrays.cmask).astype(jnp.float32)
    if spec.goal_kept:  # the inpainted goal positions are left out, as H−1 is otherwise
        weights = weights * (~goal_mask(spec, ob.goal_index)).astype(jnp.float32)
    sched = spec.model.diffusion.schedule
    return likelihood_lib.step_kl(sched, ob.scored[None], xt, t, x0_hat, weights[None])


def mean_kl(spec: PlannerSpec, kl_sum: jax.Array) -> jax.Array:
    """L_t from the sum of the |I| level KLs (the mean over the levels)."""
    return kl_sum / max(spec.n_levels, 1)


def likelihood(spec: PlannerSpec, params, ob: Observed) -> jax.Array:
    """[] L_t of `ob.scored`: the mean KL over the levels of I, as one batched forward."""
    levels = jnp.arange(spec.n_levels)
    xs, ts = jax.vmap(lambda j: kl_input(spec, ob, j))(levels)  # [K, 1, H, D], [K, 1]
    xs, ts = xs[:, 0], ts[:, 0]
    return mean_kl(spec, kl_value(spec, ob, xs, ts, model_x0(spec, params, xs, ts, kl=True)).sum())


def model_x0(
    spec: PlannerSpec, params, x: jax.Array, t: jax.Array, kl: bool | jax.Array = False
) -> jax.Array:
    """τ⁰ estimates [R, H, D] for rows x [R, H, D] at indices t [R] (one batched forward).

    `kl` marks the rows of a likelihood check: False (none), True (all) or an [R] bool
    mask (a scheduler tick mixing both kinds). Plan rows get the guided estimate; the
    marked rows get the likelihood's model (`kl_guidance`). Where that is the
    conditional pass alone, True runs only that pass, and a mask takes it from the same
    guided forward as the other rows.
    """
    dif = spec.model.diffusion
    cond = spec.arrays.cond
    c = None if cond is None else jnp.tile(cond, (x.shape[0], 1))
    w = spec.config.guidance_w if spec.guided else None
    if spec.kl_guided or not spec.guided or (isinstance(kl, bool) and not kl):
        return denoiser_lib.model_x0(dif, params.denoiser, x, t, c, w)
    if isinstance(kl, bool):  # every row a likelihood row: the conditional pass only
        return denoiser_lib.model_x0(dif, params.denoiser, x, t, c, None)
    return denoiser_lib.model_x0(dif, params.denoiser, x, t, c, w, guided=~jnp.asarray(kl))


def decide(spec: PlannerSpec, params, state: PlannerState, ob: Observed, kl) -> jax.Array:
    """The step's int32 `Decision` given L_t `kl`; thresholds from `params.knobs` if set."""
    return rp.decide(
        spec.config,
        knobs=params.knobs,
        has_plan=state.has_plan,
        exhausted=ob.exhausted,
        kl=kl,
        distance=ob.distance,
        since_scratch=state.since_scratch,
        since_replan=state.since_replan,
        horizon_used=state.since_scratch >= spec.horizon - 1,
    )


def start(spec: PlannerSpec, kind: rp.Decision, state: PlannerState, ob: Observed) -> ReplanStart:
    """Initial iterate of a plan update of `kind` (FUTURE, SCRATCH or PAST).

    The iterate is returned inpainted: the first denoising step reads it as it is.
    """
    config, h, sl = spec.config, spec.horizon, spec.obs_slice
    d = spec.model.config.transition_dim
    zero = jnp.zeros((), jnp.int32)
    table = spec.arrays.tables[int(kind)]
    if kind == rp.Decision.SCRATCH:
        x = jnp.zeros((h, d), jnp.float32).at[0, sl].set(ob.s)
        inpaint = inpaint_for(spec, x, 0, ob.g, new_goal_index(spec, kind, state, ob))
        st = sampling.scratch_start(ob.plan_key, (1, h, d), config.scratch_temperature, inpaint)
        n = config.update_steps(kind)
        return ReplanStart(st.x, jnp.int32(n), inpaint, st.loop_key, zero, table, history(spec))
    if kind == rp.Decision.FUTURE:
        # (s̄_k, s_{k+1}, ..., s_H, s_H, ...): executed states dropped, s̄_k fixed at 0.
        x = rp.shift_plan(ob.plan, state.index).at[0, sl].set(ob.s)
        fixed_until, index, n = zero, zero, config.n_future
    elif kind == rp.Decision.PAST and config.past_shift:
        # Windowed variant: the last p executed states and s̄_k shifted to the start.
        p = jnp.minimum(state.index, config.past_context).astype(jnp.int32)
        x = rp.shift_plan(ob.plan, state.index, p)
        fixed_until, index, n = p, p, config.n_past
    elif kind == rp.Decision.PAST:
        # The paper's past context: every executed state (positions 0..k, observed)
        # fixed in place; only the future part is re-noised and denoised.
        x = ob.plan
        fixed_until, index, n = state.index, state.index, config.n_past
    else:
        raise ValueError(f"No plan update starts for decision {kind!r}.")
    inpaint = inpaint_for(spec, x, fixed_until, ob.g, new_goal_index(spec, kind, state, ob))
    # Noised to paper step `level`, then n denoising steps (`ReplanConfig.repair_depth`):
    # level = n (the paper), or the release's n // 3 + 1 with n steps still run.
    # With a strided sampler, `update_steps` strided steps over the same span.
    level, _ = config.repair_levels(n)
    sched = spec.model.diffusion.schedule
    st = sampling.repair_start(sched, ob.plan_key, x[None], level, config.renoise_scale, inpaint)
    n = config.update_steps(kind)
    return ReplanStart(st.x, jnp.int32(n), inpaint, st.loop_key, index, table, history(spec))


def history(spec: PlannerSpec) -> jax.Array:
    """`ReplanStart.x0_last` before an update's first step: zeros [1, H, D] for a multistep
    sampler, else an empty [0] (nothing carried)."""
    if not spec.config.sampler.multistep:
        return jnp.zeros((0,), jnp.float32)
    return jnp.zeros((1, spec.horizon, spec.model.config.transition_dim), jnp.float32)


def reverse(
    spec: PlannerSpec, rs: ReplanStart, x0_hat: jax.Array, x: jax.Array, r: jax.Array
) -> jax.Array:
    """Update `rs`'s step when r steps remain: x [1, H, D] → [1, H, D] (x0_hat [1, H, D]).

    "ddpm": the ancestral step from network index t = step_index(rs.steps, r); "ddim":
    the DDIM step from t to the table's next lower index (−1, the clean plan, at r = 1);
    "dpmpp_2m": DPM-Solver++(2M) over the same indices, with the previous step's estimate
    `rs.x0_last` at the table's next higher index (none at the update's first step, where
    that entry is not higher: `step_table` pads with the top index).
    """
    config, sched = spec.config, spec.model.diffusion.schedule
    t = step_index(rs.steps, r)
    if config.sampler == Sampler.DDPM:
        return sampling.reverse_step(
            sched, rs.loop_key, x0_hat, x, t, config.temperature, rs.inpaint
        )
    t_prev = jnp.where(r >= 2, step_index(rs.steps, r - 1), -1)
    if config.sampler == Sampler.DPMPP_2M:
        t_last = rs.steps[jnp.minimum(r, rs.steps.shape[0] - 1)]
        return sampling.dpmpp_2m_step(sched, x0_hat, x, t, t_prev, rs.x0_last, t_last, rs.inpaint)
    return sampling.ddim_step(
        sched, rs.loop_key, x0_hat, x, t, t_prev, config.eta, config.temperature, rs.inpaint
    )


def action(spec: PlannerSpec, params, plan: jax.Array, index: jax.Array, obs: jax.Array):
    """[act_dim] action for plan [H, D] at position `index` and observation obs [obs_dim]."""
    mc, h, sl = spec.model.config, spec.horizon, spec.obs_slice
    nxt = jnp.minimum(index + 1, h - 1)
    obs_n, act_n = norms(spec, params)
    if spec.controller == Controller.ACTIONS:
        return act_n.unnormalize(plan[index, : mc.act_dim])
    if spec.controller == Controller.INVERSE_DYNAMICS:
        a = spec.model.inv_apply(
            params.inverse_dynamics, plan[index, sl][None], plan[nxt, sl][None]
        )
        return act_n.unnormalize(a[0])
    # PD tracker of the next waypoint (Diffuser's Maze2D controller):
    # a = (wp_xy − s_xy) + (wp_v − s_v), clipped to the action range. Past the plan's
    # end (an open-loop plan held), the last waypoint at zero velocity, as
    # `scripts/plan_maze2d.py` does.
    wp = obs_n.unnormalize(plan[nxt, sl])
    wp = jnp.where(index >= h - 1, wp.at[2:4].set(0.0), wp)
    a = (wp[:2] - obs[:2]) + (wp[2:4] - obs[2:4])
    return jnp.clip(a, -1.0, 1.0)


def finish(spec: PlannerSpec, params, state: PlannerState, ob: Observed, kl, decision, plan, index):
    """The finish phase: (action [act_dim], next PlannerState, StepInfo).

    Args:
      kl: [] L_t (NaN without a check); decision: [] int32; plan: [H, D] the plan after the
      update; index: [] int32 its position of the current state.
    """
    h = spec.horizon
    replanned = decision != int(rp.Decision.KEEP)
    kl_fw = jnp.where(ob.check, spec.kl_forwards, 0).astype(jnp.int32)
    fw = kl_fw + jnp.asarray(spec.forwards_table)[decision]
    is_scratch = decision == int(rp.Decision.SCRATCH)
    branches = spec.config.branches
    new_state = PlannerState(
        plan=plan,
        index=jnp.minimum(index + 1, h - 1),
        has_plan=jnp.ones((), bool),
        kl=kl,
        since_scratch=jnp.where(is_scratch, 0, state.since_scratch) + 1,
        since_replan=jnp.where(replanned, 0, state.since_replan) + 1,
        forwards=state.forwards + fw,
        counts=state.counts.at[decision].add(1),
        t=state.t + 1,
        key=state.key,
        goal_index=jnp.select(
            [decision == int(b) for b in branches],
            [new_goal_index(spec, b, state, ob) for b in branches],
            state.goal_index,
        ).astype(jnp.int32),
    )
    info = StepInfo(
        decision=decision,
        kl=kl,
        distance=ob.distance,
        forwards=fw,
        plan=plan if spec.log_plans else jnp.zeros((0, 0), jnp.float32),
        index=index,
    )
    return action(spec, params, plan, index, ob.obs), new_state, info
