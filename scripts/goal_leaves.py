"""How maze episodes arrive at the goal and whether they leave it again, per setting.

  python scripts/goal_leaves.py results/maze2d-umaze/eval/rest_table20 \
      results/maze2d-umaze/eval/rest_diffuser_i16 [--json=OUT]

Reads each folder's per-setting logs (`logs/<setting>.npz`, `rollout.EpisodeLog`) and prints,
per setting, the statistics of `rdm_jax.analysis.goal_leaves.goal_stats`: the fraction of
episodes that reach the goal, the first arrival step, the speed at arrival, the episodes that
leave the goal after arriving, the number of leaves and the steps off the goal per leave.
"""

from __future__ import annotations

import json

from absl import app, flags

from rdm_jax.analysis import goal_leaves

_JSON = flags.DEFINE_string("json", "", "Also write the statistics to this JSON file.")


def main(argv):
    folders = argv[1:]
    if not folders:
        raise app.UsageError("Give one or more evaluate / sweep results folders.")
    out = {}
    for folder in folders:
        stats = goal_leaves.folder_goal_stats(folder)
        for key, s in stats.items():
            print(goal_leaves.format_goal_stats(key, s))
        out.update(stats)
    if _JSON.value:
        with open(_JSON.value, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    app.run(main)
