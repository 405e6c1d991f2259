"""The library's named choices as string enums (method, KL context, condition, controller).

Each member equals its string value (`Method.RDM == "rdm"`), so configs written as plain
strings (ml_collections, JSON checkpoint metadata, absl flags) keep working: the typed
configs (`ReplanConfig`, `ModelConfig`) convert them with `parse`, which names the bad value
and the allowed ones.
"""

from __future__ import annotations

import enum
from typing import TypeVar

E = TypeVar("E", bound=enum.StrEnum)


class Method(enum.StrEnum):
    """A replanning method (`ReplanConfig.method`; DESIGN.md §3)."""

    RDM = "rdm"  # likelihood-triggered, repairs with future context (the paper's method).
    DD = "dd"  # Decision Diffuser: fixed scratch / future-repair intervals.
    DIFFUSER = "diffuser"  # Diffuser: scratch every k steps (0 = open loop).
    SDM = "sdm"  # state distance between observed and planned state triggers a repair.
    RPDM = "rpdm"  # likelihood-triggered, repairs with past context.

    @property
    def uses_likelihood(self) -> bool:
        """Whether the method computes the plan likelihood L_t to decide."""
        return self in (Method.RDM, Method.RPDM)


class KLContext(enum.StrEnum):
    """Which plan the likelihood scores (`ReplanConfig.kl_context`)."""

    OBSERVED_PREFIX = "observed_prefix"  # the plan with the executed prefix observed.
    REMAINING = "remaining"  # the remaining plan re-anchored at the current state.


class Condition(enum.StrEnum):
    """What a plan is conditioned on besides the current state (`ModelConfig.condition`)."""

    NONE = "none"
    RETURNS = "returns"  # a returns embedding with classifier-free guidance (DD).
    GOAL = "goal"  # the goal state inpainted at the last position (Diffuser Maze2D).


class Architecture(enum.StrEnum):
    """The denoiser network (`ModelConfig.architecture`)."""

    UNET = "unet"  # Diffuser's temporal U-Net.
    MLP = "mlp"  # a residual MLP over the flattened plan.


class Controller(enum.StrEnum):
    """How a plan becomes an action (`planner.make_planner(controller=...)`)."""

    INVERSE_DYNAMICS = "inverse_dynamics"  # a(s_t, s_t+1) from the inverse-dynamics model.
    ACTIONS = "actions"  # the planned action (models with include_actions).
    PD = "pd"  # Diffuser's Maze2D PD tracker of the next planned waypoint.


class GoalTiming(enum.StrEnum):
    """Where a goal-conditioned plan update inpaints the goal (`ReplanConfig.goal_timing`)."""

    # At H−1 after every plan update (Diffuser's `plan_maze2d.py` condition for a plan).
    END = "end"
    # Where the current plan reaches it (shifted with the plan) and at every later position,
    # at rest: an update keeps the plan's arrival time instead of pushing it H−1 steps ahead.
    KEPT = "kept"


class Segmentation(enum.StrEnum):
    """Where training episodes end (`SequenceConfig.segmentation`)."""

    TIMEOUTS = "timeouts"  # at the file's terminals / timeouts (D4RL; Maze2D: goal switches).
    # Maze2D, Diffuser's `maze2d_set_terminals` (datasets/preprocessing.py): a timeout at t
    # iff the mass is within 0.5 of the *evaluation* goal at t and not at t + 1.
    EVAL_GOAL = "eval_goal"


# Optional brax `State.info` key: a bool [] (one per row under vmap) saying whether the
# caller uses this step's result. A batched caller that discards some rows' steps (the
# scheduler's padding rows) sets it; the host-physics backends (NATIVE, NATIVE_BATCHED)
# skip the physics of rows marked False, whose next state is then unspecified (their
# physics state passes through). MJX ignores it. Absent: every row steps.
PHYSICS_ACTIVE = "physics_active"


class PhysicsBackend(enum.StrEnum):
    """The physics engine behind an env (`make(..., backend=...)`); members equal their values.

    MJX: MuJoCo XLA, runs on any JAX device (every env). NATIVE: MuJoCo's C library through
    a host callback (hopper / walker2d; CPU), a vmapped batch stepped in a Python loop over
    threads. NATIVE_BATCHED: NATIVE's results bit for bit, a vmapped batch stepped in one
    `mujoco.batch` call (MuJoCo's C++ batch stepper; recent MuJoCo, tested with 4.2.0).
    NATIVE_FFI: NATIVE's results bit for bit, the physics an XLA FFI call into a C++
    handler built on first use (no Python per step; CPU programs; a C++17 compiler).
    """

    MJX = "mjx"
    NATIVE = "native"
    NATIVE_BATCHED = "native_batched"
    NATIVE_FFI = "native_ffi"

    @property
    def is_native(self) -> bool:
        """Whether the physics runs in MuJoCo's C library on the host (locomotion only)."""
        return self in (
            PhysicsBackend.NATIVE,
            PhysicsBackend.NATIVE_BATCHED,
            PhysicsBackend.NATIVE_FFI,
        )


