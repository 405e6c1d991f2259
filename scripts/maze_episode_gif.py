"""A GIF of one Maze2D episode of a planner: path, plan in use, replans, goal, step by step.

  python scripts/maze_episode_gif.py [--checkpoint=rdm_jax/checkpoints/maze2d-umaze] \
      [--config=experiments/configs/maze2d.py] [--method=rdm] [--seed=100] [--every=3] \
      [--out=results/maze2d-umaze/gif/episode.gif] [--overwrite]

Runs ONE episode (seed `--seed`, episode 0: key fold_in(PRNGKey(seed), 0)) as
`experiments/evaluate.py` does: `from_config.load_for_eval`, RDM/RPDM thresholds from
`from_config.calibrate` when `config.eval.calibrate` (its calibration seed, disjoint from
`--seed`), then `evaluation.evaluate` with the config's mode, batch size and controller and
`log_plans=True, plan_episodes=1`. With the default seed 100 this is the episode that
`python -m experiments.evaluate` runs as (seed 100, episode 0).

Writes `--out` (the GIF; `maze_plots.maze_episode_frames`, every `--every`-th step and the
last, `--size` pixels square) and `episode.json` next to it: return, normalized score,
length, decision counts, diffusion steps, thresholds (and the calibration they came from),
the GIF's frames and bytes, timing, the flags and the command line (repository-relative
paths only).
"""

from __future__ import annotations

import os
import sys

# `python scripts/maze_episode_gif.py` from anywhere: the repository root holds
# `experiments` (the editable install maps `rdm_jax` only).
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import ml_collections
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import from_config, quiet_logs, results_folder
from rdm_jax import envs, evaluation, maze_plots, provenance, results_io, tasks
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.envs import mazes, render

DEFAULT_CONFIG = os.path.join(provenance.REPO_ROOT, "experiments", "configs", "maze2d.py")
DEFAULT_CHECKPOINT = os.path.join(provenance.REPO_ROOT, "rdm_jax", "checkpoints", "maze2d-umaze")
DEFAULT_OUT = os.path.join(provenance.REPO_ROOT, "results", "maze2d-umaze", "gif", "episode.gif")
DECISION_NAMES = {int(d): d.name.lower() for d in rp.Decision}  # keep/future/scratch/past


@dataclasses.dataclass(frozen=True)
class GifOptions:
    """The script's flags, typed.

    Attributes:
      checkpoint: a Maze2D planner (shipped export or workdir).
      method: replanning method (`replan.METHODS`).
      seed: episode seed (episode 0 of it); must differ from config.eval.calibration_seed.
      every: draw every k-th step (and the last).
      size: GIF width and height in pixels.
      fps: GIF frames per second.
      out: the GIF path; episode.json is written next to it.
      overwrite: replace an earlier run's files.
    """

    checkpoint: str = DEFAULT_CHECKPOINT
    method: str = "rdm"
    seed: int = 100
    every: int = 3
    size: int = 400
    fps: float = 10.0
    out: str = DEFAULT_OUT
    overwrite: bool = False

    def validate(self) -> None:
        """Raises ValueError naming the first bad option and what was expected."""
        if self.method not in rp.METHODS:
            raise ValueError(f"method={self.method!r}; expected one of {rp.METHODS}.")
        if self.every < 1:
            raise ValueError(f"every={self.every}; expected >= 1.")
        if self.size < 64:
            raise ValueError(f"size={self.size}; expected >= 64 pixels.")
        if not self.fps > 0:
            raise ValueError(f"fps={self.fps}; expected > 0.")
        if not self.out.lower().endswith(".gif"):
            raise ValueError(f"out={self.out!r}; expected a .gif path.")


def goal_of(env_name: str, condition: str, plans_xy: np.ndarray) -> np.ndarray | None:
    """The goal to star: maze2d's fixed 'G' cell, else a goal planner's inpainted last state."""
    maze = mazes.get_maze(env_name)
    if tasks.task_of(env_name).fixed_goal and maze.goal_cell is not None:
        return np.asarray(mazes.cell_to_xy(np.array(maze.goal_cell)), np.float64)
    if condition == "goal":
        return np.asarray(plans_xy[0, -1], np.float64)  # inpainted at the last position
    return None


