"""Calibrate, then evaluate: RDM's thresholds from one calibration, used by every setting.

The protocol every table follows (`experiments/evaluate.py`, the sweep, the pushed episode
of `analysis.intervention`, the Maze2D GIF): the thresholds come from KL values drawn on a
calibration seed that no evaluation episode uses, once; each setting that reads the
likelihood gets them; the calibration's forwards are charged once to each such setting.

* `CalibrationPlan`: how to calibrate (source, seed, sizes, quantiles), typed;
* `calibrate`: runs it, fresh plans from env resets or the plans in use in episodes;
* `with_thresholds`: settings with the calibrated thresholds where they use the likelihood;
* `calibration_forwards`, `calibration_meta`: what a results folder records of it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
from absl import logging

from rdm_jax import calibration, evaluation
from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.enums import CalibrationSource


@dataclasses.dataclass(frozen=True)
class CalibrationPlan:
    """How RDM's thresholds are calibrated (`config.eval.calibration_*`, typed).

    Attributes:
      source: `CalibrationSource.FRESH`: the KL L_1 of fresh plans from `states` env
        resets; `IN_USE`: the KL of the plan in use at every step of `episodes` episodes in
        the evaluation env (its ε included), in the RDM config's `kl_context`, that plan
        from scratch every `interval` steps (0: open loop, so plan ages up to H − 1).
      seed: the calibration seed; no evaluation seed may equal it.
      states: fresh: M, the start states (one plan each).
      episodes: in use: the episodes.
      interval: in use: the episodes' scratch interval.
      future_quantile: the future threshold is this quantile of the KL sample.
      scratch_quantile, scratch_margin: the scratch threshold is `scratch_margin` × this
        quantile.
    """

    source: CalibrationSource = CalibrationSource.FRESH
    seed: int = 9000
    states: int = 64
    episodes: int = 8
    interval: int = 0
    future_quantile: float = 0.9
    scratch_quantile: float = 0.99
    scratch_margin: float = 1.0

    def __post_init__(self):
        if not isinstance(self.source, CalibrationSource):
            allowed = tuple(m.value for m in CalibrationSource)
            raise ValueError(
                f"CalibrationPlan.source={self.source!r}; expected a CalibrationSource {allowed}."
            )


def calibrate(
    loaded: ckpt.Checkpoint,
    eval_env: evaluation.EvalEnv,
    rdm: rp.ReplanConfig,
    plan: CalibrationPlan,
    eval_seeds: Sequence[int],
    controller: str | None = None,
    model: model_lib.DiffusionModel | None = None,
) -> calibration.Calibration:
    """RDM's thresholds from `plan`'s KL sample, on keys disjoint from `eval_seeds`.

    Args:
      loaded: the checkpoint.
      eval_env: the evaluation env (in-use episodes run in it, fresh starts are its resets).
      rdm: the RDM config whose likelihood (steps, context, guidance) is calibrated.
      plan: how (`CalibrationPlan`).
      eval_seeds: the evaluation seeds, none equal to `plan.seed`.
      controller: the action controller (`planner.make_planner`; None: the model's own).
      model: the `DiffusionModel` (None: built from `loaded.config`).

    Returns:
      The `calibration.Calibration` (thresholds, the KL sample [M], forwards, source).

    Raises:
      ValueError: `plan.seed` is one of `eval_seeds` (the message names it).
    """
    settings_lib.check_disjoint_seeds(eval_seeds, plan.seed)
    quantiles = dict(
        future_quantile=plan.future_quantile,
        scratch_quantile=plan.scratch_quantile,
        scratch_margin=plan.scratch_margin,
    )
    if plan.source is CalibrationSource.IN_USE:
        keys, _ = evaluation.episode_keys((plan.seed,), plan.episodes)
        episodes = dataclasses.replace(rdm, method="diffuser", scratch_interval=plan.interval)
        cal = calibration.calibrate_in_use(
            loaded,
            rdm,
            eval_env,
            keys,
            episodes=episodes,
            controller=controller,
            model=model,
            **quantiles,
        )
    else:
        start_key, plan_key = jax.random.split(jax.random.PRNGKey(plan.seed))
        obs, goals = calibration.calibration_starts(eval_env, start_key, plan.states)
        cal = calibration.calibrate_thresholds(
            loaded, rdm, obs, plan_key, goals, controller=controller, model=model, **quantiles
        )
    logging.info(
        "Calibrated RDM thresholds from %d %s KL values (seed %d, %d forwards): future %.4g "
        "(q%.3g), scratch %.4g (q%.3g × %.3g).",
        len(cal.kl),
        cal.source,
        plan.seed,
        cal.forwards,
        cal.future_threshold,
        plan.future_quantile,
        cal.scratch_threshold,
        plan.scratch_quantile,
        plan.scratch_margin,
    )
    return cal


def with_thresholds(
    settings: Sequence[rp.ReplanConfig], cal: calibration.Calibration | None
) -> list[rp.ReplanConfig]:
    """`settings` with `cal`'s thresholds wherever they use the likelihood (as given if None)."""
    if cal is None:
        return list(settings)
    thresholds = dict(
        future_threshold=cal.future_threshold, scratch_threshold=cal.scratch_threshold
    )
    return [dataclasses.replace(s, **thresholds) if s.uses_likelihood else s for s in settings]


def calibration_forwards(
    settings: dict[str, rp.ReplanConfig], cal: calibration.Calibration | None
) -> dict[str, int]:
    """Per setting label: the calibration forwards its thresholds cost (0 if none used).

    Recorded once per setting in meta.json (not per episode): a calibrated setting is
    charged the whole calibration once, however many episodes it then runs.
    """
    used = cal is not None
    return {k: cal.forwards if used and c.uses_likelihood else 0 for k, c in settings.items()}


def calibration_meta(
    plan: CalibrationPlan, cal: calibration.Calibration | None
) -> dict[str, Any] | None:
    """JSON-able record of a calibration (None if none ran); `kl` is the sample [M]."""
    if cal is None:
        return None
    in_use = cal.source == CalibrationSource.IN_USE
    return {
        "source": cal.source,
        "forwards": cal.forwards,  # per-sample denoiser forwards, spent once
        "seed": plan.seed,
        "states": plan.states if cal.source == CalibrationSource.FRESH else None,
        "episodes": plan.episodes if in_use else None,
        "interval": plan.interval if in_use else None,
        "future_quantile": plan.future_quantile,
        "scratch_quantile": plan.scratch_quantile,
        "scratch_margin": plan.scratch_margin,
        "future_threshold": cal.future_threshold,
        "scratch_threshold": cal.scratch_threshold,
        "kl": [float(v) for v in cal.kl],
    }
