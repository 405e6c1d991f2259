"""The named pytrees a planner step carries and returns (one unbatched environment).

* `PlannerState`: what the planner carries between env steps;
* `Observed`: what a step derives from the observation before it decides;
* `ReplanStart`: a plan update in progress (its denoising iterate and steps left);
* `StepWork`: a step in progress, the state of the phase machine (`rdm_jax.step`);
* `StepInfo`: the per-step log a finished step returns.

Plans live in normalized space, shape [H, D].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rdm_jax import schedule as schedule_lib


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
      goal_index: the goal's position in `plan`; goal_distance: ‖obs − goal‖ in raw units
        (NaN without a goal).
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
    goal_distance: jax.Array  # [] raw ‖obs − goal‖ (NaN without a goal)


class ReplanStart(NamedTuple):
    """A plan update: denoise `x` [1, H, D] for `n` more steps with `inpaint`.

    As a start (`phases.start`), `x` is the iterate the first denoising step reads: the
    noised plan with the inpainting already applied, and `n` the update's reverse steps;
    the steps run at network indices steps[n − 1], …, steps[0] (`step_index`; with sampler
    "ddpm" n − 1, …, 0; a repair's noise level and the top index differ with
    `repair_depth` "release"). In progress (`StepWork.update`), `x` is the current iterate
    and `n` the steps left. `index` is the plan position of the current state once the
    update is done. `x0_last` is the previous step's τ⁰ estimate [1, H, D] for a multistep
    sampler (`Sampler.multistep`: "dpmpp_2m"; zeros before the first step), else [0].
    """

    x: jax.Array
    n: jax.Array
    inpaint: schedule_lib.Inpaint
    loop_key: jax.Array
    index: jax.Array
    # [L] int32 network indices of the steps, ascending (`ReplanConfig.step_table`).
    steps: jax.Array
    x0_last: jax.Array


def step_index(steps: jax.Array, r: jax.Array) -> jax.Array:
    """[] int32 network index of an update's step when r steps remain (r = n, …, 1).

    Args:
      steps: [L] int32 the update's step table (`ReplanStart.steps`); r: [] int32.
    """
    return steps[jnp.maximum(r - 1, 0)]


class StepWork(NamedTuple):
    """A planner step in progress: the state of the phase machine (`rdm_jax.step`).

    A step is observe → (likelihood levels) → decide → (reverse steps) → finish. `phase`
    names the unit of work next: `StepPhase.KL` (likelihood level `kl_j`), `DENOISE` (a
    reverse step of `update`) or `DONE` (the step can finish).

    Attributes:
      state: the `PlannerState` the step started from.
      ob: the step's `Observed`.
      phase: int32 `enums.StepPhase`.
      kl_j: int32 next likelihood level (0 … |I|).
      kl_acc: float32 sum of the KLs of the levels done.
      kl: float32 L_t (NaN until the check is done, or without a check).
      decision: int32 `Decision` (meaningful once phase is DENOISE or DONE).
      update: the plan update of a DENOISE step (`ReplanStart`; `n` = reverse steps left).
    """

    state: PlannerState
    ob: Observed
    phase: jax.Array
    kl_j: jax.Array
    kl_acc: jax.Array
    kl: jax.Array
    decision: jax.Array
    update: ReplanStart
