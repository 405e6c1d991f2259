"""When and how to replan: RDM and the baselines (DD, Diffuser, SDM, RPDM).

*When* is a pure function of the planner's counters, the plan likelihood and the state
error (`decide`). *How* is one of four plan updates (`Decision`): keep the plan, repair it
with future context, replan from scratch, or repair it with past context.

Methods (DESIGN.md §3), all with the same model and the same accounting:

| method     | trigger                                               | repair        |
| ---------- | ----------------------------------------------------- | ------------- |
| `rdm`      | L_t > scratch_threshold → scratch; > future_threshold | future        |
| `dd`       | every scratch_interval steps; every future_interval   | scratch/future|
| `diffuser` | every scratch_interval steps (0 = open loop)          | scratch       |
| `sdm`      | ‖s̄_t − s_t‖ > distance_threshold                      | future        |
| `rpdm`     | L_t > future_threshold (scratch above scratch_thr.)   | past          |

Every method also replans from scratch when the plan is exhausted (no planned next state)
and at the first step of an episode. With `periodic_scratch` (on by default for the
likelihood methods, as Algorithm 1's (t+1) mod H = 0) it also replans from scratch once the
horizon has been used up since the last plan from scratch: H − 1 env steps, the point where
a plan that was only kept would be exhausted. Future-context repairs reset the plan index,
so without it a long episode can be repaired over and over and never get a fresh plan.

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
import types

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rdm_jax.enums import GoalTiming, KLContext, Method, parse

METHODS = tuple(m.value for m in Method)
KL_CONTEXTS = tuple(c.value for c in KLContext)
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
      scratch_interval, future_interval: [] int32, DD/Diffuser intervals (0 = off).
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
    scratch_interval: int = 0  # DD/Diffuser: scratch every k steps; 0 = only when exhausted.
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
    # Which plan the likelihood scores (KL_CONTEXTS): "observed_prefix" = the whole plan with
    # the executed prefix overwritten by the observed states; "remaining" = the remaining
    # plan re-anchored at the current state (shifted as for a future-context repair).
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
    renoise_scale: float = 1.0  # scale of the forward noise when re-noising a plan.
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
        object.__setattr__(
            self, "repair_depth", parse(RepairDepth, self.repair_depth, "repair_depth")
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

        The plan is noised to paper step `noise step` (`diffusion.repair_start`), then
        `denoising steps` = n reverse steps run at network indices n − 1, …, 0.
        """
        if self.repair_depth == RepairDepth.RELEASE:
            return n // 3 + 1, n  # the release's q_sample index n // 3 is paper step n//3 + 1
        return n, n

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


def decide(
    config: ReplanConfig,
    *,
    knobs: ReplanKnobs | None = None,
    has_plan: jax.Array,
    exhausted: jax.Array,
    kl: jax.Array,
    distance: jax.Array,
    since_scratch: jax.Array,
    since_replan: jax.Array,
    horizon_used: jax.Array | bool = False,
) -> jax.Array:
    """The replanning decision (an int32 `Decision`) for one step.

    The method (`config.method`) is static; the thresholds and intervals come from `knobs`
    (traced) when given, else from `config` (constants). An interval of 0 is off.

    Args:
      config: the method and (without knobs) its thresholds and intervals.
      knobs: traced thresholds and intervals overriding config's (`ReplanConfig.knobs()`).
      has_plan: bool scalar, False before the first plan.
      exhausted: bool scalar, the plan has no next state to follow (a plan from scratch
        unless `config.replan_when_exhausted` is False).
      kl: float scalar, the plan likelihood L_t (ignored by non-likelihood methods).
      distance: float scalar, ‖s̄_t − s_t‖ between observed and planned state (normalized).
      since_scratch: int scalar, env steps since the last plan from scratch.
      since_replan: int scalar, env steps since the last plan update of any kind.
      horizon_used: bool scalar, H − 1 or more steps since the last plan from scratch
        (with `periodic_scratch` on, this replans from scratch).

    Returns:
      int32 scalar in `Decision`.
    """
    k = config if knobs is None else knobs  # the same field names
    d = _TRIGGERS[config.method](k, kl, distance, since_scratch, since_replan)
    periodic = config.periodic if knobs is None else knobs.periodic_scratch
    if config.replan_when_exhausted:
        fresh = ~has_plan | exhausted | (periodic & horizon_used)
    else:  # open loop: an exhausted plan is held, not replaced
        fresh = ~has_plan | (periodic & horizon_used)
    return jnp.where(fresh, int(Decision.SCRATCH), d).astype(jnp.int32)


def _likelihood_trigger(repair: Decision):
    """RDM / RPDM: scratch above the scratch threshold, else `repair` above the future one.

    With `repair_gap` = g > 0, a repair due fewer than g steps after the last plan update
    (since_replan < g) keeps the plan. Then, with `escalate_within` = e > 0, a repair due at
    most e steps after the last plan update (since_replan <= e: that repair or plan did not
    hold) is a plan from scratch instead.
    """

    def trigger(k, kl, distance, since_scratch, since_replan):
        d = jnp.where(kl > k.scratch_threshold, int(Decision.SCRATCH), int(Decision.KEEP))
        wants = (kl > k.future_threshold) & (d == Decision.KEEP)
        d = jnp.where(wants & (since_replan >= k.repair_gap), int(repair), d)
        again = (d == int(repair)) & (since_replan <= k.escalate_within)
        return jnp.where(again, int(Decision.SCRATCH), d)

    return trigger


