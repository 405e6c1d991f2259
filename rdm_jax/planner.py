"""A diffusion planner for one (unbatched) environment: pure `init` / `step`.

At every env step the planner

1. writes the observed state s̄_t into its plan at the current position (and measures the
   state error ‖s̄_t − s_t‖ to the planned state, normalized space);
2. for likelihood methods, computes L_t = mean over I of the KL of the plan that
   `ReplanConfig.kl_context` names (one batched forward; skipped where a scratch plan is
   due anyway: exhausted plan, or the horizon used up with `periodic_scratch`);
3. decides keep / future / scratch / past (`replan.decide`) and applies it with ONE
   `lax.switch` whose branches are the method's plan updates, each `start` followed by
   `n` × (`model_x0`, `reverse`): the same pieces (`PlannerCore`) the batched scheduler
   runs, so the two cannot drift apart;
4. turns the plan into an action: inverse dynamics on (s_t, s_t+1) (Decision Diffuser),
   the planned action (Diffuser), or a PD tracker of the next waypoint (Maze2D).

Plans live in normalized space, shape [H, D]; the batch dimension of the diffusion calls
is 1. Batch over episodes with `rollout` (vmap / lax.map), not here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rdm_jax import diffusion as diff
from rdm_jax import model as model_lib
from rdm_jax import replan as rp
from rdm_jax import tasks
from rdm_jax.enums import Condition, Controller, GoalTiming, KLContext, Sampler, parse

CONTROLLERS = tuple(c.value for c in Controller)


@struct.dataclass
class PlannerState:
    """Everything the planner carries between env steps (one environment).

    Attributes:
      plan: [H, D] current plan (normalized); executed positions hold observed states.
      index: int32, plan position of the current state.
      has_plan: bool, False until the first plan.
      kl: float32, last plan likelihood L_t (NaN where not computed).
      since_scratch: int32, env steps since the last plan from scratch.
      since_replan: int32, env steps since the last plan update of any kind.
      forwards: int32, cumulative per-sample denoiser forwards (what decisions asked for).
      counts: [4] int32, how often each `Decision` was taken.
      t: int32, env steps taken.
      key: PRNG key of this episode's planner (per-step keys are fold_in(key, t)).
      goal_index: int32, plan position where the plan reaches the goal (H−1 unless
        `ReplanConfig.goal_timing` is "kept"; goal-conditioned planners only).
    """

    plan: jax.Array
    index: jax.Array
    has_plan: jax.Array
    kl: jax.Array
    since_scratch: jax.Array
    since_replan: jax.Array
    forwards: jax.Array
    counts: jax.Array
    t: jax.Array
    key: jax.Array
    goal_index: jax.Array


class StepInfo(NamedTuple):
    """Per-step log of a planner step.

    Attributes:
      decision: int32 `Decision` taken.
      kl: float32 L_t (NaN if not computed this step).
      distance: float32 ‖s̄_t − s_t‖ (normalized; NaN before the first plan).
      forwards: int32 per-sample denoiser forwards spent this step.
      plan: [H, D] the plan after the update (only if `log_plans`, else [0, 0]).
      index: int32 plan position of the current state after the update.
    """

    decision: jax.Array
    kl: jax.Array
    distance: jax.Array
    forwards: jax.Array
    plan: jax.Array
    index: jax.Array


class Observed(NamedTuple):
    """What a planner step derives from the observation before deciding.

    Attributes:
      obs: [obs_dim] raw observation; s: [obs_dim] normalized; g: [obs_dim] normalized goal
        (zeros if none); plan: [H, D] the plan with s written at the current position;
      scored: [H, D] the plan the likelihood scores (`ReplanConfig.kl_context`): `plan`, or
        the remaining plan shifted to start at s;
      distance: ‖s − planned state‖ (NaN before the first plan); exhausted: bool;
      check: bool, the likelihood is computed this step; kl_key, plan_key: this step's keys;
      goal_index: the goal's position in `plan`.
    """

    obs: jax.Array
    s: jax.Array
    g: jax.Array
    plan: jax.Array
    scored: jax.Array
    distance: jax.Array
    exhausted: jax.Array
    check: jax.Array
    kl_key: jax.Array
    plan_key: jax.Array
    goal_index: jax.Array  # [] int32, the goal's position in `plan` (PlannerState's)


class ReplanStart(NamedTuple):
    """The start of a plan update: denoise `x` [1, H, D] for `n` steps with `inpaint`.

    `x` is the iterate the first denoising step reads: the noised plan with the inpainting
    already applied; the steps run at network indices steps[n − 1], …, steps[0]
    (`step_index`; with sampler "ddpm" n − 1, …, 0; a repair's noise level and the top
    index differ with `repair_depth` "release"). `index` is the plan position of the
    current state once the update is done.
    """

    x: jax.Array
    n: jax.Array
    inpaint: diff.Inpaint
    loop_key: jax.Array
    index: jax.Array
    # [L] int32 network indices of the steps, ascending (`ReplanConfig.step_table`).
    steps: jax.Array


def step_index(steps: jax.Array, r: jax.Array) -> jax.Array:
    """[] int32 network index of an update's step when r steps remain (r = n, …, 1)."""
    return steps[jnp.maximum(r - 1, 0)]


