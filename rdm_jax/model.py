"""The diffusion model: its typed config, networks + schedule, and typed parameters.

A `ModelConfig` is everything needed to rebuild the networks of a checkpoint. It is a
frozen dataclass (the library boundary); experiment scripts convert their
`ml_collections` configs to it with `ModelConfig.from_dict`.

Trajectory layout: `[batch, horizon, transition_dim]` where the channels are
`concat(actions, observations)` when `include_actions` (Diffuser) and `observations`
otherwise (Decision Diffuser, which gets actions from the inverse-dynamics model).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import serialization, struct

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import networks
from rdm_jax import schedule as schedule_lib
from rdm_jax.enums import Architecture, Condition, parse

CONDITIONS = tuple(c.value for c in Condition)
# ModelConfig.matmul_dtype -> the networks' matmul_dtype (None: float32 matmuls).
MATMUL_DTYPES = {"float32": None, "bfloat16": jnp.bfloat16}
ARCHITECTURES = tuple(a.value for a in Architecture)


def dataclass_from_dict(cls, d: dict[str, Any]):
    """`cls(**d)` for a dataclass, with a ValueError naming any unknown key."""
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(
            f"Unknown {cls.__name__} keys {unknown}; expected a subset of {sorted(fields)}."
        )
    return cls(**d)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture and diffusion settings of a planner (saved in every checkpoint)."""

    env_name: str  # env the model plans for, e.g. "hopper" or "maze2d-umaze".
    obs_dim: int  # observation size of that env.
    act_dim: int  # action size of that env.
    horizon: int = 64  # plan length H (must divide by 2**(len(dim_mults)-1)).
    n_diffusion_steps: int = 200  # N.
    predict_epsilon: bool = True  # True: ε-prediction (DD); False: τ⁰-prediction (Diffuser).
    clip_denoised: bool = True  # clip predicted τ⁰ to [-1, 1] (normalized space).
    include_actions: bool = False  # plan actions too (Diffuser) or states only (DD).
    dim: int = 32  # U-Net base channels.
    dim_mults: tuple[int, ...] = (1, 2, 4, 8)  # channel multipliers per U-Net level.
    # What the plan is conditioned on besides the current state (always inpainted at
    # position 0): "none"; "returns" (DD: a returns embedding with classifier-free
    # guidance); "goal" (Diffuser Maze2D: the goal state inpainted at the last position).
    condition: Condition = Condition.NONE
    use_inverse_dynamics: bool = True  # train an inverse-dynamics model (s_t, s_t+1) -> a_t.
    inv_hidden_dim: int = 256  # hidden width of the inverse-dynamics MLP.
    # Denoiser: "unet" (Diffuser's temporal U-Net: dim, dim_mults) or "mlp"
    # (networks.TrajectoryMLP over the flattened plan: dim = embedding width, mlp_width,
    # mlp_depth; dim_mults unused).
    architecture: Architecture = Architecture.UNET
    mlp_width: int = 512  # hidden width of the MLP denoiser's residual blocks.
    mlp_depth: int = 3  # residual blocks of the MLP denoiser.
    # Operand precision of the denoiser's big matmuls (the U-Net's convolutions; the MLP's
    # input, residual-block and output layers): "float32", or "bfloat16" (operands rounded
    # to bf16, sums in f32; everything else stays f32). A run-time choice, not part of the
    # weights: a float32-trained checkpoint samples with either (BUILD_NOTES.md).
    matmul_dtype: str = "float32"

    def __post_init__(self):
        object.__setattr__(self, "dim_mults", tuple(int(m) for m in self.dim_mults))
        object.__setattr__(self, "condition", parse(Condition, self.condition, "condition"))
        arch = parse(Architecture, self.architecture, "architecture")
        object.__setattr__(self, "architecture", arch)
        for name in ("obs_dim", "act_dim", "horizon", "n_diffusion_steps", "dim"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer; got {v!r}.")
        if not self.include_actions and not self.use_inverse_dynamics:
            raise ValueError(
                "A states-only planner (include_actions=False) needs use_inverse_dynamics=True "
                "to produce actions."
            )
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(
                f"matmul_dtype {self.matmul_dtype!r}; expected one of {sorted(MATMUL_DTYPES)}."
            )
        if self.architecture == Architecture.UNET:
            networks.check_horizon(self.horizon, self.dim_mults)

    @property
    def transition_dim(self) -> int:
        """Channels D of a planned trajectory."""
        return self.obs_dim + (self.act_dim if self.include_actions else 0)

    @property
    def obs_offset(self) -> int:
        """First channel of the observation inside a trajectory."""
        return self.act_dim if self.include_actions else 0

    @property
    def cond_dim(self) -> int:
        """Size of the condition vector fed to the U-Net (0 = unconditional)."""
        return 1 if self.condition == Condition.RETURNS else 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-serializable dict."""
        d = dataclasses.asdict(self)
        d["dim_mults"] = list(self.dim_mults)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of `to_dict`; unknown keys are an error (they name the bad key)."""
        return dataclass_from_dict(cls, d)


@struct.dataclass
class DiffusionModel:
    """The diffusion model: networks bound to their diffusion schedule (a pytree).

    Not a planner: `planner.make_planner` builds one from this; `build_model` makes this
    from a `ModelConfig`.

    Attributes:
      config: the ModelConfig (static).
      diffusion: `Diffusion` whose apply_fn takes the denoiser's variables.
      inv_apply: `(inv_variables, s_t [B, obs], s_next [B, obs]) -> a [B, act]` or None.
    """

    config: ModelConfig = struct.field(pytree_node=False)
    diffusion: denoiser_lib.Diffusion
    inv_apply: Any = struct.field(pytree_node=False, default=None)


@struct.dataclass
class PlannerParams:
    """The parameters a planner reads (a pytree): trained weights and optional knobs.

    Attributes:
      denoiser: the denoiser's flax variables (`{"params": ...}`).
      inverse_dynamics: the inverse-dynamics model's variables (`{}` when the model has none).
      knobs: `replan_config.ReplanKnobs` or None. When set, the planner takes its thresholds and
        intervals from these traced values instead of its `ReplanConfig`, so settings of one
        structure share one compile. Not trained and never saved in checkpoints.
      normalizers: `{"observations": ..., "actions": ...}` (normalizer pytrees) or None.
        When set, the planner normalizes with these traced values instead of the
        normalizers it was built with, so checkpoints of one architecture share one
        compiled runner. Not trained and never saved with the parameters (checkpoints store
        them apart).
    """

    denoiser: Any
    inverse_dynamics: Any = struct.field(default_factory=dict)
    knobs: Any = None
    normalizers: Any = None

    def with_knobs(self, knobs: Any) -> PlannerParams:
        """A copy whose planner step reads `knobs` (`ReplanConfig.knobs()`, or None)."""
        return self.replace(knobs=knobs)

    def with_normalizers(self, normalizers: dict[str, Any] | None) -> PlannerParams:
        """A copy whose planner step normalizes with `normalizers` (traced), or None."""
        return self.replace(normalizers=normalizers)

    @classmethod
    def from_state_dict(cls, d: dict[str, Any]) -> PlannerParams:
        """From the checkpoint layout `{"denoiser": ..., "inverse_dynamics": ...}`."""
        unknown = sorted(set(d) - {"denoiser", "inverse_dynamics"})
        if "denoiser" not in d or unknown:
            raise ValueError(
                f"Planner parameters have keys {sorted(d)}; expected 'denoiser' and "
                "optionally 'inverse_dynamics'."
            )
        return cls(denoiser=d["denoiser"], inverse_dynamics=d.get("inverse_dynamics") or {})


def _params_to_state_dict(p: PlannerParams) -> dict[str, Any]:
    # The checkpoint layout: the two networks only (knobs and normalizers are not weights).
    return {
        "denoiser": serialization.to_state_dict(p.denoiser),
        "inverse_dynamics": serialization.to_state_dict(p.inverse_dynamics),
    }


def _params_from_state_dict(target: PlannerParams, d: dict[str, Any]) -> PlannerParams:
    return target.replace(
        denoiser=serialization.from_state_dict(target.denoiser, d["denoiser"], name="denoiser"),
        inverse_dynamics=serialization.from_state_dict(
            target.inverse_dynamics, d.get("inverse_dynamics") or {}, name="inverse_dynamics"
        ),
    )


serialization.register_serialization_state(
    PlannerParams, _params_to_state_dict, _params_from_state_dict, override=True
)


def condition_mask(config: ModelConfig) -> jax.Array:
    """[H, D] bool: the trajectory entries fixed by inpainting during training and planning.

    The observation channels at position 0 (the current state) and, for goal-conditioned
    planners, at position H-1 (the goal).
    """
    h, d, o = config.horizon, config.transition_dim, config.obs_offset
    mask = jnp.zeros((h, d), bool).at[0, o : o + config.obs_dim].set(True)
    if config.condition == Condition.GOAL:
        mask = mask.at[h - 1, o : o + config.obs_dim].set(True)
    return mask


def _denoiser(config: ModelConfig) -> networks.TemporalUnet | networks.TrajectoryMLP:
    """The denoiser network of `config.architecture`."""
    if config.architecture == Architecture.MLP:
        return networks.TrajectoryMLP(
            horizon=config.horizon,
            transition_dim=config.transition_dim,
            dim=config.dim,
            width=config.mlp_width,
            depth=config.mlp_depth,
            cond_dim=config.cond_dim,
            matmul_dtype=MATMUL_DTYPES[config.matmul_dtype],
        )
    return networks.TemporalUnet(
        horizon=config.horizon,
        transition_dim=config.transition_dim,
        dim=config.dim,
        dim_mults=config.dim_mults,
        cond_dim=config.cond_dim,
        matmul_dtype=MATMUL_DTYPES[config.matmul_dtype],
    )


def build_model(config: ModelConfig) -> DiffusionModel:
    """Constructs the U-Net, inverse-dynamics model and schedule described by `config`."""
    net = _denoiser(config)
    diffusion = denoiser_lib.Diffusion(
        schedule=schedule_lib.cosine_schedule(config.n_diffusion_steps),
        apply_fn=net.apply,
        predict_epsilon=config.predict_epsilon,
        clip_value=1.0 if config.clip_denoised else None,
    )
    inv_apply = None
    if config.use_inverse_dynamics:
        inv = networks.InverseDynamics(action_dim=config.act_dim, hidden_dim=config.inv_hidden_dim)
        inv_apply = inv.apply
    return DiffusionModel(config=config, diffusion=diffusion, inv_apply=inv_apply)


def init_params(config: ModelConfig, key: jax.Array) -> PlannerParams:
    """Initial parameters of the denoiser and (if used) the inverse-dynamics model.

    Runs one compiled program per config (built on first use, then reused): flax's eager
    `init` of a U-Net dispatches each op on its own, about 12 s of small compiles on a CPU
    core for the README's tiny planner. Callable under `jit` / `eval_shape` as well.
    """
    return _compiled_init(config)(key)


@functools.lru_cache(maxsize=16)
def _compiled_init(config: ModelConfig):
    """`jit(_init_params(config, ·))` for one (frozen, hashable) config."""
    return jax.jit(functools.partial(_init_params, config))


def _init_params(config: ModelConfig, key: jax.Array) -> PlannerParams:
    """`init_params` traced: the networks' flax `init` on zero inputs of the config's shapes."""
    net_key, inv_key = jax.random.split(key)
    net = _denoiser(config)
    x = jnp.zeros((1, config.horizon, config.transition_dim), jnp.float32)
    t = jnp.zeros((1,), jnp.int32)
    cond = jnp.zeros((1, config.cond_dim), jnp.float32) if config.cond_dim else None
    mask = jnp.ones((1,), jnp.float32) if config.cond_dim else None
    inv_vars = {}
    if config.use_inverse_dynamics:
        inv = networks.InverseDynamics(action_dim=config.act_dim, hidden_dim=config.inv_hidden_dim)
        s = jnp.zeros((1, config.obs_dim), jnp.float32)
        inv_vars = inv.init(inv_key, s, s)
    return PlannerParams(denoiser=net.init(net_key, x, t, cond, mask), inverse_dynamics=inv_vars)


def check_env_dims(config: ModelConfig, obs_dim: int, act_dim: int) -> None:
    """Raises ValueError if an environment's dims do not match a planner's config."""
    if obs_dim != config.obs_dim:
        raise ValueError(
            f"The planner (env {config.env_name!r}) expects obs_dim={config.obs_dim}; the "
            f"environment has obs_dim={obs_dim}."
        )
    if act_dim != config.act_dim:
        raise ValueError(
            f"The planner (env {config.env_name!r}) expects act_dim={config.act_dim}; the "
            f"environment has act_dim={act_dim}."
        )
