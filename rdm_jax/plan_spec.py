"""A planner's static description: `PlannerSpec` (model, config, controller, normalizers).

`make_spec` checks the pieces against each other; every phase function (`rdm_jax.phases`)
takes the spec first, and runners read its sizes and costs.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from rdm_jax import model as model_lib
from rdm_jax import replan as rp
from rdm_jax import tasks
from rdm_jax.enums import Condition, Controller, GoalTiming, parse

CONTROLLERS = tuple(c.value for c in Controller)


class SpecArrays(NamedTuple):
    """A spec's constant arrays, made once when the spec is (outside any trace).

    Attributes:
      cond: [1, 1] float32 the returns condition (`config.target_return`), or None.
      tables: per `Decision` (by index) the [L] int32 step table (`config.step_table`).
      cmask: [H, D] bool the inpainted entries (`model.condition_mask`).
    """

    cond: Any
    tables: tuple
    cmask: Any


def spec_arrays(model: model_lib.DiffusionModel, config: rp.ReplanConfig) -> SpecArrays:
    """The `SpecArrays` of a model and config."""
    mc = model.config
    cond = None
    if mc.condition == Condition.RETURNS:
        cond = jnp.full((1, 1), config.target_return, jnp.float32)
    ac = np.asarray(model.diffusion.schedule.alphas_cumprod)
    tables = tuple(jnp.asarray(config.step_table(k, ac)) for k in rp.Decision)
    return SpecArrays(cond, tables, model_lib.condition_mask(mc))


@dataclasses.dataclass(frozen=True, eq=False)
class PlannerSpec:
    """What a planner is, statically: its model, config, controller and normalizers.

    Built by `make_spec` (checked there); every phase function takes it first. Runners read
    its sizes and costs (`horizon`, `kl_forwards`, `branch_forwards`, ...).

    Attributes:
      model: the `model.DiffusionModel` (networks and diffusion).
      config: the `replan.ReplanConfig` (when and how to replan).
      controller: the `Controller` that turns a plan into an action.
      log_plans: put the [H, D] plan into every `StepInfo`.
      obs_norm, act_norm: the built normalizers (`params.normalizers` take their place when
        set); act_norm is None for the PD controller without action normalizer.
      arrays: the constant arrays (`SpecArrays`; None: made from model and config here).
    """

    def __post_init__(self):
        if self.arrays is None:
            object.__setattr__(self, "arrays", spec_arrays(self.model, self.config))

    model: model_lib.DiffusionModel
    config: rp.ReplanConfig
    controller: Controller
    log_plans: bool
    obs_norm: Any
    act_norm: Any = None
    arrays: SpecArrays | None = None

    @property
    def horizon(self) -> int:
        """H, plan positions."""
        return self.model.config.horizon

    @property
    def obs_slice(self) -> slice:
        """The observation channels of a plan row [D]."""
        mc = self.model.config
        return slice(mc.obs_offset, mc.obs_offset + mc.obs_dim)

    @property
    def guided(self) -> bool:
        """Plans use classifier-free guidance (returns condition and a guidance weight)."""
        return (
            self.model.config.condition == Condition.RETURNS and self.config.guidance_w is not None
        )

    @property
    def passes(self) -> int:
        """Per-sample forwards of one plan row: 2 with guidance, else 1."""
        return 2 if self.guided else 1

    @property
    def kl_guided(self) -> bool:
        """The likelihood's model is the guided one (`kl_guidance`), not the conditional."""
        return self.guided and self.config.kl_guidance

    @property
    def kl_passes(self) -> int:
        """Per-sample forwards of one likelihood row: 2 when `kl_guided`, else 1."""
        return 2 if self.kl_guided else 1

    @property
    def n_levels(self) -> int:
        """|I|, the likelihood levels of a check."""
        return len(self.config.kl_steps)

    @property
    def check_forwards(self) -> int:
        """Per-sample forwards of one likelihood check: |I| × `kl_passes`."""
        return self.n_levels * self.kl_passes

    @property
    def kl_forwards(self) -> int:
        """Per-sample forwards of the method's check (`check_forwards`; 0 if it has none)."""
        return self.check_forwards if self.config.uses_likelihood else 0

    @property
    def forwards_table(self) -> np.ndarray:
        """[4] int32 forwards of each `Decision`'s plan update (index = decision)."""
        return rp.forwards_table(self.config, self.passes)

    @property
    def branch_forwards(self) -> np.ndarray:
        """[n_branches] int32 forwards of each branch, in `config.branches` order."""
        table = self.forwards_table
        return np.array([table[int(b)] for b in self.config.branches], np.int32)

    @property
    def updates(self) -> tuple[rp.Decision, ...]:
        """The method's plan updates (its branches other than KEEP)."""
        return tuple(b for b in self.config.branches if b != rp.Decision.KEEP)

    @property
    def goal_kept(self) -> bool:
        """A goal-conditioned planner with `goal_timing` "kept"."""
        mc = self.model.config
        return mc.condition == Condition.GOAL and self.config.goal_timing == GoalTiming.KEPT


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


def make_spec(
    model: model_lib.DiffusionModel,
    normalizers: dict[str, Any],
    config: rp.ReplanConfig,
    *,
    controller: Controller | str | None = None,
    log_plans: bool = False,
) -> PlannerSpec:
    """A checked `PlannerSpec` (arguments as `planner.make_planner`'s)."""
    mc = model.config
    config.validate_for(mc.n_diffusion_steps, mc.horizon)
    controller = resolve_controller(controller, mc)
    act_norm = normalizers.get("actions")
    if controller != Controller.PD and act_norm is None:
        raise ValueError(f"normalizers must include 'actions' for controller {controller!r}.")
    return PlannerSpec(model, config, controller, log_plans, normalizers["observations"], act_norm)
