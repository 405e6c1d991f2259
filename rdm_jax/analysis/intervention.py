"""One locomotion episode with a push mid-episode: the push, the decisions around it, frames.

`analysis.pushed_episode` calibrates, runs and writes one episode with this module:

* `EpisodeOptions`: what to run and where to write it (validated);
* `record_pushed_episode`: the episode with `envs.wrappers.InterventionWrapper` adding the push
  payload to qvel after the physics of env step `push_step`, recorded with
  `calibration.record_in_use_kl` (the method's planner plus a probe of the RDM context's KL);
  `summarize_pushed_episode`: its record, push and decisions around the push;
* `push_record`, `around_push`, `per_step_lists`: what the episode JSON holds.

The files an episode writes (KL curve, GIF frames, episode.json) are `intervention_files`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import ml_collections
import numpy as np

from rdm_jax import calibration, evaluation, provenance, rollout
from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import records as records_lib
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.enums import CalibrationSource
from rdm_jax.envs.wrappers import Intervention, InterventionWrapper

DEFAULT_CHECKPOINT = os.path.join(
    provenance.REPO_ROOT, "rdm_jax", "checkpoints", "hopper-medium-expert"
)
DECISION_NAMES = {int(d): d.name.lower() for d in rp.Decision}  # keep/future/scratch/past
CALIBRATION_SOURCES = tuple(m.value for m in CalibrationSource)


@dataclasses.dataclass(frozen=True)
class EpisodeOptions:
    """What to run and where to write it (the script's flags, typed).

    Attributes:
      checkpoint: planner checkpoint (a shipped export or a workdir).
      out: output folder ("" = results/<dataset>/intervention/<method>).
      method: replanning method (`replan.METHODS`; e.g. "rdm", or "dd" for contrast).
      push_step: env step whose physics is followed by the push (1 <= push_step < T).
      push: one float (qvel[0] += push, m/s) or nv floats (qvel += push).
      epsilon: random-action probability of the episode (and of the calibration episodes).
      seed: episode seed (key fold_in(PRNGKey(seed), 0)); must differ from the
        calibration seed. 101: the shipped hopper's unpushed RDM episode lives 1000 steps.
      episode_length: T, env steps.
      calibrate: calibrate the RDM thresholds (else config.replan's thresholds).
      calibration_source: "in_use" or "fresh" (`protocol.CalibrationPlan.source`).
      calibration_interval: in-use calibration: scratch every k steps (0: open loop).
      calibration_episodes: in-use calibration: episodes.
      window: steps before / after the push whose decisions `around_push` counts.
      video: write episode.gif.
      video_every: render every k-th step.
      video_width, video_height: GIF size in pixels.
      overwrite: replace the files of an earlier run in `out`.
    """

    checkpoint: str = DEFAULT_CHECKPOINT
    out: str = ""
    method: str = "rdm"
    push_step: int = 300
    push: tuple[float, ...] = (-1.5,)
    epsilon: float = 0.0
    seed: int = 101
    episode_length: int = 1000
    calibrate: bool = True
    calibration_source: str = "in_use"
    calibration_interval: int = 8
    calibration_episodes: int = 2
    window: int = 30
    video: bool = True
    video_every: int = 4
    video_width: int = 160
    video_height: int = 120
    overwrite: bool = False

    def validate(self) -> None:
        """Raises ValueError naming the first bad option and what was expected."""
        if self.episode_length < 2:
            raise ValueError(f"episode_length={self.episode_length}; expected >= 2.")
        if not 1 <= self.push_step < self.episode_length:
            raise ValueError(
                f"push_step={self.push_step}; expected 1 <= push_step < episode_length="
                f"{self.episode_length} (the push follows env step push_step)."
            )
        if not self.push or not all(math.isfinite(p) for p in self.push):
            raise ValueError(f"push={list(self.push)}; expected one or nv finite floats.")
        if self.method not in rp.METHODS:
            raise ValueError(f"method={self.method!r}; expected one of {rp.METHODS}.")
        if self.calibration_source not in CALIBRATION_SOURCES:
            raise ValueError(
                f"calibration_source={self.calibration_source!r}; expected one of "
                f"{CALIBRATION_SOURCES}."
            )
        for name in ("calibration_interval", "window"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)}; expected >= 0.")
        for name in ("calibration_episodes", "video_every", "video_width", "video_height"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}; expected >= 1.")


def push_payload(push: Sequence[float], nv: int) -> tuple[float, ...]:
    """The qvel payload [nv] of `--push`: one value goes to qvel[0] (root forward velocity).

    Raises:
      ValueError: neither 1 nor nv values.
    """
    push = tuple(float(p) for p in push)
    if len(push) == 1:
        return (push[0],) + (0.0,) * (nv - 1)
    if len(push) != nv:
        raise ValueError(
            f"push has {len(push)} values {list(push)}; expected 1 (root forward velocity) "
            f"or nv={nv} (the whole qvel)."
        )
    return push


def _window(
    decision: np.ndarray, alive: np.ndarray, kls: dict[str, np.ndarray], lo: int, hi: int
) -> dict[str, Any]:
    """Decisions of each kind and KL statistics over the alive steps [lo, hi)."""
    d, a = decision[lo:hi], alive[lo:hi]
    out: dict[str, Any] = {"steps": int(a.sum())}
    out.update({name: int(((d == k) & a).sum()) for k, name in DECISION_NAMES.items()})
    for name, kl in kls.items():
        v = kl[lo:hi][a & np.isfinite(kl[lo:hi])]
        out[name] = {
            "n": int(v.size),
            "mean": float(v.mean()) if v.size else math.nan,
            "max": float(v.max()) if v.size else math.nan,
        }
    return out


def around_push(log, kl_probe: np.ndarray, push_step: int, window: int) -> dict[str, Any]:
    """Decision counts and KL (rule's and probe's) in `window` steps before / from the push.

    "before" = steps [push_step − window, push_step), "after" = [push_step, push_step +
    window): the decision at step push_step is the first to see the pushed state.

    Args:
      log: one episode's numpy EpisodeLog [T, ...]; kl_probe: [T].
    """
    decision, alive = np.asarray(log.decision), np.asarray(log.alive, bool)
    kls = {"kl": np.asarray(log.kl, np.float64), "kl_probe": np.asarray(kl_probe, np.float64)}
    lo, hi = max(0, push_step - window), push_step + window
    return {
        "window": window,
        "before": _window(decision, alive, kls, lo, push_step),
        "after": _window(decision, alive, kls, push_step, hi),
    }


def push_record(log, push_step: int, payload: Sequence[float], obs_dim: int) -> dict[str, Any]:
    """The push as it happened: step, payload, whether it fired, observed qvel around it.

    Args:
      log: one episode's numpy EpisodeLog [T, ...]; push_step: the push follows this env
        step's physics; payload: [nv] qvel payload; obs_dim: observation size (the last nv
        entries are the observed, clipped qvel).
    """
    alive = np.asarray(log.alive, bool)
    vel = slice(obs_dim - len(payload), None)  # observed (clipped) qvel
    return {
        "step": push_step,
        "kind": "push",
        "payload": list(payload),
        # The push follows the physics of env step push_step, taken at log row push_step − 1.
        "fired": bool(alive[push_step - 1]),
        "observed_at": push_step,  # log row whose observation is the first pushed state
        "seen_by_planner": bool(alive[push_step]),
        "obs_qvel_before": log.obs[push_step - 1, vel].tolist(),
        "obs_qvel_at": log.obs[push_step, vel].tolist(),
    }


def per_step_lists(log, kl_probe: np.ndarray) -> dict[str, list]:
    """The JSON's per-step columns, each [T]."""
    return {
        "kl": np.asarray(log.kl).tolist(),
        "kl_probe": np.asarray(kl_probe).tolist(),
        "decision": [DECISION_NAMES[int(d)] for d in log.decision],
        "reward": np.asarray(log.reward).tolist(),
        "alive": np.asarray(log.alive, bool).tolist(),
        "done": np.asarray(log.done).tolist(),
        "forwards": np.asarray(log.forwards).tolist(),
        "distance": np.asarray(log.distance).tolist(),
    }


def default_out(meta: dict[str, Any], env_name: str, method: str) -> str:
    """results/<dataset>/intervention/<method> (dataset from the checkpoint's meta)."""
    dataset = meta.get("extra", {}).get("dataset_metadata", {}).get("dataset") or env_name
    return os.path.join(provenance.REPO_ROOT, "results", dataset, "intervention", method)


def episode_config(config: ml_collections.ConfigDict, env_name: str, opts: EpisodeOptions):
    """A copy of `config` with the env, ε, T and calibration settings of `opts`."""
    c = config.copy_and_resolve_references()
    c.env_name = env_name
    c.eval.env_name = ""
    c.eval.epsilon = opts.epsilon
    c.eval.episode_length = opts.episode_length
    c.eval.calibrate = opts.calibrate
    c.eval.calibration_source = opts.calibration_source
    c.eval.calibration_interval = opts.calibration_interval
    c.eval.calibration_episodes = opts.calibration_episodes
    return c


class PushedEpisode(NamedTuple):
    """One pushed episode as recorded.

    Attributes:
      rec: the `calibration.InUseKL` of the run ([1, T] arrays, the probe's KL [1, T, 1]).
      log: the numpy `rollout.EpisodeLog` of the episode, [T, ...].
      kl_probe: [T] the probe's KL of the plan in use (RDM's likelihood context).
      record: the episode's `records.episode_records` row (return, score, forwards, ...).
      push: `push_record` of the episode.
      around: `around_push` of the episode.
    """

    rec: calibration.InUseKL
    log: rollout.EpisodeLog
    kl_probe: np.ndarray
    record: dict[str, Any]
    push: dict[str, Any]
    around: dict[str, Any]


def record_pushed_episode(
    loaded,
    eval_env: evaluation.EvalEnv,
    setting: rp.ReplanConfig,
    rdm: rp.ReplanConfig,
    opts: EpisodeOptions,
    payload: Sequence[float],
) -> calibration.InUseKL:
    """Runs ONE episode (key fold_in(PRNGKey(opts.seed), 0)) pushed after `opts.push_step`.

    Args:
      loaded: the checkpoint (`checkpoint.Checkpoint`).
      eval_env: the unpushed `evaluation.EvalEnv`; the push wraps its env.
      setting: how the episode replans; rdm: the RDM config whose likelihood context the
        probe records.
      opts: the episode's options; payload: [nv] qvel payload (`push_payload`).

    Returns:
      The run's `calibration.InUseKL` ([1, T] arrays; the probe's KL [1, T, 1]).
    """
    schedule = (Intervention(opts.push_step, "push", tuple(payload)),)
    pushed = eval_env._replace(env=InterventionWrapper(eval_env.env, schedule=schedule))
    keys, _ = evaluation.episode_keys((opts.seed,), 1)
    model = model_lib.build_model(loaded.config)
    return calibration.record_in_use_kl(
        loaded, setting, pushed, keys, contexts=(rdm.kl_context,), model=model
    )


def summarize_pushed_episode(
    rec: calibration.InUseKL,
    loaded,
    setting: rp.ReplanConfig,
    opts: EpisodeOptions,
    payload: Sequence[float],
    wall_time_s: float,
) -> PushedEpisode:
    """The record, push and decisions around it of `record_pushed_episode`'s run `rec`.

    Args:
      wall_time_s: the episode's compile + run time, recorded in its record.
    """
    _, pairs = evaluation.episode_keys((opts.seed,), 1)
    model = model_lib.build_model(loaded.config)
    planner = planner_lib.make_planner(model, loaded.normalizers, setting)
    label = settings_lib.setting_label(setting)
    env_name = loaded.config.env_name
    wall = np.array([wall_time_s])
    record = records_lib.episode_records(rec.log, planner, "map", env_name, label, pairs, wall)[0]
    log = rollout.EpisodeLog(*(np.asarray(v)[0] for v in rec.log))  # one episode, [T, ...]
    kl_probe = rec.kl[0, :, 0]  # [T]
    push = push_record(log, opts.push_step, payload, loaded.config.obs_dim)
    around = around_push(log, kl_probe, opts.push_step, opts.window)
    return PushedEpisode(rec, log, kl_probe, record, push, around)
