"""End-to-end demo on the CPU: Maze2D U-Maze, RDM vs open-loop Diffuser vs fixed intervals.

  python -m experiments.demo [--workdir=/tmp/rdm_jax_demo] [--config.eval.seeds='(1,2)']

Uses a checkpoint shipped with the package (`rdm_jax/checkpoints/<name>/`, written by
`checkpoint.export_planner`) when one exists. Otherwise it generates a small U-Maze dataset
(D4RL's waypoint-controller recipe, `rdm_jax.data.cache`), trains a small planner
(resuming if the workdir already holds part of the run), then evaluates RDM (calibrated
thresholds), Diffuser (open loop: replans only when the plan is exhausted) and DD (fixed
intervals) on the same episode seeds, prints the table and writes the plots. The KL curves
and maze plots show the evaluated episode whose start is farthest from the goal along the
maze's shortest path (`farthest_episode`; the first episode of seed 100 starts on the goal),
and name its seed and episode; the full tables are in docs/results.md. The demo's own results
folder (`<workdir>/eval/demo/`) is replaced on every run.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence

import jax
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

import rdm_jax
from experiments import evaluate, quiet_logs
from experiments import train as train_lib
from rdm_jax import plotting, tasks
from rdm_jax.data import cache
from rdm_jax.envs import mazes

_DEFAULT_CONFIG = os.path.join(os.path.dirname(__file__), "configs", "demo.py")
# Where the demo's table and plots point for the full tables (every maze, 5 seeds × 20).
FULL_TABLES = "docs/results.md"


def shipped_checkpoint(name: str) -> str | None:
    """`rdm_jax/checkpoints/<name>` if the package ships that checkpoint, else None."""
    path = os.path.join(os.path.dirname(rdm_jax.__file__), "checkpoints", name)
    return path if os.path.isdir(path) and os.listdir(path) else None


def demo_dataset(workdir: str, env_name: str, steps: int, seed: int) -> str:
    """Generates (or reuses, if valid) the demo's dataset in `<workdir>/data/`; its path."""
    path = os.path.join(workdir, "data", f"{env_name}-n{steps}-s{seed}.hdf5")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    progress = lambda done, total: logging.info("dataset: %d/%d steps", done, total)
    got = cache.get_or_create(env_name, steps, seed, out=path, progress=progress)
    logging.info("%s the dataset %s", "Generated" if got.created else "Reusing", got.path)
    return got.path


def _goal_cell(maze: mazes.MazeSpec, env_name: str, log, row: int) -> tuple[int, int] | None:
    """The goal cell of logged episode `row`: Maze2D's fixed goal, else the first plan's end.

    Multi2D resamples the goal per episode; its planner inpaints it at the first plan's last
    position, so that position is the goal where plans are logged (None where they are not).
    """
    if tasks.task_of(env_name).fixed_goal and maze.goal_cell is not None:
        return maze.goal_cell
    plan = np.asarray(log.plan)
    if plan.ndim == 4 and plan.shape[0] > row and plan.shape[2] > 0:
        return tuple(int(c) for c in mazes.xy_to_cell(plan[row, 0, -1, :2]))
    return None


def farthest_episode(logs: dict, pairs: np.ndarray, env_name: str, rows: int) -> dict[str, int]:
    """The logged episode whose start is farthest from its goal, in cells of the shortest path.

    Every setting runs the same episodes (keys `fold_in(PRNGKey(seed), episode)`), so the
    first setting's log gives the starts. Only the first `rows` rows are candidates (those
    whose plans are logged, `config.eval.plan_episodes`, so the maze plot can draw them);
    ties go to the first row.

    Args:
      logs: setting label -> numpy `EpisodeLog` [B, T, ...] (`EvalResult.logs`).
      pairs: [B, 2] (seed, episode) of the logs' rows.
      env_name: the evaluation env ("maze2d-umaze", "multi2d-medium", ...).
      rows: how many leading rows to choose from.

    Returns:
      {"row", "seed", "episode", "cells", "candidates"}: the logs' row (seed-major), its seed
      and episode, the start's distance to the goal in cells (-1 where unknown) and the number
      of rows compared. Row 0 when `logs` is empty.
    """
    pairs = np.asarray(pairs)
    n = max(1, min(int(rows), len(pairs)))
    best = {"row": 0, "cells": -1}
    if logs and tasks.task_of(env_name).is_maze:
        log = next(iter(logs.values()))
        maze = mazes.get_maze(env_name)
        for row in range(n):
            goal = _goal_cell(maze, env_name, log, row)
            start = tuple(int(c) for c in mazes.xy_to_cell(np.asarray(log.obs)[row, 0, :2]))
            try:
                cells = len(mazes.shortest_path(maze, start, goal)) - 1 if goal else -1
            except ValueError:  # a start or goal outside the open cells
                cells = -1
            if cells > best["cells"]:
                best = {"row": row, "cells": cells}
    seed, episode = (int(v) for v in pairs[best["row"]]) if len(pairs) else (0, 0)
    return {**best, "seed": seed, "episode": episode, "candidates": n}


