"""The replanning configuration: `ReplanConfig` (static, one per method setting), its
traced `ReplanKnobs` and the plan updates (`Decision`); repair depths: `enums.RepairDepth`.

The rules that read a config (`decide`, `shift_plan`, forwards accounting,
`thresholds_from_kl`) are in `rdm_jax.replan`, which re-exports `ReplanConfig` and `Decision`.

The likelihood scores one of two plans (`kl_context`, DESIGN.md §3):

* "observed_prefix": the whole plan with the executed prefix overwritten by the observed
  states (tracking error of every executed step stays in the score);
* "remaining": the remaining plan re-anchored at the current state and shifted like a
  future-context plan (the public release's choice).

Three options follow the public release (`rainbow979/replandiffuser`, `evaluate.py` and
`denoising_diffusion_pytorch/denoising_diffusion_pytorch.py`); their defaults are the
paper's text and change nothing:

* `repair_gap` (release: `--small_interval`, default 10): a repair triggered by the
  likelihood (RDM, RPDM) or the state error (SDM) waits until enough env steps have passed
  since the last plan update; before that the plan is kept;
* `repair_depth` = "release" (`GaussianDiffusion.p_sample_loop` with `samples`): a repair
  re-noises the plan to the release's level N_f // 3 (a network index: paper step
  N_f // 3 + 1 here) and then runs N_f denoising steps from network index N_f − 1, instead
  of noising to N_f and denoising N_f steps;
* `kl_guidance` = False (`GaussianDiffusion.calc_vlb`): the likelihood check runs the
  conditional model alone (one pass per level), not the classifier-free-guided pair.

Past-context repair (RPDM) is the paper's by default: every executed state stays fixed
(inpainted at its own position, the plan is not shifted) and only the future part is
re-noised to N_p and denoised. `past_shift=True` names the windowed variant this project
used at first: keep the last `past_context` executed states, shift them to the start
of the plan and pad the end with the final state, like a future-context repair.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types

import jax
import numpy as np
from flax import struct

from rdm_jax import sampling
from rdm_jax.enums import GoalTiming, KLContext, Method, RepairDepth, Sampler, StepSpacing, parse

# The smallest valid KL step: β̃_1 = 0 (clamped to 1e-20), so step 1's KL is ~1e20.
MIN_KL_STEP = 2
# The ReplanConfig fields that `ReplanKnobs` carries as traced values, with the canonical
# values `ReplanConfig.structure()` sets them to.
KNOB_FIELDS = types.MappingProxyType(
    {
        "future_threshold": 0.0,
        "scratch_threshold": 0.0,
        "scratch_interval": 0,
        "future_interval": 0,
        "distance_threshold": 0.0,
        "periodic_scratch": False,
        "escalate_within": 0,
        "repair_gap": 0,
    }
)


REPAIR_DEPTHS = tuple(d.value for d in RepairDepth)


class Decision(enum.IntEnum):
    """Branch index of the replanning `lax.switch`."""

    KEEP = 0
    FUTURE = 1
    SCRATCH = 2
    PAST = 3


@struct.dataclass
class ReplanKnobs:
    """The numeric replanning triggers as traced values (float32 / int32 scalars).

    A planner reads these from `PlannerParams.knobs` when set, so settings that differ only
    in thresholds or intervals share one compiled runner (`ReplanConfig.structure()`).

    Attributes:
      future_threshold, scratch_threshold: [] float32, RDM/RPDM KL thresholds (nats).
      scratch_interval, future_interval: [] int32, the scratch clock (every method) and DD's
        repair interval (0 = off).
      distance_threshold: [] float32, SDM state-error threshold.
      periodic_scratch: [] bool, replan from scratch once the horizon is used up.
      escalate_within: [] int32, RDM/RPDM: a repair asked for within this many steps of
        the last plan update becomes a plan from scratch (0 = off).
      repair_gap: [] int32, RDM/RPDM/SDM: a repair needs at least this many env steps
        since the last plan update (0 = off).
    """

    future_threshold: jax.Array
    scratch_threshold: jax.Array
    scratch_interval: jax.Array
    future_interval: jax.Array
    distance_threshold: jax.Array
    periodic_scratch: jax.Array
    escalate_within: jax.Array
    repair_gap: jax.Array


@dataclasses.dataclass(frozen=True)
class ReplanConfig:
    """How a planner decides to replan (static; one config per method setting).

    The numeric triggers (`KNOB_FIELDS`) can also be passed traced (`knobs()`), so one
    compiled planner serves every config with the same `structure()`.
    """

    method: Method = Method.RDM  # the method (a `Method`, or its name).
    n_scratch: int = 200  # N_s: denoising steps of a plan from scratch (<= N).
    n_future: int = 40  # N_f: noise level / steps of a future-context repair.
    n_past: int = 40  # N_p: noise level / steps of a past-context repair (RPDM).
    kl_steps: tuple[int, ...] = (5, 10, 15)  # I: diffusion steps of the likelihood check.
    future_threshold: float = 0.5  # RDM: L_t above this → future-context repair (nats).
    scratch_threshold: float = 0.7  # RDM/RPDM: L_t above this → scratch (nats).
    # Every method: a plan from scratch k steps after the last one (0 = off: only when
    # exhausted). DD/Diffuser's interval; for RDM/RPDM/SDM a clock beside their trigger
    # (for RDM the release's full replan every `interval` steps, evaluate.py, default 100).
    # A traced knob.
    scratch_interval: int = 0
    future_interval: int = 0  # DD: future-context repair every k steps; 0 = never.
    distance_threshold: float = 0.1  # SDM: normalized state error that triggers a repair.
    # Algorithm 1's (t+1) mod H = 0: replan from scratch once H − 1 steps have passed since
    # the last plan from scratch, whatever the repairs did to the plan index. None = the
    # method's default: on for the likelihood methods (rdm, rpdm, as in the paper), off for
    # the baselines (their intervals say when they replan). A traced knob.
    periodic_scratch: bool | None = None
    # RDM / RPDM: when the likelihood asks for a repair within this many env steps of the
    # last plan update (the last repair or plan did not hold), replan from scratch instead.
    # 0 = off: Algorithm 1's rule alone. Not in the paper (docs/design.md, "Replanning"). A
    # traced knob.
    escalate_within: int = 0
    # RDM / RPDM / SDM: a repair triggered by the likelihood (or, SDM, the state error) is
    # made only when at least this many env steps have passed since the last plan update of
    # any kind (`since_replan`: the last repair or plan from scratch); before that the plan is
    # kept. Plans from scratch (scratch threshold, exhausted or periodic) are never held
    # back. Applied before `escalate_within`: a repair held back is kept, not escalated.
    # 0 = off. Source: the release's `evaluate.py --small_interval` (default 10), whose
    # Fast_flag needs `episode_step - last_small_update >= small_interval` with
    # `last_small_update = episode_step - 1` set by every plan update (scratch or repair):
    # small_interval = k there is repair_gap = k - 1 here. A traced knob.
    repair_gap: int = 0
    # How deep a repair re-noises (REPAIR_DEPTHS): "paper" = noise to N_f (N_p) and denoise
    # N_f (N_p) steps; "release" = noise to the release's N_f // 3 (its network index; paper
    # step N_f // 3 + 1 here) and denoise N_f steps from network index N_f − 1, as
    # `GaussianDiffusion.p_sample_loop(samples=..., diffusion_step=N_f)` does for both of
    # its repairs. Either way N_f (N_p) denoising steps run and are counted.
    repair_depth: RepairDepth = RepairDepth.PAPER
    # The likelihood check's model: True = the planner's own, classifier-free guided with
    # `guidance_w` (2 passes per level); False = the conditional pass alone (the condition
    # kept, 1 pass per level), as the release's `GaussianDiffusion.calc_vlb`: it calls
    # `p_mean_variance` -> `denoise_fn(x, obs, t)` once, with the condition (`evaluate.py`'s
    # `TemporalUnet`, conditioned on observation features, has no dropout or unconditional
    # mode; the guided `model_predict` is never called). Plans are still denoised with
    # guidance. Changes nothing without guidance (no returns condition, guidance_w None).
    kl_guidance: bool = True
    # Which plan the likelihood scores (`replan.KL_CONTEXTS`): "observed_prefix" = the whole
    # plan with the executed prefix overwritten by the observed states; "remaining" = the
    # remaining plan re-anchored at the current state (shifted as for a future-context repair).
    kl_context: KLContext = KLContext.OBSERVED_PREFIX
    # RPDM: False = the paper's past context (all executed states fixed in place, the plan
    # not shifted); True = the windowed variant (keep the last `past_context` executed
    # states, shifted to the plan's start, the end padded with the final state).
    past_shift: bool = False
    past_context: int = 8  # RPDM with past_shift: executed states kept (window length).
    # Scale of every reverse step's noise (DD 0.5; RDM's release 0.1; Diffuser 1.0).
    temperature: float = 0.5
    # Scale of a scratch plan's initial noise τ^N ~ N(0, s² I). None = `temperature` (the
    # rdm_jax v1 maze protocol). Diffuser (`GaussianDiffusion.p_sample_loop`) and RDM's
    # release (`evaluate.py`: standard-normal τ^N, step noise × 0.1) both draw 1.0.
    initial_temperature: float | None = None
    # What an exhausted plan (no planned next state) does. True: plan again from scratch
    # (every method of the rdm_jax v1 tables). False: Diffuser's open loop
    # (`scripts/plan_maze2d.py`: "we really only need to plan once"): keep the plan and, past
    # its end, hold its last waypoint with zero velocity (the PD tracker's target).
    replan_when_exhausted: bool = True
    # Goal-conditioned planners (Maze2D): where a plan update puts the goal (`GoalTiming`).
    # "end" (Diffuser's condition, the default): at H−1, so a planner trained on Diffuser's
    # windows (the goal reached only at H−1) arrives H−1 steps after every plan from
    # scratch. "kept": at the position where the current plan reaches it and every later
    # one (at rest), so an update keeps the arrival time; at least `min_goal_steps` ahead.
    goal_timing: GoalTiming = GoalTiming.END
    min_goal_steps: int = 16  # "kept": the goal's earliest position after the current state.
    # "kept": a plan from scratch made when the current plan is late (its arrival less than
    # `min_goal_steps` ahead) while the observation is farther than this from the goal (raw
    # units, over the task's `goal_dims`: Maze2D's position) puts the goal
    # back at H−1, so a plan that failed to arrive gets a whole horizon, not min_goal_steps.
    # 0 = off (the goal stays min_goal_steps ahead). Ours, not in the paper or the release.
    late_goal_radius: float = 0.0
    # With `late_goal_radius`: how far ahead a late plan's goal goes (env steps after the
    # current state, at most H−1); 0 = H−1.
    late_goal_steps: int = 0
    renoise_scale: float = 1.0  # scale of the forward noise when re-noising a plan.
    # How every plan update runs its reverse steps (`enums.Sampler`). "ddpm": the ancestral
    # step at every network index (n_scratch, N_f, N_p steps; the rdm_jax default, bit for
    # bit). "ddim": DDIM (Song et al. 2021, eq. 12) on the strided tables of
    # `sampling.strided_steps` ("trailing" spacing), `sample_steps` / `repair_steps` steps.
    # "dpmpp_2m": DPM-Solver++(2M) (Lu et al. 2022) on the same tables, deterministic.
    sampler: Sampler = Sampler.DDPM
    # Strided samplers ("ddim", "dpmpp_2m"): S, the reverse steps of a plan from scratch,
    # evenly spaced over the n_scratch network indices; 0 = all n_scratch. Must be 0 with
    # "ddpm".
    sample_steps: int = 0
    # Strided samplers: the reverse steps of a repair that spans n = N_f (N_p) indices. 0 =
    # the scratch plans' stride, ceil(n · S / n_scratch) steps (a repair then moves through
    # the noise levels at the step size a plan from scratch does); k > 0 = min(k, n) steps.
    # Must be 0 with "ddpm".
    repair_steps: int = 0
    # sampler "ddim": η in [0, 1], the noise of each step (0: deterministic given the start;
    # 1: the respaced ancestral DDPM); the noise is further scaled by `temperature`. Must be
    # 0 with "ddpm" (its noise is the posterior variance) and with "dpmpp_2m" (an ODE
    # solver: no noise).
    eta: float = 0.0
    # Strided samplers: where the steps fall (`enums.StepSpacing`). "trailing": evenly
    # spaced indices from the top (`sampling.strided_steps`; the shipped tables); "logsnr":
    # evenly spaced in log-SNR from the top index to index 0 (`sampling.logsnr_steps`;
    # DPM-Solver's spacing). Must be "trailing" with "ddpm".
    step_spacing: StepSpacing = StepSpacing.TRAILING
    guidance_w: float | None = 1.2  # classifier-free guidance weight (returns models).
    target_return: float = 0.9  # returns condition, in the dataset's scaled units.

    def __post_init__(self):
        object.__setattr__(self, "kl_steps", tuple(int(s) for s in self.kl_steps))
        object.__setattr__(self, "method", parse(Method, self.method, "replanning method"))
        object.__setattr__(self, "kl_context", parse(KLContext, self.kl_context, "kl_context"))
        object.__setattr__(self, "goal_timing", parse(GoalTiming, self.goal_timing, "goal_timing"))
        if self.goal_timing == GoalTiming.KEPT:
            if self.kl_context != KLContext.OBSERVED_PREFIX:
                raise ValueError(
                    f"goal_timing='kept' scores the plan in place; got kl_context="
                    f"{self.kl_context.value!r}, expected 'observed_prefix'."
                )
            if self.min_goal_steps < 1:
                raise ValueError(f"min_goal_steps must be >= 1; got {self.min_goal_steps}.")
        if self.late_goal_steps < 0:
            raise ValueError(f"late_goal_steps must be >= 0 (0 = H−1); got {self.late_goal_steps}.")
        if not self.late_goal_radius >= 0:
            raise ValueError(
                f"late_goal_radius must be >= 0 (0 = off); got {self.late_goal_radius!r}."
            )
        object.__setattr__(
            self, "repair_depth", parse(RepairDepth, self.repair_depth, "repair_depth")
        )
        object.__setattr__(self, "sampler", parse(Sampler, self.sampler, "sampler"))
        for name in ("sample_steps", "repair_steps"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 0:
                raise ValueError(
                    f"{name} must be an integer >= 0 (0 = the default count); got "
                    f"{getattr(self, name)!r}."
                )
        if self.sampler == Sampler.DDPM:
            for name in ("sample_steps", "repair_steps", "eta"):
                if getattr(self, name) != 0:
                    raise ValueError(
                        f"{name}={getattr(self, name)!r} needs sampler='ddim'; sampler='ddpm' "
                        f"runs every step (expected {name}=0, or sampler='ddim' with eta=1 "
                        "for the strided ancestral sampler)."
                    )
        object.__setattr__(
            self, "step_spacing", parse(StepSpacing, self.step_spacing, "step_spacing")
        )
        if self.sampler == Sampler.DDPM and self.step_spacing != StepSpacing.TRAILING:
            raise ValueError(
                f"step_spacing={self.step_spacing.value!r} needs a strided sampler ('ddim' or "
                "'dpmpp_2m'); sampler='ddpm' runs every index (expected 'trailing')."
            )
        if self.sampler == Sampler.DPMPP_2M and self.eta != 0:
            raise ValueError(
                f"eta={self.eta!r} needs sampler='ddim'; sampler='dpmpp_2m' draws no noise "
                "(expected eta=0)."
            )
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"eta must lie in [0, 1]; got {self.eta!r}.")
        if self.sample_steps > self.n_scratch:
            raise ValueError(
                f"sample_steps (S={self.sample_steps}) exceeds n_scratch "
                f"(N_s={self.n_scratch}); expected 0 <= S <= N_s."
            )
        for name in ("n_scratch", "n_future", "n_past"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}.")
        if self.n_future > self.n_scratch and Decision.FUTURE in self.branches:
            raise ValueError(
                f"n_future (N_f={self.n_future}) > n_scratch (N_s={self.n_scratch}); a repair "
                "must cost fewer steps than a plan from scratch."
            )
        if self.n_past > self.n_scratch and Decision.PAST in self.branches:
            raise ValueError(f"n_past (N_p={self.n_past}) > n_scratch (N_s={self.n_scratch}).")
        if self.uses_likelihood:
            if self.scratch_threshold < self.future_threshold:
                raise ValueError(
                    f"scratch_threshold ({self.scratch_threshold}) < future_threshold "
                    f"({self.future_threshold}); expected scratch >= future (higher KL = "
                    "less likely plan = bigger repair)."
                )
            if not self.kl_steps:
                raise ValueError("kl_steps (I) must name at least one diffusion step.")
            bad = [i for i in self.kl_steps if i < MIN_KL_STEP]
            if bad:
                raise ValueError(
                    f"kl_steps {bad} are below {MIN_KL_STEP}; expected steps in "
                    f"[{MIN_KL_STEP}, N]: step 1 has posterior variance β̃_1 = 0, so its KL "
                    "is ~1e20 whatever the plan."
                )
        for name in (
            "scratch_interval",
            "future_interval",
            "past_context",
            "escalate_within",
            "repair_gap",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0; got {getattr(self, name)}.")
        if self.temperature < 0 or self.renoise_scale < 0:
            raise ValueError(
                f"temperature ({self.temperature}) and renoise_scale ({self.renoise_scale}) "
                "must be >= 0."
            )
        if self.initial_temperature is not None and not self.initial_temperature >= 0:
            raise ValueError(
                f"initial_temperature ({self.initial_temperature}) must be >= 0 or None "
                "(None: the step temperature)."
            )

    @property
    def scratch_temperature(self) -> float:
        """The scale of a scratch plan's initial noise (`initial_temperature` resolved)."""
        if self.initial_temperature is None:
            return self.temperature
        return float(self.initial_temperature)

    def knobs(self) -> ReplanKnobs:
        """This config's thresholds and intervals as `ReplanKnobs` (numpy scalars)."""
        return ReplanKnobs(
            future_threshold=np.float32(self.future_threshold),
            scratch_threshold=np.float32(self.scratch_threshold),
            scratch_interval=np.int32(self.scratch_interval),
            future_interval=np.int32(self.future_interval),
            distance_threshold=np.float32(self.distance_threshold),
            periodic_scratch=np.bool_(self.periodic),
            escalate_within=np.int32(self.escalate_within),
            repair_gap=np.int32(self.repair_gap),
        )

    def structure(self) -> ReplanConfig:
        """This config with the knob fields set to canonical values (`KNOB_FIELDS`).

        Two configs that differ only in knobs have equal (and equally hashed) structures: a
        planner built from the structure, stepped with `params.with_knobs(config.knobs())`,
        decides exactly as one built from the config.
        """
        return dataclasses.replace(self, **KNOB_FIELDS)

    def repair_levels(self, n: int) -> tuple[int, int]:
        """(noise step, denoising steps) of a repair of n = N_f or N_p steps (`repair_depth`).

        The plan is noised to paper step `noise step` (`sampling.repair_start`), then
        `denoising steps` = n reverse steps run at network indices n − 1, …, 0.
        """
        if self.repair_depth == RepairDepth.RELEASE:
            return n // 3 + 1, n  # the release's q_sample index n // 3 is paper step n//3 + 1
        return n, n

    def update_steps(self, decision: Decision) -> int:
        """Reverse steps (denoiser evaluations per pass) of one plan update of `decision`.

        "ddpm": n_scratch, N_f, N_p. Strided samplers ("ddim", "dpmpp_2m"): S (`sample_steps`,
        0 = n_scratch) for a plan from scratch; for a repair spanning n indices,
        `repair_steps` (capped at n) or ceil(n · S / n_scratch). KEEP: 0.
        """
        decision = Decision(decision)
        if decision == Decision.KEEP:
            return 0
        n = {
            Decision.SCRATCH: self.n_scratch,
            Decision.FUTURE: self.n_future,
            Decision.PAST: self.n_past,
        }[decision]
        if self.sampler == Sampler.DDPM:
            return n
        s = self.sample_steps or self.n_scratch
        if decision == Decision.SCRATCH:
            return s
        if self.repair_steps:
            return min(self.repair_steps, n)
        return max(1, min(n, math.ceil(n * s / self.n_scratch)))

    @property
    def table_length(self) -> int:
        """Length of every update's step table (`step_table`): the longest span."""
        return max(self.n_scratch, self.n_future, self.n_past)

    def step_table(self, decision: Decision, alphas_cumprod=None) -> np.ndarray:
        """[table_length] int32: network indices of an update's reverse steps, ascending.

        Entry r − 1 is the index of the step run when r steps remain (r = `update_steps`,
        …, 1); a strided step from entry r − 1 goes to entry r − 2 (the clean plan at r = 1),
        and DPM-Solver++ reads entry r as its previous step's index.
        The span is n_scratch (scratch) or N_f / N_p (repairs; with `repair_depth`
        "release" too, as its n steps start at index n − 1). "ddpm": 0, 1, …; strided
        samplers: `sampling.strided_steps(span, update_steps)`, or with `step_spacing`
        "logsnr" `sampling.logsnr_steps(alphas_cumprod, span, update_steps)`. Entries past
        `update_steps` repeat the top index (unused, and no history for DPM-Solver++'s
        first step).

        Args:
          alphas_cumprod: [N] ᾱ of the model's schedule; needed for "logsnr" only.

        Raises:
          ValueError: "logsnr" without `alphas_cumprod`.
        """
        decision = Decision(decision)
        table = np.arange(self.table_length, dtype=np.int32)
        if decision == Decision.KEEP or self.sampler == Sampler.DDPM:
            return table
        span = {
            Decision.SCRATCH: self.n_scratch,
            Decision.FUTURE: self.n_future,
            Decision.PAST: self.n_past,
        }[decision]
        k = self.update_steps(decision)
        if self.step_spacing == StepSpacing.LOGSNR:
            if alphas_cumprod is None:
                raise ValueError(
                    "step_spacing='logsnr' places steps by the schedule's log-SNR: pass "
                    "alphas_cumprod (the model's schedule.alphas_cumprod) to step_table."
                )
            table[:k] = sampling.logsnr_steps(alphas_cumprod, span, k)
        else:
            table[:k] = sampling.strided_steps(span, k)
        table[k:] = table[k - 1]
        return table

    @property
    def periodic(self) -> bool:
        """`periodic_scratch` resolved: None means on for rdm / rpdm, off otherwise."""
        if self.periodic_scratch is None:
            return self.uses_likelihood
        return bool(self.periodic_scratch)

    @property
    def uses_likelihood(self) -> bool:
        """Whether the method computes the plan KL every step."""
        return self.method.uses_likelihood

    @property
    def branches(self) -> tuple[Decision, ...]:
        """The decisions this method can take (the branches of its `lax.switch`)."""
        return _BRANCHES[self.method]

    def validate_for(self, n_diffusion_steps: int, horizon: int) -> None:
        """Checks the config against a model (N and H); raises ValueError."""
        if self.n_scratch > n_diffusion_steps:
            raise ValueError(
                f"n_scratch (N_s={self.n_scratch}) exceeds the model's N={n_diffusion_steps}."
            )
        if self.uses_likelihood:
            bad = [s for s in self.kl_steps if not MIN_KL_STEP <= s <= n_diffusion_steps]
            if bad:
                raise ValueError(
                    f"kl_steps {bad} are outside [{MIN_KL_STEP}, N] with N={n_diffusion_steps}."
                )
        if self.method == Method.RPDM and self.past_shift and self.past_context >= horizon - 1:
            raise ValueError(
                f"past_context={self.past_context} leaves no future to replan in a horizon of "
                f"{horizon}; expected past_context < horizon - 1 = {horizon - 1}."
            )


# The decisions each method can take (the branches of its `lax.switch`).
_BRANCHES = types.MappingProxyType(
    {
        Method.RDM: (Decision.KEEP, Decision.FUTURE, Decision.SCRATCH),
        Method.DD: (Decision.KEEP, Decision.FUTURE, Decision.SCRATCH),
        Method.DIFFUSER: (Decision.KEEP, Decision.SCRATCH),
        Method.SDM: (Decision.KEEP, Decision.FUTURE, Decision.SCRATCH),
        Method.RPDM: (Decision.KEEP, Decision.PAST, Decision.SCRATCH),
    }
)
