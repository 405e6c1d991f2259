"""End-to-end demo on the CPU: Maze2D U-Maze, RDM vs open-loop Diffuser vs fixed intervals.

  python -m experiments.demo [--workdir=/tmp/rdm_jax_demo] [--config.eval.seeds='(1,2)']

Uses a checkpoint shipped with the package (`rdm_jax/checkpoints/<name>/`, written by
`checkpoint.export_planner`) when one exists. Otherwise it generates a small U-Maze dataset
(D4RL's waypoint-controller recipe, `rdm_jax.data.cache`), trains a small planner
(resuming if the workdir already holds part of the run), then evaluates RDM (calibrated
thresholds), Diffuser (open loop: replans only when the plan is exhausted) and DD (fixed
intervals) on the same episode seeds, prints the table and writes the plots. The demo's own
results folder (`<workdir>/eval/demo/`) is replaced on every run.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence

import jax
from absl import app, flags, logging
from ml_collections import config_flags

import rdm_jax
from experiments import evaluate, from_config
from experiments import train as train_lib
from rdm_jax import plotting
from rdm_jax.data import cache

_DEFAULT_CONFIG = os.path.join(os.path.dirname(__file__), "configs", "demo.py")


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
    _, rows, out_dir = evaluate.run_evaluation(
        config,
        workdir,
        checkpoint,
        name="demo",
        overwrite=True,
        argv=argv,
        allow_unverified=allow_unverified,
    )
    paths = plotting.plot_results(out_dir)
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
    from_config.quiet_library_logs()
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
