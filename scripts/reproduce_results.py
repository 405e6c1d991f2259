"""Replays some episodes of a results folder: `python -m experiments.reproduce --mode=replay`.

Kept for its command line; the code lives in `experiments/reproduce.py` (which also reruns
a folder's recorded command, its default mode):

  python scripts/reproduce_results.py --results=results/hopper-medium-expert/eval/table \\
      --seeds=100 --episodes=1 [--settings=rdm-f0.018-s0.0307,dd-s32-f8]

is `python -m experiments.reproduce results/hopper-medium-expert/eval/table --mode=replay
--seeds=100 --episodes=1 ...`. Prints one line per record (`same` or the fields that differ)
and exits 1 on a difference.
"""

from __future__ import annotations

import sys

from absl import app, flags

from experiments import reproduce


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    sys.exit(reproduce.run_replay(flags.FLAGS.results))


if __name__ == "__main__":
    reproduce.define_flags()
    flags.DEFINE_string("results", None, "An evaluate / sweep results folder.")
    flags.mark_flag_as_required("results")
    app.run(main)