class PlannerCore(NamedTuple):
    """The pieces `step` is made of, for runners that batch the network call themselves.

    `step` = observe → (likelihood: kl_input → model_x0 → kl_value) → decide → start →
    n × (model_x0 → reverse) → finish, and a scheduler runs exactly these pieces, with one
    network call per tick (`model_x0`) shared by many episodes. There is one implementation
    of each step: `step` is built from the same functions.

    * `observe(params, state, obs, goal) -> Observed` (reads the optional knobs);
    * `kl_input(ob, j) -> (x [1, H, D], t [1])`: likelihood level j's noised, inpainted plan;
    * `kl_value(ob, x [R, H, D], t [R], x0_hat [R, H, D]) -> [R]` KL of each row;
    * `likelihood(params, ob) -> []` L_t, the three pieces above over all levels at once;
    * `decide(params, state, ob, kl) -> Decision` (reads the optional `params.knobs`);
    * `start(kind, state, ob) -> ReplanStart` (its `x` already inpainted);
    * `model_x0(params, x [R, H, D], t [R], kl=False) -> [R, H, D]` (τ⁰ estimates: guided,
      or the likelihood's model for the rows `kl` marks, `ReplanConfig.kl_guidance`);
    * `reverse(rs, x0_hat [1, H, D], x [1, H, D], r) -> [1, H, D]`: the update's step when
      r steps remain (from network index `step_index(rs.steps, r)`; ancestral, or DDIM to
      the next lower index of the table), with the update's key and inpainting;
    * `finish(params, state, ob, kl, decision, new_plan, index) -> (action, state, info)`.
    """

    observe: Callable
    kl_input: Callable
    kl_value: Callable
    likelihood: Callable
    decide: Callable
    start: Callable
    model_x0: Callable
    reverse: Callable
    finish: Callable


class Planner(NamedTuple):
    """A planner: a pure `init` / `step` pair (as optax's `GradientTransformation`).

    Built by `make_planner` from a `model.DiffusionModel`; `step` reads a
    `model.PlannerParams` (a checkpoint's `Checkpoint.params`). The other fields describe
    the planner (its config, model, normalizer and costs) for runners and summaries.

    Attributes:
      init: `init(key) -> PlannerState`.
      step: `step(params, state, obs [obs_dim], goal [obs_dim] | None)
        -> (action [act_dim], state, StepInfo)`, with `params` a `model.PlannerParams`
        (its optional `knobs`: traced thresholds/intervals; default `replan_config`).
      replan_config: the ReplanConfig.
      model: the model_lib.DiffusionModel.
      kl_forwards: per-sample forwards of one likelihood check (0 if unused): |I| levels ×
        (2 guided, 1 with `kl_guidance` off or no guidance).
      branch_forwards: [n_branches] int forwards of each switch branch, in
        `replan_config.branches` order.
      obs_normalizer: the observation normalizer (plans are in its normalized space).
      core: the step's pieces (`PlannerCore`), for batched schedulers.
    """

    init: Callable[[jax.Array], PlannerState]
    step: Callable[..., tuple[jax.Array, PlannerState, StepInfo]]
    replan_config: rp.ReplanConfig
    model: model_lib.DiffusionModel
    kl_forwards: int
    branch_forwards: np.ndarray
    obs_normalizer: Any = None
    core: PlannerCore | None = None