def _distance_trigger(k, kl, distance, since_scratch, since_replan):
    """SDM: a future-context repair when the state error exceeds the distance threshold
    and at least `repair_gap` steps have passed since the last plan update."""
    due = (distance > k.distance_threshold) & (since_replan >= k.repair_gap)
    return jnp.where(due, int(Decision.FUTURE), int(Decision.KEEP))


def _interval_trigger(repairs: bool):
    """DD (`repairs`) / Diffuser: fixed scratch (and future-repair) intervals; 0 = off."""

    def trigger(k, kl, distance, since_scratch, since_replan):
        d = jnp.int32(Decision.KEEP)
        if repairs:
            every = (k.future_interval > 0) & (since_replan >= k.future_interval)
            d = jnp.where(every, int(Decision.FUTURE), d)
        every = (k.scratch_interval > 0) & (since_scratch >= k.scratch_interval)
        return jnp.where(every, int(Decision.SCRATCH), d)

    return trigger


# Each method's trigger: (knobs or config, kl, distance, since_scratch, since_replan)
# -> int32 Decision before the fresh-plan rules of `decide`; and the branches it can take.
_TRIGGERS = types.MappingProxyType(
    {
        Method.RDM: _likelihood_trigger(Decision.FUTURE),
        Method.RPDM: _likelihood_trigger(Decision.PAST),
        Method.SDM: _distance_trigger,
        Method.DD: _interval_trigger(repairs=True),
        Method.DIFFUSER: _interval_trigger(repairs=False),
    }
)
_BRANCHES = types.MappingProxyType(
    {
        Method.RDM: (Decision.KEEP, Decision.FUTURE, Decision.SCRATCH),
        Method.DD: (Decision.KEEP, Decision.FUTURE, Decision.SCRATCH),
        Method.DIFFUSER: (Decision.KEEP, Decision.SCRATCH),
        Method.SDM: (Decision.KEEP, Decision.FUTURE, Decision.SCRATCH),
        Method.RPDM: (Decision.KEEP, Decision.PAST, Decision.SCRATCH),
    }
)


def shift_plan(plan: jax.Array, index: jax.Array, keep_before: jax.Array | int = 0) -> jax.Array:
    """Moves position `index − keep_before` of a plan to position 0 and repeats the last state.

    τ̃ = (s_{k−p}, …, s_k, s_{k+1}, …, s_{H−1}, s_{H−1}, …, s_{H−1}) with k = index and
    p = keep_before: executed states before k−p are dropped and the final plan state
    fills the end (RDM's future context; with p > 0, RPDM's past context).

    Args:
      plan: [H, D]; index: int scalar in [0, H-1]; keep_before: int scalar <= index.

    Returns:
      [H, D] shifted plan.
    """
    h = plan.shape[0]
    src = jnp.minimum(jnp.arange(h) + index - keep_before, h - 1)
    return plan[src]


def forwards_of(config: ReplanConfig, decision: Decision, passes: int) -> int:
    """Per-sample denoiser forwards of one plan update (`passes` = 2 with guidance)."""
    steps = {
        Decision.KEEP: 0,
        Decision.FUTURE: config.n_future,
        Decision.SCRATCH: config.n_scratch,
        Decision.PAST: config.n_past,
    }[decision]
    return steps * passes


def forwards_table(config: ReplanConfig, passes: int) -> np.ndarray:
    """[4] int: forwards of each `Decision` (index = decision)."""
    return np.array([forwards_of(config, d, passes) for d in Decision], np.int32)


def thresholds_from_kl(
    kl: np.ndarray,
    future_quantile: float = 0.9,
    scratch_quantile: float = 0.99,
    scratch_margin: float = 1.0,
) -> tuple[float, float]:
    """RDM thresholds from the KL distribution of fresh, correctly executed plans.

    A plan that went as planned has a KL like a fresh plan's; a KL above most fresh-plan
    values means the execution left what the model finds likely. So:
    future_threshold = quantile(kl, future_quantile) and
    scratch_threshold = scratch_margin × quantile(kl, scratch_quantile) (>= future).
    The quantiles are the knobs a budget sweep tunes (on tuning seeds).

    Args:
      kl: [M] KL values from `planner.fresh_plan_kl`.

    Returns:
      (future_threshold, scratch_threshold) as floats.
    """
    kl = np.asarray(kl, np.float64)
    kl = kl[np.isfinite(kl)]
    if kl.size == 0:
        raise ValueError("No finite KL values to calibrate from; expected [M] finite values.")
    for name, q in (("future_quantile", future_quantile), ("scratch_quantile", scratch_quantile)):
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"{name}={q}; expected a quantile in [0, 1].")
    if scratch_margin < 1.0:
        raise ValueError(f"scratch_margin={scratch_margin}; expected >= 1.")
    future = float(np.quantile(kl, future_quantile))
    scratch = max(float(np.quantile(kl, scratch_quantile)) * scratch_margin, future)
    return future, scratch
