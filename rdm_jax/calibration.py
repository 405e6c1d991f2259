"""Likelihood calibration: RDM thresholds from fresh plans or from plans in use.

`calibrate_thresholds` calibrates on fresh plans (one step old) from `calibration_starts`
(env resets). A plan in use
ages: tracking error piles up in its likelihood (DESIGN.md §3), so thresholds set on fresh
plans fire on healthy old plans. Here episodes run with a given planner (any method) in the
evaluation env (with its ε), and at every step the likelihood L_t of the plan in use is
recorded for each likelihood context (`replan.KL_CONTEXTS`), with the plan's age. From
these records:

* `in_use_thresholds`: (future, scratch) thresholds from quantiles of the in-use KL;
* `quantiles_by_age`: the KL quantile per plan-age bin (thresholds per age);
* `with_age_normalized`: L_t over the median L of its plan-age bin.

How well L_t predicts a failure in the next k steps is `failure_prediction`'s job.

The probe that records the KL does not change the episode: it runs before the planner's
own step, on the same planner state, with the planner's own likelihood code
(`step.context_likelihood`, a pure function of the planner's spec) and the step's
likelihood key.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import plan_spec, rollout
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import step as step_lib
from rdm_jax.enums import CalibrationSource


class Calibration(NamedTuple):
    """Thresholds calibrated from a KL sample.

    Attributes:
      future_threshold, scratch_threshold: the RDM thresholds (nats per element).
      kl: [M] the calibration sample: L_1 of fresh plans ("fresh"), or L_t of plans in use
        at every age ("in_use", `calibration.calibrate_in_use`).
      forwards: per-sample denoiser forwards the calibration spent (once, for every
        setting whose thresholds come from it).
      source: `CalibrationSource.FRESH` or `IN_USE` (equal to "fresh" / "in_use").
    """

    future_threshold: float
    scratch_threshold: float
    kl: np.ndarray
    forwards: int = 0
    source: CalibrationSource = CalibrationSource.FRESH


class InUseKL(NamedTuple):
    """Per-step likelihoods of the plans in use over a batch of episodes (numpy).

    Attributes:
      contexts: the likelihood contexts, in the order of `kl`'s last axis.
      kl: [B, T, C] L_t of each context before the step's decision; NaN where no check
        is possible (before the first plan, on an exhausted plan) or after the episode.
      age: [B, T] int, env steps since the plan in use was made or last updated (1 = the
        plan of the previous step: `planner.fresh_plan_kl`'s age).
      since_scratch: [B, T] int, env steps since the last plan from scratch.
      log: the episodes' `rollout.EpisodeLog` [B, T, ...].
      probe_forwards: per-sample denoiser forwards of the recorded checks (C checks per
        checked step), on top of the episodes' own `log.forwards`.
    """

    contexts: tuple[str, ...]
    kl: np.ndarray
    age: np.ndarray
    since_scratch: np.ndarray
    log: rollout.EpisodeLog
    probe_forwards: int

    @property
    def forwards(self) -> int:
        """All per-sample forwards spent: the episodes' plus the probe's."""
        return int(np.asarray(self.log.forwards).sum()) + self.probe_forwards

    def context_kl(self, context: str) -> np.ndarray:
        """[B, T] KL of one context."""
        if context not in self.contexts:
            raise ValueError(f"Context {context!r} was not recorded; recorded: {self.contexts}.")
        return self.kl[..., self.contexts.index(context)]


def make_kl_probe(
    model: model_lib.DiffusionModel,
    normalizers: dict[str, Any],
    config: rp.ReplanConfig,
    contexts: Sequence[str] = rp.KL_CONTEXTS,
    controller: str | None = None,
):
    """A `rollout.make_episode_fn` probe that records L_t of each context at every step.

    Args:
      model, normalizers, controller: as for `planner.make_planner` (the probe computes no
        action; the controller is the episode planner's, so it passes the same checks).
      config: the episode planner's config (its kl_steps, guidance and condition are used;
        any method).
      contexts: likelihood contexts to record.

    Returns:
      (probe, kl_forwards): `probe(params, state, obs, goal) -> {"kl": [C], "age": [],
      "since_scratch": []}`; kl_forwards = per-sample forwards of one check.
    """
    bad = [c for c in contexts if c not in rp.KL_CONTEXTS]
    if bad or not contexts:
        raise ValueError(f"contexts {list(contexts)}; expected a non-empty subset of KL_CONTEXTS.")
    # The checks are RDM's whatever the episodes' method: their kl_steps must fit the model.
    mc = model.config
    dataclasses.replace(config, method="rdm").validate_for(mc.n_diffusion_steps, mc.horizon)
    spec = plan_spec.make_spec(model, normalizers, config, controller=controller)

    def probe(params, state: planner_lib.PlannerState, obs: jax.Array, goal):
        kls = [step_lib.context_likelihood(spec, params, state, obs, goal, c) for c in contexts]
        return {
            "kl": jnp.stack(kls),
            "age": state.since_replan,
            "since_scratch": state.since_scratch,
        }

    return probe, spec.check_forwards


def record_in_use_kl(
    loaded,
    config: rp.ReplanConfig,
    eval_env,
    keys: jax.Array,
    *,
    contexts: Sequence[str] = rp.KL_CONTEXTS,
    controller: str | None = None,
    log_plans: bool = False,
    model: model_lib.DiffusionModel | None = None,
) -> InUseKL:
    """Runs episodes with `config`'s planner and records the KL of its plans in use.

    Episodes run one at a time (`lax.map`, only the branches taken cost); episode keys
    are used as `rollout.make_episode_fn` uses them, so the episodes equal those of
    `evaluation.evaluate` for the same keys and config.

    Args:
      loaded: the checkpoint (`checkpoint.Checkpoint`: config, params, normalizers).
      config: how the episodes replan (any method; e.g. "diffuser" with scratch_interval 0
        gives plans of every age 1 … H−1 untouched by the likelihood).
      eval_env: an `evaluation.EvalEnv` (env wrapped for ε, episode_length, goal_fn).
      keys: [B] episode keys.
      contexts: likelihood contexts to record.
      model: networks (default `build_model(loaded.config)`).

    Returns:
      InUseKL with [B, T] arrays.
    """
    model = model or model_lib.build_model(loaded.config)
    planner = planner_lib.make_planner(
        model, loaded.normalizers, config, controller=controller, log_plans=log_plans
    )
    probe, kl_fw = make_kl_probe(model, loaded.normalizers, config, contexts, controller)
    episode = rollout.make_episode_fn(
        eval_env.env, planner, eval_env.episode_length, eval_env.goal_fn, probe=probe
    )
    run = jax.jit(lambda p, k: jax.lax.map(lambda kk: episode(p, kk), k))
    log, probed = jax.tree.map(np.asarray, run(loaded.params, keys))
    kl = np.where(log.alive[..., None], probed["kl"], np.nan)
    checks = int(np.isfinite(kl).sum()) if kl_fw else 0
    return InUseKL(
        contexts=tuple(contexts),
        kl=kl,
        age=probed["age"],
        since_scratch=probed["since_scratch"],
        log=log,
        probe_forwards=checks * kl_fw,
    )


def _finite(rec: InUseKL, context: str) -> tuple[np.ndarray, np.ndarray]:
    """(KL values, ages) of the steps where the context's KL was computed: [M], [M]."""
    kl = rec.context_kl(context)
    ok = np.isfinite(kl)
    return kl[ok], rec.age[ok]


def in_use_thresholds(
    rec: InUseKL,
    context: str,
    future_quantile: float = 0.9,
    scratch_quantile: float = 0.99,
    scratch_margin: float = 1.0,
) -> tuple[float, float]:
    """(future, scratch) thresholds from quantiles of the in-use KL of one context.

    As `replan.thresholds_from_kl`, on every recorded step (all plan ages pooled).
    """
    kl, _ = _finite(rec, context)
    return rp.thresholds_from_kl(kl, future_quantile, scratch_quantile, scratch_margin)


def quantiles_by_age(
    rec: InUseKL, context: str, quantile: float, edges: Sequence[int]
) -> list[dict[str, float]]:
    """The KL quantile per plan-age bin [edges[i], edges[i+1]) (per-age thresholds).

    Returns:
      one dict per bin: {"age_from", "age_to", "n", "quantile"} (quantile NaN if n = 0).
    """
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile={quantile}; expected a value in [0, 1].")
    edges = [int(e) for e in edges]
    if len(edges) < 2 or any(b <= a for a, b in itertools.pairwise(edges)):
        raise ValueError(f"edges {edges}; expected >= 2 strictly increasing ages.")
    kl, age = _finite(rec, context)
    rows = []
    for lo, hi in itertools.pairwise(edges):
        sel = kl[(age >= lo) & (age < hi)]
        q = float(np.quantile(sel, quantile)) if sel.size else math.nan
        rows.append({"age_from": lo, "age_to": hi, "n": int(sel.size), "quantile": q})
    return rows


def with_age_normalized(rec: InUseKL, edges: Sequence[int]) -> InUseKL:
    """`rec` plus, per context c, a context "c/age": L_t over the median L of its age bin.

    What a healthy plan of a given age scores grows with the age (tracking error piles
    up); dividing by the median of the plan's age bin [edges[i], edges[i+1]) asks instead
    whether the plan scores worse than plans of its age usually do. The medians are taken
    on `rec` itself (an in-sample diagnostic).
    """
    edges = [int(e) for e in edges]
    extra = []
    for c in rec.contexts:
        kl = rec.context_kl(c)
        out = np.full_like(kl, np.nan)
        for row in quantiles_by_age(rec, c, 0.5, edges):
            sel = (rec.age >= row["age_from"]) & (rec.age < row["age_to"]) & np.isfinite(kl)
            if row["n"] and row["quantile"] > 0:
                out[sel] = kl[sel] / row["quantile"]
        extra.append(out)
    names = rec.contexts + tuple(f"{c}/age" for c in rec.contexts)
    return rec._replace(contexts=names, kl=np.concatenate([rec.kl, np.stack(extra, -1)], -1))


def calibrate_in_use(
    loaded,
    base: rp.ReplanConfig,
    eval_env,
    keys: jax.Array,
    *,
    episodes: rp.ReplanConfig | None = None,
    future_quantile: float = 0.9,
    scratch_quantile: float = 0.99,
    scratch_margin: float = 1.0,
    model: model_lib.DiffusionModel | None = None,
    controller: str | None = None,
):
    """RDM thresholds from quantiles of the KL of plans in use (all ages pooled).

    Calibration episodes run in `eval_env` (its ε included) with `episodes`' planner and
    record L_t in `base.kl_context` at every step (`record_in_use_kl`); the thresholds are
    quantiles of that sample (`in_use_thresholds`).

    Args:
      loaded: the checkpoint (`checkpoint.Checkpoint`).
      base: the evaluated RDM/RPDM config (its kl_steps, kl_context, guidance are used).
      eval_env: an `evaluation.EvalEnv` (env, episode_length, goal_fn).
      keys: [B] calibration episode keys (disjoint from the evaluation's).
      episodes: how the calibration episodes replan; default open loop (`base` as
        "diffuser" with scratch_interval 0: plans of every age, no likelihood trigger).
      model: networks (default `build_model(loaded.config)`).
      controller: the episodes' controller (`planner.make_planner`; Maze2D: "pd").

    Returns:
      `Calibration` with source "in_use", kl = the pooled [M] sample and
      forwards = the episodes' forwards plus the recorded checks'.
    """
    episodes = episodes or dataclasses.replace(base, method="diffuser", scratch_interval=0)
    rec = record_in_use_kl(
        loaded,
        episodes,
        eval_env,
        keys,
        contexts=(base.kl_context,),
        model=model,
        controller=controller,
    )
    kl, _ = _finite(rec, base.kl_context)
    future, scratch = rp.thresholds_from_kl(kl, future_quantile, scratch_quantile, scratch_margin)
    return Calibration(future, scratch, kl, rec.forwards, CalibrationSource.IN_USE)


def calibration_starts(eval_env: Any, key: jax.Array, m: int):
    """M start states from env resets: (obs [M, obs_dim], goals [M, obs_dim] | None).

    Args:
      eval_env: an `evaluation.EvalEnv` (its env's reset and goal_fn are used).
      key: PRNG key of the M resets.
      m: M >= 1.
    """
    if m < 1:
        raise ValueError(f"calibration needs >= 1 start state; got m={m}.")
    states = jax.jit(jax.vmap(eval_env.env.reset))(jax.random.split(key, m))
    goals = None if eval_env.goal_fn is None else jax.vmap(eval_env.goal_fn)(states)
    return states.obs, goals


def calibrate_thresholds(
    loaded: ckpt.Checkpoint,
    base: rp.ReplanConfig,
    obs: jax.Array,
    key: jax.Array,
    goals: jax.Array | None = None,
    *,
    future_quantile: float = 0.9,
    scratch_quantile: float = 0.99,
    scratch_margin: float = 1.0,
    model: model_lib.DiffusionModel | None = None,
    controller: str | None = None,
) -> Calibration:
    """RDM thresholds from quantiles of the KL of fresh, exactly executed plans.

    From each of the M start states, plan from scratch, step once observing exactly the
    planned next state, and record the KL L_1 the planner computes (`planner.fresh_plan_kl`).
    Such plans went as planned, so thresholds above most of their KLs fire only when the
    execution leaves what the model finds likely: future = q(future_quantile), scratch =
    scratch_margin × q(scratch_quantile) (`replan.thresholds_from_kl`).

    Args:
      loaded: the checkpoint.
      base: a ReplanConfig whose kl_steps, temperature, guidance and n_scratch are used
        (the method is set to "rdm"; its thresholds are ignored).
      obs: [M, obs_dim] start states (env resets, `calibration_starts`, or dataset states).
      key: PRNG key of the fresh plans (use keys disjoint from the evaluation seeds).
      goals: [M, obs_dim] goals for goal-conditioned planners.
      model: networks (default `build_model(loaded.config)`).
      controller: the planner's controller (`planner.make_planner`; Maze2D: "pd"). The KL
        does not depend on it (the second step observes the planned state).

    Returns:
      Calibration, with forwards = M × (a scratch plan + one likelihood check).
    """
    # The first step plans from scratch whatever the thresholds; the second is a check only.
    cfg = dataclasses.replace(base, method="rdm")
    model = model or model_lib.build_model(loaded.config)
    planner = planner_lib.make_planner(model, loaded.normalizers, cfg, controller=controller)
    kl = np.asarray(planner_lib.fresh_plan_kl(planner, loaded.params, obs, key, goals))
    future, scratch = rp.thresholds_from_kl(kl, future_quantile, scratch_quantile, scratch_margin)
    spec = planner.spec
    scratch_fw = int(spec.forwards_table[rp.Decision.SCRATCH])
    forwards = int(obs.shape[0]) * (scratch_fw + spec.kl_forwards)
    return Calibration(future, scratch, kl, forwards, CalibrationSource.FRESH)