def run_episode_gif(
    config: ml_collections.ConfigDict, opts: GifOptions, argv: Sequence[str] = ()
) -> dict[str, Any]:
    """Calibrates (as evaluate.py), runs one episode with plans logged, writes GIF + JSON.

    Returns:
      The episode.json content.

    Raises:
      ValueError: bad options, a non-maze checkpoint, or --seed equal to the calibration
        seed. FileExistsError: the files exist and not `overwrite`.
    """
    opts.validate()
    clock = [("start", time.perf_counter())]
    out_json = os.path.join(os.path.dirname(os.path.abspath(opts.out)), "episode.json")
    if not opts.overwrite and any(os.path.exists(p) for p in (opts.out, out_json)):
        raise FileExistsError(f"{opts.out!r} or {out_json!r} exists; pass --overwrite.")
    e = config.eval
    setting = from_config.replan_config(config, opts.method)
    loaded, eval_env = from_config.load_for_eval(config, opts.checkpoint)
    env_name = envs.env_name_from_dataset(eval_env.name)
    if env_name not in envs.MAZE_ENVS:
        raise ValueError(
            f"The checkpoint at {opts.checkpoint!r} evaluates on {eval_env.name!r}; expected a "
            f"maze env {envs.MAZE_ENVS}."
        )
    clock.append(("load", time.perf_counter()))
    cal = None
    if e.calibrate and setting.uses_likelihood:  # as experiments/evaluate.py
        cal = from_config.calibrate(config, loaded, eval_env, (opts.seed,))
        setting = dataclasses.replace(
            setting, future_threshold=cal.future_threshold, scratch_threshold=cal.scratch_threshold
        )
    else:
        settings_lib.check_disjoint_seeds((opts.seed,), e.calibration_seed)
    clock.append(("calibration", time.perf_counter()))
    result = evaluation.evaluate(
        loaded,
        [setting],
        eval_env,
        (opts.seed,),
        1,
        mode=e.mode,
        batch_size=e.batch_size,
        log_plans=True,
        plan_episodes=1,
        controller=from_config.controller(config),
    )
    clock.append(("episode", time.perf_counter()))  # compile + run
    (label,) = result.logs
    log, record = result.logs[label], result.records[0]
    alive = np.asarray(log.alive[0], bool)
    executed = np.asarray(log.obs[0], np.float64)[alive][:, :2]  # [T, 2]
    plans = np.asarray(log.plan[0], np.float64)[alive][..., :2]  # [T, H, 2]
    decisions = np.asarray(log.decision[0])[alive]  # [T]
    goal = goal_of(env_name, loaded.config.condition, plans)
    title = f"{eval_env.name} {opts.method}, seed {opts.seed}"
    frames = maze_plots.maze_episode_frames(
        env_name, executed, plans, decisions, goal, every=opts.every, size_px=opts.size, title=title
    )
    clock.append(("frames", time.perf_counter()))
    os.makedirs(os.path.dirname(os.path.abspath(opts.out)), exist_ok=True)
    render.write_video(frames, opts.out, fps=opts.fps)
    clock.append(("gif", time.perf_counter()))

    cal_meta = results_folder.calibration_meta(config, cal)
    if cal_meta is not None:
        cal_meta["n_kl"] = len(cal_meta.pop("kl"))
    counts = {name: int((decisions == k).sum()) for k, name in DECISION_NAMES.items()}
    timing = {k: t - clock[i][1] for i, (k, t) in enumerate(clock[1:])}
    summary = {
        "env_name": eval_env.name,
        "checkpoint": provenance.repo_path(opts.checkpoint),
        "checkpoint_step": loaded.meta["step"],
        "method": opts.method,
        "setting_label": label,
        "setting": dataclasses.asdict(setting),
        "seed": opts.seed,
        "episode": 0,
        "episode_key": "fold_in(PRNGKey(seed), 0)",
        "episode_length": eval_env.episode_length,
        "epsilon": e.epsilon,
        "return": record["return"],
        "normalized_score": record["normalized_score"],
        "length": record["length"],
        "decisions": counts,  # over the alive steps; step 0's plan counts as a scratch
        "diffusion_steps": record["diffusion_steps"],
        "plan_forwards": record["plan_forwards"],
        "kl_forwards": record["kl_forwards"],
        "thresholds": {
            "future": setting.future_threshold,
            "scratch": setting.scratch_threshold,
            "calibrated": cal is not None,
            "used_by_method": setting.uses_likelihood,
        },
        "calibration": cal_meta,
        "goal_xy": None if goal is None else goal.tolist(),
        "gif": {
            "path": provenance.repo_path(opts.out),
            "frames": int(frames.shape[0]),
            "size_px": [int(frames.shape[2]), int(frames.shape[1])],
            "every": opts.every,
            "fps": opts.fps,
            "bytes": os.path.getsize(opts.out),
        },
        "timing_s": {
            **timing,
            "total": clock[-1][1] - clock[0][1],
            "episode_compile": result.timing[label]["compile_s"],
            "episode_run": result.timing[label]["run_s"],
        },
        "flags": {
            **dataclasses.asdict(opts),
            "checkpoint": provenance.repo_path(opts.checkpoint),
            "out": provenance.repo_path(opts.out),
        },
        "argv": provenance.repo_argv(argv),
        "files": {
            "episode.gif": provenance.repo_path(opts.out),
            "episode.json": provenance.repo_path(out_json),
        },
    }
    results_io.write_json(out_json, summary)
    logging.info(
        "%s: return %.1f (score %.1f), %d steps, decisions %s; %d frames, %d bytes -> %s",
        title,
        record["return"],
        record["normalized_score"],
        record["length"],
        counts,
        frames.shape[0],
        summary["gif"]["bytes"],
        opts.out,
    )
    return summary


def define_flags() -> None:
    """The script's flags (defined only when run as a script)."""
    d = GifOptions()
    config_flags.DEFINE_config_file("config", DEFAULT_CONFIG, "Experiment config file.")
    flags.DEFINE_string("checkpoint", d.checkpoint, "Maze2D planner checkpoint.")
    flags.DEFINE_string("method", d.method, f"Replanning method, one of {rp.METHODS}.")
    flags.DEFINE_integer("seed", d.seed, "Episode seed (episode 0: fold_in(PRNGKey(seed), 0)).")
    flags.DEFINE_integer("every", d.every, "Draw every k-th step (and the last).")
    flags.DEFINE_integer("size", d.size, "GIF width and height (pixels).")
    flags.DEFINE_float("fps", d.fps, "GIF frames per second.")
    flags.DEFINE_string("out", d.out, "GIF path; episode.json goes next to it.")
    flags.DEFINE_bool("overwrite", d.overwrite, "Replace an earlier run's files.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    quiet_logs.quiet_library_logs()
    f = flags.FLAGS
    values = {fld.name: f[fld.name].value for fld in dataclasses.fields(GifOptions)}
    run_episode_gif(f.config, GifOptions(**values), argv=sys.argv)


if __name__ == "__main__":
    define_flags()
    app.run(main)
