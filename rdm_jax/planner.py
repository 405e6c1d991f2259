"""A diffusion planner for one (unbatched) environment: pure `init` / `step` and a spec.

At every env step the planner

1. writes the observed state s̄_t into its plan at the current position (and measures the
   state error ‖s̄_t − s_t‖ to the planned state, normalized space);
2. for likelihood methods, computes L_t = mean over I of the KL of the plan that
   `ReplanConfig.kl_context` names (one batched forward; skipped where a scratch plan is
   due anyway: exhausted plan, or the horizon used up with `periodic_scratch`);
3. decides keep / future / scratch / past (`replan.decide`) and applies it with ONE
   `lax.switch` whose branches are the method's plan updates, each a start followed by
   n reverse steps;
4. turns the plan into an action: inverse dynamics on (s_t, s_t+1) (Decision Diffuser),
   the planned action (Diffuser), or a PD tracker of the next waypoint (Maze2D).

The step is the phase machine of `rdm_jax.step` run to completion, over the math of
`rdm_jax.phases`; the batched scheduler ticks the same machine. Plans live in normalized
space, shape [H, D]; the batch dimension of the diffusion calls is 1. Batch over episodes
with `rollout` (vmap / lax.map), not here.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rdm_jax import model as model_lib
from rdm_jax import phases, plan_spec
from rdm_jax import replan as rp
from rdm_jax import step as step_lib
from rdm_jax.enums import Condition, Controller
from rdm_jax.plan_spec import CONTROLLERS, PlannerSpec, resolve_controller  # noqa: F401 (API)
from rdm_jax.plan_state import (  # noqa: F401 (the planner's pytrees, re-exported)
    Observed,
    PlannerState,
    ReplanStart,
    StepInfo,
    StepWork,
    step_index,
)


class Planner(NamedTuple):
    """A planner: a pure `init` / `step` pair (as optax's `GradientTransformation`).

    Built by `make_planner` from a `model.DiffusionModel`; `step` reads a
    `model.PlannerParams` (a checkpoint's `Checkpoint.params`).

    Attributes:
      init: `init(key) -> PlannerState`.
      step: `step(params, state, obs [obs_dim], goal [obs_dim] | None)
        -> (action [act_dim], state, StepInfo)`, with `params` a `model.PlannerParams`
        (its optional `knobs`: traced thresholds/intervals; default `spec.config`).
      spec: the static `plan_spec.PlannerSpec` (model, ReplanConfig, controller, normalizers,
        sizes and costs) that runners, the scheduler and summaries read.
    """

    init: Callable[[jax.Array], PlannerState]
    step: Callable[..., tuple[jax.Array, PlannerState, StepInfo]]
    spec: PlannerSpec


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
    spec = plan_spec.make_spec(
        model, normalizers, config, controller=controller, log_plans=log_plans
    )
    return Planner(
        init=functools.partial(phases.init, spec),
        step=functools.partial(step_lib.run, spec),
        spec=spec,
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
    distribution; `step.context_likelihood`). Episodes run one by one (`lax.map`), so only
    the branches taken cost.

    Args:
      planner: a likelihood method's Planner (`rdm` or `rpdm`).
      obs: [M, obs_dim] start states (e.g. dataset states or env resets).
      key: PRNG key; goals: [M, obs_dim] for goal-conditioned planners.

    Returns:
      [M] KL values (nats per element).
    """
    spec = planner.spec
    if not spec.config.uses_likelihood:
        raise ValueError(
            f"method {spec.config.method!r} computes no likelihood; calibrate with "
            "an 'rdm' or 'rpdm' ReplanConfig."
        )
    mc = spec.model.config
    m = obs.shape[0]
    keys = jax.random.split(key, m)
    goals = jnp.zeros_like(obs) if goals is None else goals

    def one(args):
        s, g, k = args
        goal = g if mc.condition == Condition.GOAL else None
        _, state, _ = planner.step(params, planner.init(k), s, goal)
        planned_next = state.plan[state.index, spec.obs_slice]
        next_obs = planner_obs_unnormalize(planner, planned_next, params)
        return step_lib.context_likelihood(spec, params, state, next_obs, goal)

    return jax.jit(lambda a: jax.lax.map(one, a))((obs, goals, keys))


def planner_obs_unnormalize(planner: Planner, s: jax.Array, params=None) -> jax.Array:
    """Unnormalizes a planned state [obs_dim] with the observation normalizer the planner
    uses for `params`: their traced `normalizers` when set, else the planner's own."""
    traced = phases.traced_normalizers(params)
    norm = planner.spec.obs_norm if traced is None else traced["observations"]
    return norm.unnormalize(s)