def resolve_controller(
    controller: Controller | str | None, mc: model_lib.ModelConfig
) -> Controller:
    """The controller to use: `controller`, checked against the model, or the model's own.

    None means the model's own action source: the planned actions of an `include_actions`
    model, else inverse dynamics. The PD tracker is never implied: Maze2D planners name it
    (`"pd"`, as `experiments/configs/maze2d.py` does), and None raises for them.
    """
    if controller is None:
        task = tasks.find(mc.env_name)
        if task is not None and task.controller_required:
            raise ValueError(
                f"A planner for {mc.env_name!r} needs its controller named: expected "
                f"controller='pd' (Diffuser's Maze2D tracker) or one of {CONTROLLERS}."
            )
        return Controller.ACTIONS if mc.include_actions else Controller.INVERSE_DYNAMICS
    controller = parse(Controller, controller, "controller")
    if controller == Controller.ACTIONS and not mc.include_actions:
        raise ValueError("controller='actions' needs a model with include_actions=True.")
    if controller == Controller.INVERSE_DYNAMICS and not mc.use_inverse_dynamics:
        raise ValueError("controller='inverse_dynamics' needs use_inverse_dynamics=True.")
    return controller


def make_planner(
    model: model_lib.DiffusionModel,
    normalizers: dict[str, Any],
    config: rp.ReplanConfig,
    *,
    controller: Controller | str | None = None,
    log_plans: bool = False,
) -> Planner:
    """Builds `init` / `step` for one environment.

    Args:
      model: networks + diffusion (`model_lib.build_model`, or hand-set functions).
      normalizers: {"observations": ..., "actions": ...} fitted on the training data. A
        `params.normalizers` passed to `init`/`step` (`PlannerParams.with_normalizers`)
        takes their place, traced, so one compile serves checkpoints of one architecture.
      config: when/how to replan.
      controller: a `Controller` (or its name); None = the model's own action source
        (`resolve_controller`; Maze2D planners must name theirs).
      log_plans: put the [H, D] plan into every StepInfo (for plots; memory grows with T).

    Returns:
      Planner. Its `step` takes the thresholds and intervals from `params.knobs`
      (`ReplanConfig.knobs()`) when present, so a planner built from `config.structure()`
      serves every config of that structure with one compile; without knobs, from `config`.
    """
    mc = model.config
    config.validate_for(mc.n_diffusion_steps, mc.horizon)
    controller = resolve_controller(controller, mc)
    dif = model.diffusion
    h, d, o, n_obs = mc.horizon, mc.transition_dim, mc.obs_offset, mc.obs_dim
    obs_norm = normalizers["observations"]
    act_norm = normalizers.get("actions")
    if controller != Controller.PD and act_norm is None:
        raise ValueError(f"normalizers must include 'actions' for controller {controller!r}.")

    def norms(params) -> tuple[Any, Any]:
        """(observation, action) normalizers: `params.normalizers` when set, else the built."""
        traced = _traced_normalizers(params)
        if traced is None:
            return obs_norm, act_norm
        if controller != Controller.PD and traced.get("actions") is None:
            raise ValueError(
                f"params.normalizers has keys {sorted(traced)}; controller {controller!r} "
                "needs 'actions' too."
            )
        return traced["observations"], traced.get("actions")

    guided = mc.condition == Condition.RETURNS and config.guidance_w is not None
    w = config.guidance_w if guided else None
    passes = 2 if guided else 1
    # The likelihood check's model (`kl_guidance`): guided as the plans, or the conditional
    # pass alone (one forward per level).
    kl_guided = guided and config.kl_guidance
    kl_passes = 2 if kl_guided else 1
    cmask = model_lib.condition_mask(mc)  # [H, D]
    kl_mask = (~cmask).astype(jnp.float32)
    branches = config.branches
    branch_of = np.zeros(len(rp.Decision), np.int32)
    for i, b in enumerate(branches):
        branch_of[int(b)] = i
    table = rp.forwards_table(config, passes)
    # [L] int32 step tables of each plan update (`ReplanConfig.step_table`).
    tables = {k: jnp.asarray(config.step_table(k)) for k in rp.Decision}
    kl_forwards = len(config.kl_steps) * kl_passes if config.uses_likelihood else 0
    obs_slice = slice(o, o + n_obs)

    cond1 = (
        jnp.full((1, 1), config.target_return, jnp.float32)
        if mc.condition == Condition.RETURNS
        else None
    )

    kept = mc.condition == Condition.GOAL and config.goal_timing == GoalTiming.KEPT
    chan = (jnp.arange(d) >= o) & (jnp.arange(d) < o + n_obs)  # [D] observation channels

    def goal_mask(goal_from: jax.Array | int) -> jax.Array:
        """[H, D] bool: the observation channels of positions >= goal_from."""
        return (jnp.arange(h)[:, None] >= goal_from) & chan[None, :]

    def inpaint_for(x: jax.Array, fixed_until: jax.Array | int, goal: jax.Array, goal_from=h - 1):
        """Inpaint [1, H, D]: obs channels of positions <= fixed_until, and the goal at
        positions >= goal_from (H−1 unless `goal_timing` is "kept")."""
        pos = jnp.arange(h)[:, None]
        mask = (pos <= fixed_until) & chan[None, :]
        values = x
        if mc.condition == Condition.GOAL:
            if kept:
                at_goal = goal_mask(goal_from)
                values = jnp.where(at_goal, jnp.zeros_like(x).at[:, obs_slice].set(goal), x)
                mask = mask | at_goal
            else:
                values = values.at[h - 1, obs_slice].set(goal)
                mask = mask | cmask
        return diff.Inpaint(values=values[None], mask=mask[None])

    def new_goal_index(kind, state: PlannerState) -> jax.Array:
        """[] int32: the goal's position in the plan that update `kind` makes.

        "end": H−1. "kept": the current plan's arrival, shifted as the update shifts the
        plan, no earlier than `min_goal_steps` after the new plan's current position (a
        first plan: H−1).
        """
        if not kept or kind == rp.Decision.KEEP:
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
        return jnp.where(state.has_plan, at, h - 1).astype(jnp.int32)

    def init(key: jax.Array) -> PlannerState:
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

    def observe(params, state: PlannerState, obs: jax.Array, goal: jax.Array | None) -> Observed:
        if obs.shape != (n_obs,):
            raise ValueError(f"obs has shape {obs.shape}; expected ({n_obs},) (one env).")
        if mc.condition == Condition.GOAL and goal is None:
            raise ValueError("This planner is goal-conditioned: pass goal [obs_dim].")
        obs_n, _ = norms(params)
        s = obs_n.normalize(obs.astype(jnp.float32))  # [obs]
        g = jnp.zeros_like(s) if goal is None else obs_n.normalize(goal.astype(jnp.float32))
        kl_key, plan_key = jax.random.split(jax.random.fold_in(state.key, state.t))
        planned = state.plan[state.index, obs_slice]
        exhausted = state.index >= h - 1
        plan = state.plan.at[state.index, obs_slice].set(s)
        if not config.replan_when_exhausted:
            # Open loop past the plan's end: the last waypoint stays the tracker's target.
            plan = jnp.where(exhausted & state.has_plan, state.plan, plan)
        return Observed(
            obs=obs.astype(jnp.float32),
            s=s,
            g=g,
            plan=plan,
            scored=scored_plan(plan, state.index, s),
            distance=jnp.where(state.has_plan, jnp.linalg.norm(s - planned), jnp.nan),
            exhausted=exhausted,
            # No check where a scratch plan is due anyway (Algorithm 1 checks only then).
            check=state.has_plan
            & ~exhausted
            & ~periodic_due(params, state)
            & config.uses_likelihood,
            kl_key=kl_key,
            plan_key=plan_key,
            goal_index=state.goal_index,
        )

    def scored_plan(plan: jax.Array, index: jax.Array, s: jax.Array) -> jax.Array:
        """[H, D] the plan the likelihood scores (`config.kl_context`)."""
        if config.kl_context == KLContext.REMAINING:
            return rp.shift_plan(plan, index).at[0, obs_slice].set(s)
        return plan

    def kl_input(ob: Observed, j: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Noised, inpainted plan [1, H, D] and network index [1] of likelihood level j.

        Level j's noise is drawn from fold_in(kl_key, j), as `diffusion.plan_kl` draws it.
        """
        step = jnp.asarray(config.kl_steps, jnp.int32)[j]
        inpaint = inpaint_for(ob.scored, 0, ob.g, ob.goal_index)
        return diff.kl_level(dif.schedule, ob.kl_key, ob.scored[None], step, j, inpaint)

    def kl_value(ob: Observed, xt: jax.Array, t: jax.Array, x0_hat: jax.Array) -> jax.Array:
        """[R] KL of each row (levels) from the model's τ⁰ estimates x0_hat [R, H, D]."""
        weights = kl_mask
        if kept:  # the inpainted goal positions are left out, as position H−1 is otherwise
            weights = kl_mask * (~goal_mask(ob.goal_index)).astype(jnp.float32)
        return diff.step_kl(dif.schedule, ob.scored[None], xt, t, x0_hat, weights[None])

    def likelihood(params, ob: Observed) -> jax.Array:
        """L_t: the mean KL over the levels of I, all levels as one batched forward."""
        levels = jnp.arange(len(config.kl_steps))
        xs, ts = jax.vmap(lambda j: kl_input(ob, j))(levels)  # [K, 1, H, D], [K, 1]
        xs, ts = xs[:, 0], ts[:, 0]
        return kl_value(ob, xs, ts, model_x0(params, xs, ts, kl=True)).mean()

    def periodic_due(params, state: PlannerState) -> jax.Array:
        """bool: periodic scratch is on and H − 1 steps have passed since the last one."""
        knobs = params.knobs
        on = config.periodic if knobs is None else knobs.periodic_scratch
        return on & (state.since_scratch >= h - 1)

    def decide(params, state: PlannerState, ob: Observed, kl: jax.Array) -> jax.Array:
        """The step's `Decision`; thresholds/intervals from `params.knobs` if set."""
        return rp.decide(
            config,
            knobs=params.knobs,
            has_plan=state.has_plan,
            exhausted=ob.exhausted,
            kl=kl,
            distance=ob.distance,
            since_scratch=state.since_scratch,
            since_replan=state.since_replan,
            horizon_used=state.since_scratch >= h - 1,
        )

    def start(kind: rp.Decision, state: PlannerState, ob: Observed) -> ReplanStart:
        """Initial iterate of a plan update of `kind` (FUTURE, SCRATCH or PAST).

        The iterate is returned inpainted: the first denoising step reads it as it is.
        """
        zero = jnp.zeros((), jnp.int32)
        if kind == rp.Decision.SCRATCH:
            x = jnp.zeros((h, d), jnp.float32).at[0, obs_slice].set(ob.s)
            inpaint = inpaint_for(x, 0, ob.g, new_goal_index(kind, state))
            st = diff.scratch_start(ob.plan_key, (1, h, d), config.scratch_temperature, inpaint)
            n = config.update_steps(kind)
            return ReplanStart(st.x, jnp.int32(n), inpaint, st.loop_key, zero, tables[kind])
        if kind == rp.Decision.FUTURE:
            # (s̄_k, s_{k+1}, ..., s_H, s_H, ...): executed states dropped, s̄_k fixed at 0.
            x = rp.shift_plan(ob.plan, state.index).at[0, obs_slice].set(ob.s)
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
        inpaint = inpaint_for(x, fixed_until, ob.g, new_goal_index(kind, state))
        # Noised to paper step `level`, then n denoising steps (`ReplanConfig.repair_depth`):
        # level = n (the paper), or the release's n // 3 + 1 with n steps still run.
        # With sampler "ddim", `update_steps` strided steps over the same span.
        level, _ = config.repair_levels(n)
        st = diff.repair_start(
            dif.schedule, ob.plan_key, x[None], level, config.renoise_scale, inpaint
        )
        n = config.update_steps(kind)
        return ReplanStart(st.x, jnp.int32(n), inpaint, st.loop_key, index, tables[kind])

    def reverse(rs: ReplanStart, x0_hat: jax.Array, x: jax.Array, r: jax.Array) -> jax.Array:
        """Update `rs`'s step when r steps remain: [1, H, D] → [1, H, D].

        "ddpm": the ancestral step from network index t = step_index(rs.steps, r); "ddim":
        the DDIM step from t to the table's next lower index (−1, the clean plan, at r = 1).
        """
        t = step_index(rs.steps, r)
        if config.sampler == Sampler.DDPM:
            return diff.reverse_step(
                dif.schedule, rs.loop_key, x0_hat, x, t, config.temperature, rs.inpaint
            )
        t_prev = jnp.where(r >= 2, step_index(rs.steps, r - 1), -1)
        return diff.ddim_step(
            dif.schedule,
            rs.loop_key,
            x0_hat,
            x,
            t,
            t_prev,
            config.eta,
            config.temperature,
            rs.inpaint,
        )

    def run_update(params, rs: ReplanStart) -> jax.Array:
        """Denoises `rs.x` for `rs.n` steps (network indices steps[n−1] … steps[0])."""

        def body(i, x):
            r = rs.n - i
            t = step_index(rs.steps, r)
            return reverse(rs, model_x0(params, x, t[None]), x, r)

        return jax.lax.fori_loop(0, rs.n, body, rs.x)

    def model_x0(params, x: jax.Array, t: jax.Array, kl: bool | jax.Array = False) -> jax.Array:
        """τ⁰ estimates for rows x [R, H, D] at indices t [R] (one batched forward).

        `kl` marks the rows of a likelihood check: False (none), True (all) or an [R] bool
        mask (a scheduler tick mixing both kinds). Plan rows get the guided estimate; the
        marked rows get the likelihood's model (`kl_guidance`). Where that is the
        conditional pass alone, True runs only that pass, and a mask takes it from the same
        guided forward as the other rows.
        """
        c = None if cond1 is None else jnp.tile(cond1, (x.shape[0], 1))
        if kl_guided or not guided or (isinstance(kl, bool) and not kl):
            return diff.model_x0(dif, params.denoiser, x, t, c, w)
        if isinstance(kl, bool):  # every row a likelihood row: the conditional pass only
            return diff.model_x0(dif, params.denoiser, x, t, c, None)
        return diff.model_x0(dif, params.denoiser, x, t, c, w, guided=~jnp.asarray(kl))

    def finish(params, state: PlannerState, ob: Observed, kl, decision, new_plan, index):
        action = _action(new_plan, index, ob.obs, params)
        replanned = decision != int(rp.Decision.KEEP)
        kl_fw = jnp.where(ob.check, kl_forwards, 0).astype(jnp.int32)
        fw = kl_fw + jnp.asarray(table)[decision]
        is_scratch = decision == int(rp.Decision.SCRATCH)
        new_state = PlannerState(
            plan=new_plan,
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
                [new_goal_index(b, state) for b in branches],
                state.goal_index,
            ).astype(jnp.int32),
        )
        info = StepInfo(
            decision=decision,
            kl=kl,
            distance=ob.distance,
            forwards=fw,
            plan=new_plan if log_plans else jnp.zeros((0, 0), jnp.float32),
            index=index,
        )
        return action, new_state, info

    def step(params, state: PlannerState, obs: jax.Array, goal: jax.Array | None = None):
        ob = observe(params, state, obs, goal)
        kl = jnp.full((), jnp.nan, jnp.float32)
        if config.uses_likelihood:
            kl = jax.lax.cond(
                ob.check, lambda: likelihood(params, ob), lambda: jnp.float32(jnp.nan)
            )
        decision = decide(params, state, ob, kl)

        def keep(_):
            return ob.plan, state.index

        def update(kind):
            def run(_):
                rs = start(kind, state, ob)
                return run_update(params, rs)[0], rs.index

            return run

        fns = [keep if b == rp.Decision.KEEP else update(b) for b in branches]
        new_plan, index = jax.lax.switch(jnp.asarray(branch_of)[decision], fns, None)
        return finish(params, state, ob, kl, decision, new_plan, index)

    def _action(plan: jax.Array, index: jax.Array, obs: jax.Array, params) -> jax.Array:
        nxt = jnp.minimum(index + 1, h - 1)
        obs_n, act_n = norms(params)
        if controller == Controller.ACTIONS:
            return act_n.unnormalize(plan[index, : mc.act_dim])
        if controller == Controller.INVERSE_DYNAMICS:
            a = model.inv_apply(
                params.inverse_dynamics, plan[index, obs_slice][None], plan[nxt, obs_slice][None]
            )
            return act_n.unnormalize(a[0])
        # PD tracker of the next waypoint (Diffuser's Maze2D controller):
        # a = (wp_xy − s_xy) + (wp_v − s_v), clipped to the action range. Past the plan's
        # end (an open-loop plan held), the last waypoint at zero velocity, as
        # `scripts/plan_maze2d.py` does.
        wp = obs_n.unnormalize(plan[nxt, obs_slice])
        wp = jnp.where(index >= h - 1, wp.at[2:4].set(0.0), wp)
        a = (wp[:2] - obs[:2]) + (wp[2:4] - obs[2:4])
        return jnp.clip(a, -1.0, 1.0)

    return Planner(
        init=init,
        step=step,
        replan_config=config,
        model=model,
        kl_forwards=kl_forwards,
        branch_forwards=np.array([table[int(b)] for b in branches], np.int32),
        obs_normalizer=obs_norm,
        core=PlannerCore(
            observe=observe,
            kl_input=kl_input,
            kl_value=kl_value,
            likelihood=likelihood,
            decide=decide,
            start=start,
            model_x0=model_x0,
            reverse=reverse,
            finish=finish,
        ),
    )


