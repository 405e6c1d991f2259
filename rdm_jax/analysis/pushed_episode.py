"""One pushed locomotion episode, start to end: calibrate, run, write its files.

`scripts/intervention_episode.py` parses its flags into `intervention.EpisodeOptions`, builds
the checkpoint, env and settings from an experiment config, and calls:

* `output_folder`: checks the options and the checkpoint before anything loads, and
  picks the output folder (refusing earlier results unless `overwrite`);
* `run_pushed_episode`: RDM's thresholds from `protocol.calibrate` on the unpushed env
  (`calibrated`), then `intervention.record_pushed_episode`, then the KL curve, the GIF
  and episode.json (`intervention_files`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from typing import Any

from absl import logging

from rdm_jax import calibration, evaluation, protocol, results_io, tasks
from rdm_jax import checkpoint as ckpt
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.analysis import intervention
from rdm_jax.analysis import intervention_files as files
from rdm_jax.analysis.intervention import EpisodeOptions
from rdm_jax.envs import render
from rdm_jax.tasks import Domain


def output_folder(opts: EpisodeOptions) -> tuple[str, str]:
    """(the checkpoint's env name, the output folder), checked before anything loads.

    Raises:
      ValueError: a bad option (naming the value) or a checkpoint that is no locomotion
        planner. FileExistsError: the folder holds an earlier run's files and not
        `opts.overwrite`.
    """
    opts.validate()
    meta = ckpt.read_meta(opts.checkpoint)
    env_name = meta["model_config"]["env_name"]
    task = tasks.find(env_name)
    if task is None or task.domain is not Domain.LOCOMOTION:
        raise ValueError(
            f"The checkpoint at {opts.checkpoint!r} plans for {env_name!r}; expected a "
            f"locomotion planner {tasks.names(Domain.LOCOMOTION)}."
        )
    out = opts.out or intervention.default_out(meta, env_name, opts.method)
    if not opts.overwrite and any(os.path.exists(os.path.join(out, f)) for f in files.FILES):
        raise FileExistsError(f"{out!r} already holds results; pass --overwrite to replace them.")
    return env_name, out


def calibrated(
    loaded: ckpt.Checkpoint,
    eval_env: evaluation.EvalEnv,
    setting: rp.ReplanConfig,
    rdm: rp.ReplanConfig,
    plan: protocol.CalibrationPlan,
    opts: EpisodeOptions,
    controller: str | None = None,
) -> tuple[rp.ReplanConfig, rp.ReplanConfig, calibration.Calibration | None]:
    """(the episode's ReplanConfig, RDM's ReplanConfig, Calibration | None).

    With `opts.calibrate`, RDM's thresholds come from `protocol.calibrate` (on the unpushed
    env, `plan.seed` disjoint from `opts.seed`) and replace those of a method that uses the
    likelihood; for other methods they are only drawn for reference.

    Raises:
      ValueError: `opts.seed` equals `plan.seed`.
    """
    if not opts.calibrate:
        settings_lib.check_disjoint_seeds((opts.seed,), plan.seed)
        return setting, rdm, None
    cal = protocol.calibrate(loaded, eval_env, rdm, plan, (opts.seed,), controller)
    (setting,) = protocol.with_thresholds([setting], cal)
    thresholds = dict(
        future_threshold=cal.future_threshold, scratch_threshold=cal.scratch_threshold
    )
    rdm = dataclasses.replace(rdm, **thresholds)
    return setting, rdm, cal


def run_pushed_episode(
    loaded: ckpt.Checkpoint,
    eval_env: evaluation.EvalEnv,
    setting: rp.ReplanConfig,
    rdm: rp.ReplanConfig,
    plan: protocol.CalibrationPlan,
    opts: EpisodeOptions,
    out: str,
    *,
    controller: str | None = None,
    argv: Sequence[str] = (),
    load_s: float = 0.0,
) -> tuple[dict[str, Any], Any]:
    """Calibrates, runs the pushed episode, writes episode.json, kl_curve.png, episode.gif.

    Args:
      loaded: the locomotion checkpoint; eval_env: its unpushed evaluation env (ε, T of
        `opts`).
      setting: how the episode replans (`opts.method`); rdm: RDM's config (the probe's
        likelihood context, the thresholds drawn).
      plan: the calibration (used when `opts.calibrate`; its seed is checked either way).
      opts: see `EpisodeOptions`; out: the output folder (`output_folder`).
      controller: the calibration planners' controller (None: the model's own).
      argv: the command line, recorded (repository-relative) in the JSON.
      load_s: the time spent loading, recorded in the JSON's timing.

    Returns:
      (the episode.json content (per-step lists [T]), the numpy EpisodeLog [T, ...]).
    """
    env_name = loaded.config.env_name
    paths = {f: os.path.join(out, f) for f in files.FILES}
    payload = intervention.push_payload(opts.push, int(eval_env.env.sys.nv))
    start = time.perf_counter()
    clock = [("start", start - load_s), ("load", start)]
    setting, rdm, cal = calibrated(loaded, eval_env, setting, rdm, plan, opts, controller)
    clock.append(("calibration", time.perf_counter()))
    rec = intervention.record_pushed_episode(loaded, eval_env, setting, rdm, opts, payload)
    clock.append(("episode", time.perf_counter()))  # compile + run, probe included
    wall = clock[-1][1] - clock[-2][1]
    episode = intervention.summarize_pushed_episode(rec, loaded, setting, opts, payload, wall)

    os.makedirs(out, exist_ok=True)
    files.plot_episode(paths["kl_curve.png"], episode, setting, rdm, opts, payload, env_name)
    clock.append(("plot", time.perf_counter()))
    if opts.video:
        fps = min(50.0, 1.0 / (float(eval_env.env.dt) * opts.video_every))
        frames = files.episode_frames(eval_env.env, episode.log, opts)
        render.write_video(frames, paths["episode.gif"], fps)
    clock.append(("video", time.perf_counter()))

    cal_meta = protocol.calibration_meta(plan, cal)
    if cal_meta is not None:
        cal_meta["n_kl"] = len(cal_meta.pop("kl"))
    timing = {k: t - clock[i][1] for i, (k, t) in enumerate(clock[1:])}
    result = files.episode_json(
        episode,
        env_name=env_name,
        checkpoint_step=loaded.meta["step"],
        setting=setting,
        rdm=rdm,
        opts=opts,
        out=out,
        cal_meta=cal_meta,
        calibration_forwards=cal.forwards if cal is not None and setting.uses_likelihood else 0,
        argv=argv,
        timing_s={**timing, "total": clock[-1][1] - clock[0][1]},
    )
    results_io.write_json(paths["episode.json"], result)
    record, push, around = episode.record, episode.push, episode.around
    logging.info(
        "%s: return %.1f (score %.1f), %d steps, push at %d %s; before / after: %s / %s. Wrote %s.",
        f"{env_name} {opts.method}",
        record["return"],
        record["normalized_score"],
        record["length"],
        opts.push_step,
        "fired" if push["fired"] else "never fired (the episode ended before)",
        around["before"],
        around["after"],
        out,
    )
    return result, episode.log
