"""Pools the episodes of several evaluate folders into one table (mean ± SE over seeds).

The pooling is `rdm_jax.analysis.pooling`; this script parses the flags and prints.

Long tables run in pieces on the CPU (one seed, or one method, per `experiments.evaluate`
call), so a run that stops loses one piece, not the table. This reads each piece's
`episodes.json` and `meta.json`, checks that no (setting, seed, episode) appears twice and
that every piece has the same checkpoint (path and step: a retrained planner keeps its path),
env, episode length, epsilon and random pushes, and writes `summary.json`, `summary.csv`,
`episodes.json`, `sources.json` (the pieces, as given) and `meta.json` (the command, the git
commit, the versions and the machine: `provenance.provenance`) to `--out`, then prints the
table. `--paired=rdm:dd` adds per-episode paired differences (`paired.json`).

  python scripts/pool_tables.py --out=results/maze2d-large/eval/table20 \
      results/maze2d-large/eval/table20_s100 results/maze2d-large/eval/table20_s101 ...
"""

from __future__ import annotations

import os
import sys

from absl import app, flags

from rdm_jax import results_io
from rdm_jax.analysis import pooling

_OUT = flags.DEFINE_string("out", None, "Folder of the pooled table.", required=True)
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace a pooled table in --out.")
_PAIRED = flags.DEFINE_list(
    "paired",
    [],
    "Pairs A:B of methods or setting labels (e.g. rdm:dd) whose per-episode differences "
    "A - B over the episodes both ran are written to paired.json and printed (a method "
    "must have one setting).",
)


def main(argv):
    folders = [os.path.normpath(f) for f in argv[1:]]
    out = _OUT.value
    pooling.refuse_existing(out, _OVERWRITE.value)
    pairs = pooling.parse_pairs(_PAIRED.value)
    episodes, rows = pooling.write_pooled(out, folders, argv=sys.argv, overwrite=_OVERWRITE.value)
    print(results_io.format_table(rows))
    paired = []
    for a, b in pairs:
        paired.append(pooling.paired_difference(episodes, a, b))
        print(pooling.format_paired(paired[-1]))
    pooling.write_paired(out, paired)


if __name__ == "__main__":
    app.run(main)