def demo_episode_line(shown: dict[str, int], evaluated: int) -> str:
    """The printed line naming the episode the plots show (`farthest_episode`'s choice)."""
    line = f"Plots show seed {shown['seed']}, episode {shown['episode']}"
    if shown["cells"] >= 0:
        of = f"{shown['candidates']} of the {evaluated}"
        of = f"the {evaluated}" if shown["candidates"] >= evaluated else of
        line += (
            f": its start is {shown['cells']} cells from the goal along the maze's shortest "
            f"path, the farthest of {of} evaluated episodes"
        )
    return f"{line}. Full tables: {FULL_TABLES}."


def run_demo(
    config,
    workdir: str,
    overwrite: bool = False,
    argv: Sequence[str] | None = None,
    allow_unverified: bool = False,
) -> tuple[list[dict], list[str], float]:
    """Checkpoint (shipped, or data + training) → evaluation → plots.

    `argv` is the command recorded in the results' meta.json (None: called from Python);
    `allow_unverified` loads a checkpoint without SHA256SUMS (refused otherwise).

    Returns:
      (summary rows, plot paths, seconds).
    """
    t0 = time.perf_counter()
    config = config.copy_and_resolve_references()  # The caller's config stays as it was.
    # Plans of every episode: the maze plot shows the one that starts farthest from the goal.
    episodes = len(config.eval.seeds) * config.eval.episodes_per_seed
    config.eval.plan_episodes = max(config.eval.plan_episodes, episodes)
    checkpoint = shipped_checkpoint(config.demo.checkpoint_name)
    if checkpoint:
        logging.info("Using the shipped checkpoint %s", checkpoint)
        config.replan.update(config.demo.get("shipped_replan", {}))
    else:
        logging.info(
            "No shipped checkpoint %r: training a small planner.", config.demo.checkpoint_name
        )
        config.dataset = demo_dataset(
            workdir, config.env_name, config.demo.dataset_steps, config.demo.dataset_seed
        )
        train_lib.train(config, workdir, overwrite=overwrite, allow_unverified=allow_unverified)
        checkpoint = workdir
    result, rows, out_dir = evaluate.run_evaluation(
        config,
        workdir,
        checkpoint,
        name="demo",
        overwrite=True,
        argv=argv,
        allow_unverified=allow_unverified,
    )
    env_name = config.eval.env_name or config.env_name
    plan_rows = config.eval.plan_episodes if config.eval.log_plans else len(result.pairs)
    shown = farthest_episode(result.logs, result.pairs, env_name, plan_rows)
    print(demo_episode_line(shown, len(result.pairs)), flush=True)
    n_seeds, per_seed = len(config.eval.seeds), config.eval.episodes_per_seed
    note = f"demo, {n_seeds} seeds × {per_seed}; full table: {FULL_TABLES}"
    far = f"start {shown['cells']} cells from the goal, the farthest of {shown['candidates']}"
    paths = plotting.plot_results(
        out_dir, episode=shown["row"], note=note, episode_note=far if shown["cells"] >= 0 else ""
    )
    seconds = time.perf_counter() - t0
    return rows, paths, seconds


def define_flags() -> None:
    """The demo's flags (defined only when run as a script)."""
    config_flags.DEFINE_config_file("config", _DEFAULT_CONFIG, "Demo config file.")
    flags.DEFINE_string("workdir", "/tmp/rdm_jax_demo", "Folder for data, checkpoints, results.")
    flags.DEFINE_bool(
        "overwrite",
        False,
        "Retrain from scratch if the workdir holds a checkpoint of another config.",
    )
    evaluate.define_allow_unverified()


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    quiet_logs.quiet_library_logs()
    workdir = flags.FLAGS.workdir
    if not jax.config.jax_compilation_cache_dir:  # Re-runs of the demo skip compiling.
        jax.config.update("jax_compilation_cache_dir", os.path.join(workdir, "jax_cache"))
    f = flags.FLAGS
    _, paths, seconds = run_demo(
        f.config, workdir, f.overwrite, argv=sys.argv, allow_unverified=f.allow_unverified
    )
    print("Plots:\n  " + "\n  ".join(paths))
    print(f"Demo finished in {seconds:.0f} s (workdir {workdir}).", flush=True)


if __name__ == "__main__":
    define_flags()
    app.run(main)