def fresh_plan_kl(
    planner: Planner,
    params,
    obs: jax.Array,
    key: jax.Array,
    goals: jax.Array | None = None,
) -> jax.Array:
    """Plan likelihoods L_1 of fresh plans whose first step went exactly as planned.

    For each start state: plan from scratch, then observe exactly the planned next state
    and compute the KL the planner would use to decide (the "nothing went wrong"
    distribution). Episodes run one by one (`lax.map`), so only the branches taken cost.

    Args:
      planner: a likelihood method's Planner (`rdm` or `rpdm`).
      obs: [M, obs_dim] start states (e.g. dataset states or env resets).
      key: PRNG key; goals: [M, obs_dim] for goal-conditioned planners.

    Returns:
      [M] KL values (nats per element).
    """
    if not planner.replan_config.uses_likelihood:
        raise ValueError(
            f"method {planner.replan_config.method!r} computes no likelihood; calibrate with "
            "an 'rdm' or 'rpdm' ReplanConfig."
        )
    mc = planner.model.config
    o, n = mc.obs_offset, mc.obs_dim
    m = obs.shape[0]
    keys = jax.random.split(key, m)
    goals = jnp.zeros_like(obs) if goals is None else goals

    def one(args):
        s, g, k = args
        goal = g if mc.condition == Condition.GOAL else None
        _, state, _ = planner.step(params, planner.init(k), s, goal)
        planned_next = state.plan[state.index, o : o + n]
        next_obs = planner_obs_unnormalize(planner, planned_next, params)
        _, _, info = planner.step(params, state, next_obs, goal)
        return info.kl

    return jax.jit(lambda a: jax.lax.map(one, a))((obs, goals, keys))


def _traced_normalizers(params) -> dict[str, Any] | None:
    """`params.normalizers` (`PlannerParams.with_normalizers`), or None when unset."""
    return getattr(params, "normalizers", None)  # hand-set params may be plain dicts


def planner_obs_unnormalize(planner: Planner, s: jax.Array, params=None) -> jax.Array:
    """Unnormalizes a planned state [obs_dim] with the observation normalizer the planner
    uses for `params`: their traced `normalizers` when set, else the planner's own."""
    traced = _traced_normalizers(params)
    norm = planner.obs_normalizer if traced is None else traced["observations"]
    return norm.unnormalize(s)
