"""One locomotion episode with a push mid-episode: per-step KL and decisions, a plot, a GIF.

  python scripts/intervention_episode.py --checkpoint=rdm_jax/checkpoints/hopper-medium-expert \
      [--method=rdm|dd] [--push_step=300] [--push=-1.5] [--seed=101] [--out=DIR]

The measured runs and their numbers: results/<dataset>/intervention/README.md.

Loads a shipped locomotion planner, calibrates the RDM thresholds as `experiments/evaluate.py`
does (`from_config.calibrate`, on the unpushed env; default: KL of the plans in use in 2
episodes that plan from scratch every 8 steps), then runs ONE episode (key
fold_in(PRNGKey(seed), 0), as `evaluate` keys episode 0 of a seed) in which
`envs.wrappers.InterventionWrapper` adds the push payload to qvel after the physics of env
step `push_step`: observation `push_step` is the first pushed state the planner sees.

`--push` is one number (added to the root's forward velocity qvel[0], m/s; negative pushes
backwards) or nv numbers (the whole qvel payload; hopper nv = 6, walker2d nv = 9).

The episode runs with `calibration.record_in_use_kl`: the method's own planner, plus a probe
that records the KL of the plan in use in the RDM config's likelihood context at every step
(it does not change the episode). `kl` is what the replanning rule saw (NaN where it did
not check, and always for methods that ignore the likelihood); `kl_probe` is the probe's,
for every method (for RDM it equals `kl` wherever the rule checked).

The episode and the push are `rdm_jax.analysis.intervention`, what is written
`rdm_jax.analysis.intervention_files`; this script loads, calibrates (through
`experiments.from_config`) and writes.

Writes to `--out` (default results/<dataset>/intervention/<method>/):
  episode.json  per-step KL, decision, reward, alive; the push; totals; flags; timing;
  kl_curve.png  KL over time with the thresholds, replans by kind, the push as a line;
  episode.gif   the episode, every --video_every-th step, pushed frames framed in red.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")  # Before mujoco's first import (render.py).
# `python scripts/intervention_episode.py` from anywhere: the repository root holds
# `experiments` (the editable install maps `rdm_jax` only).
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import from_config, quiet_logs, results_folder
from rdm_jax import checkpoint as ckpt
from rdm_jax import envs, provenance, results_io
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.analysis import intervention
from rdm_jax.analysis import intervention_files as files
from rdm_jax.analysis.intervention import EpisodeOptions
from rdm_jax.analysis.intervention_files import FILES
from rdm_jax.envs import render

DEFAULT_CONFIG = os.path.join(provenance.REPO_ROOT, "experiments", "configs", "locomotion.py")


def calibrated(config, loaded, eval_env, method: str, seed: int):
    """(the method's ReplanConfig, RDM's ReplanConfig, Calibration | None).

    With `config.eval.calibrate`, RDM's thresholds come from `from_config.calibrate` (on
    the unpushed env, seeds disjoint from `seed`) and replace those of a method that uses
    the likelihood; for other methods they are only drawn for reference.
    """
    setting = from_config.replan_config(config, method)
    rdm = from_config.replan_config(config, "rdm")
    if not config.eval.calibrate:
        settings_lib.check_disjoint_seeds((seed,), config.eval.calibration_seed)
        return setting, rdm, None
    cal = from_config.calibrate(config, loaded, eval_env, (seed,))
    thresholds = dict(
        future_threshold=cal.future_threshold, scratch_threshold=cal.scratch_threshold
    )
    rdm = dataclasses.replace(rdm, **thresholds)
    if setting.uses_likelihood:
        setting = dataclasses.replace(setting, **thresholds)
    return setting, rdm, cal


def run_intervention(
    config: ml_collections.ConfigDict, opts: EpisodeOptions, argv: Sequence[str] = ()
) -> tuple[dict[str, Any], Any]:
    """Calibrates, runs the pushed episode, writes episode.json, kl_curve.png, episode.gif.

    Args:
      config: an experiment config (`experiments/configs/locomotion.py`); its env, ε, T and
        calibration settings are replaced by `opts`'.
      opts: see `EpisodeOptions`.
      argv: the command line, recorded (repository-relative) in the JSON.

    Returns:
      (the episode.json content (per-step lists [T]), the numpy EpisodeLog [T, ...]).

    Raises:
      ValueError: bad options (naming the value), a non-locomotion checkpoint, or a seed
        equal to the calibration seed. FileExistsError: `out` holds results and not
        `overwrite`.
    """
    opts.validate()
    clock = [("start", time.perf_counter())]
    meta = ckpt.read_meta(opts.checkpoint)
    env_name = meta["model_config"]["env_name"]
    if env_name not in envs.LOCOMOTION_ENVS:
        raise ValueError(
            f"The checkpoint at {opts.checkpoint!r} plans for {env_name!r}; expected a "
            f"locomotion planner {envs.LOCOMOTION_ENVS}."
        )
    out = opts.out or intervention.default_out(meta, env_name, opts.method)
    paths = {f: os.path.join(out, f) for f in FILES}
    if not opts.overwrite and any(os.path.exists(p) for p in paths.values()):
        raise FileExistsError(f"{out!r} already holds results; pass --overwrite to replace them.")
    config = intervention.episode_config(config, env_name, opts)
    loaded, eval_env = from_config.load_for_eval(config, opts.checkpoint)
    payload = intervention.push_payload(opts.push, int(eval_env.env.sys.nv))
    clock.append(("load", time.perf_counter()))
    setting, rdm, cal = calibrated(config, loaded, eval_env, opts.method, opts.seed)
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

    cal_meta = results_folder.calibration_meta(config, cal)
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


def define_flags() -> None:
    """The script's flags (defined only when run as a script)."""
    d = EpisodeOptions()
    config_flags.DEFINE_config_file("config", DEFAULT_CONFIG, "Experiment config file.")
    flags.DEFINE_string("checkpoint", d.checkpoint, "Locomotion planner checkpoint.")
    flags.DEFINE_string("out", d.out, "Output folder (default results/<dataset>/intervention/<m>).")
    flags.DEFINE_string("method", d.method, f"Replanning method, one of {rp.METHODS}.")
    flags.DEFINE_integer("push_step", d.push_step, "The push follows this env step's physics.")
    flags.DEFINE_list(
        "push", [str(p) for p in d.push], "One float (qvel[0] += push) or nv floats (qvel +=)."
    )
    flags.DEFINE_float("epsilon", d.epsilon, "Random-action probability.")
    flags.DEFINE_integer("seed", d.seed, "Episode seed (key fold_in(PRNGKey(seed), 0)).")
    flags.DEFINE_integer("episode_length", d.episode_length, "T, env steps.")
    flags.DEFINE_bool("calibrate", d.calibrate, "Calibrate the RDM thresholds.")
    flags.DEFINE_string(
        "calibration_source", d.calibration_source, "'in_use' or 'fresh' (from_config.calibrate)."
    )
    flags.DEFINE_integer(
        "calibration_interval", d.calibration_interval, "In-use: scratch every k steps."
    )
    flags.DEFINE_integer("calibration_episodes", d.calibration_episodes, "In-use: episodes.")
    flags.DEFINE_integer("window", d.window, "Steps before / after the push counted.")
    flags.DEFINE_bool("video", d.video, "Write episode.gif.")
    flags.DEFINE_integer("video_every", d.video_every, "Render every k-th step.")
    flags.DEFINE_integer("video_width", d.video_width, "GIF width (pixels).")
    flags.DEFINE_integer("video_height", d.video_height, "GIF height (pixels).")
    flags.DEFINE_bool("overwrite", d.overwrite, "Replace an earlier run's files in --out.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    quiet_logs.quiet_library_logs()
    f = flags.FLAGS
    names = [fld.name for fld in dataclasses.fields(EpisodeOptions)]
    values = {n: f[n].value for n in names}
    try:
        values["push"] = tuple(float(p) for p in values["push"])
    except ValueError as e:
        raise ValueError(f"--push={','.join(values['push'])}; expected floats: {e}") from e
    run_intervention(f.config, EpisodeOptions(**values), argv=sys.argv)


if __name__ == "__main__":
    define_flags()
    app.run(main)