def parse(cls: type[E], value: str, what: str) -> E:
    """`cls(value)`, or a ValueError naming `what`, the bad value and the allowed values."""
    try:
        return cls(value)
    except ValueError:
        allowed = tuple(m.value for m in cls)
        raise ValueError(f"Unknown {what} {value!r}; expected one of {allowed}.") from None


class Sampler(enum.StrEnum):
    """How a plan update runs its reverse steps (`ReplanConfig.sampler`)."""

    # Ancestral DDPM (Ho et al. 2020): every network index, posterior variance β̃ (Diffuser).
    DDPM = "ddpm"
    # DDIM (Song et al. 2021, eq. 12) on a strided table (`sampling.strided_steps`), noise
    # σ scaled by η (0: deterministic; 1: the respaced ancestral DDPM).
    DDIM = "ddim"
    # DPM-Solver++(2M) (Lu et al. 2022, Algorithm 2) on the same strided table: the
    # deterministic multistep second-order solver, first order at an update's first step
    # and at its last (`sampling.dpmpp_2m_step`).
    DPMPP_2M = "dpmpp_2m"

    @property
    def multistep(self) -> bool:
        """Whether a step reads the previous step's τ⁰ estimate (`ReplanStart.x0_last`)."""
        return self == Sampler.DPMPP_2M


class StepSpacing(enum.StrEnum):
    """Where a strided sampler's S steps fall in an update's span (`ReplanConfig.step_spacing`)."""

    # Evenly spaced indices from the top down, t_i = round(n − i·n/S) − 1 (Lin et al. 2024;
    # `sampling.strided_steps`).
    TRAILING = "trailing"
    # Evenly spaced in log-SNR λ = log(α/σ) from the top index to index 0 (DPM-Solver,
    # Lu et al. 2022; `sampling.logsnr_steps`).
    LOGSNR = "logsnr"


class RunnerMode(enum.StrEnum):
    """How a batch of episodes runs (`config.eval.mode`; `evaluation.evaluate(mode=...)`)."""

    MAP = "map"  # `lax.map`: one episode at a time, untaken branches skipped.
    VMAP = "vmap"  # lock-step: every step of every episode runs every branch.
    SCHEDULER = "scheduler"  # one batched network call per tick (`scheduler.make_runner`).


class CalibrationSource(enum.StrEnum):
    """Which plans' KL sets RDM's thresholds (`config.eval.calibration_source`)."""

    FRESH = "fresh"  # fresh plans from env resets (`calibration.calibrate`).
    IN_USE = "in_use"  # plans in use at every age (`calibration.calibrate_in_use`).


class StepPhase(enum.IntEnum):
    """The unit of work a planner step does next (`plan_state.StepWork.phase`, int32).

    The phase machine (`rdm_jax.step`) goes KL → DENOISE → DONE, skipping KL where no
    likelihood check is due and DENOISE where the decision keeps the plan.
    """

    KL = 0  # a likelihood level of the plan in use.
    DENOISE = 1  # a reverse step of the decided plan update.
    DONE = 2  # nothing left to compute: the decision is made and any update is done.


class RepairDepth(enum.StrEnum):
    """How deep a repair (future or past context) re-noises the plan (`repair_depth`).

    With n = N_f (future) or N_p (past), a repair noises the plan to some paper step and
    then runs n denoising steps at network indices n − 1, …, 0 (`ReplanConfig.repair_levels`).
    """

    # The paper's text: re-noise to step n, denoise n steps (iterate and network agree).
    PAPER = "paper"
    # The public release (`GaussianDiffusion.p_sample_loop(samples=..., diffusion_step=n)`):
    # `q_sample` at network index n // 3, i.e. paper step n // 3 + 1 here, then the loop
    # `for i in reversed(range(0, n))`: n denoising steps from network index n − 1, so the
    # first steps are told a higher noise level than the iterate has.
    RELEASE = "release"
