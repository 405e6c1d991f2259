"""Plots of an evaluation or sweep results folder (PNG, matplotlib Agg).

  python -m experiments.plot --results=workdir/maze2d-umaze/eval/eval [--episode=0]

Writes `<results>/plots/`: budget.png (normalized return vs diffusion steps per method),
budget_plan.png (the same vs plan diffusion steps, likelihood checks not counted),
kl_<setting>.png (KL along episode `--episode` with replan events) for RDM/RPDM settings, and
maze_<setting>.png (walls, first plan, replanned plans, executed path) for Maze2D runs that
logged plans.
"""

from __future__ import annotations

from absl import app, flags, logging

from rdm_jax import plotting


def define_flags() -> None:
    """The script's flags (defined only when run as a script)."""
    flags.DEFINE_string("results", None, "Folder written by evaluate.py or sweep.py.")
    flags.DEFINE_integer("episode", 0, "Logged episode (row) to draw KL / maze plots of.")
    flags.mark_flags_as_required(["results"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    for path in plotting.plot_results(flags.FLAGS.results, flags.FLAGS.episode):
        logging.info("Wrote %s", path)
        print(path, flush=True)


if __name__ == "__main__":
    define_flags()
    app.run(main)
