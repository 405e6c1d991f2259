"""One locomotion episode with a push mid-episode: per-step KL and decisions, a plot, a GIF.

  python scripts/intervention_episode.py --checkpoint=rdm_jax/checkpoints/hopper-medium-expert \
      [--method=rdm|dd] [--push_step=300] [--push=-1.5] [--seed=101] [--out=DIR]

The measured runs and their numbers: results/<dataset>/intervention/README.md.

Loads a shipped locomotion planner, calibrates the RDM thresholds as `experiments/evaluate.py`
does (`protocol.calibrate`, on the unpushed env; default: KL of the plans in use in 2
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

Calibration, episode and files are `rdm_jax.analysis.pushed_episode` (the episode and the
push `rdm_jax.analysis.intervention`, what is written `rdm_jax.analysis.intervention_files`);
this script turns its flags and the experiment config into the library's objects.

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
from absl import app, flags
from ml_collections import config_flags

from experiments import from_config, quiet_logs
from rdm_jax import provenance
from rdm_jax import replan as rp
from rdm_jax.analysis import intervention, pushed_episode
from rdm_jax.analysis.intervention import EpisodeOptions

DEFAULT_CONFIG = os.path.join(provenance.REPO_ROOT, "experiments", "configs", "locomotion.py")


def run_intervention(
    config: ml_collections.ConfigDict, opts: EpisodeOptions, argv: Sequence[str] = ()
) -> tuple[dict[str, Any], Any]:
    """Builds the planner, env and settings from `config`; `pushed_episode` does the rest.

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
    env_name, out = pushed_episode.output_folder(opts)
    config = intervention.episode_config(config, env_name, opts)
    start = time.perf_counter()
    loaded, eval_env = from_config.load_for_eval(config, opts.checkpoint)
    return pushed_episode.run_pushed_episode(
        loaded,
        eval_env,
        from_config.replan_config(config, opts.method),
        from_config.replan_config(config, "rdm"),
        from_config.calibration_plan(config),
        opts,
        out,
        controller=from_config.controller(config),
        argv=argv,
        load_s=time.perf_counter() - start,
    )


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
        "calibration_source", d.calibration_source, "'in_use' or 'fresh' (protocol.calibrate)."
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
