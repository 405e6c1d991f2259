"""Plan jumps per decision kind of an evaluation or sweep folder (`rdm_jax.analysis.plan_jumps`).

  python scripts/plan_jumps.py RESULTS_FOLDER [--horizon=20]

RESULTS_FOLDER was written by `experiments.evaluate` / `experiments.sweep` with plans logged
(`--config.eval.log_plans=True` or `--config.sweep.log_plans=True`, and
`--config.eval.plan_episodes=N`). For every logs/<setting>.npz, the steps of the episodes
with plans are grouped by decision; jumps are in the planner's normalized units (the
checkpoint named in meta.json). Writes RESULTS_FOLDER/plan_jumps.json and prints a
markdown table: per setting and decision kind, the share of steps, the mean (and 90 %
quantile) jump, the action's norm and change, and how often the episode ends within
--horizon steps.
"""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np
from absl import app, flags

from rdm_jax import checkpoint as ckpt
from rdm_jax import results_io
from rdm_jax.analysis import plan_jumps

_HORIZON = flags.DEFINE_integer("horizon", 20, "Steps after an update an ending counts in.")


def main(argv):
    if len(argv) != 2:
        raise app.UsageError(f"expected one RESULTS_FOLDER argument; got {argv[1:]}")
    folder = argv[1]
    with open(os.path.join(folder, "meta.json")) as f:
        meta = json.load(f)
    loaded = ckpt.load_checkpoint(meta["checkpoint"])
    obs_norm = loaded.normalizers["observations"]

    def normalize(x):
        return np.asarray(obs_norm.normalize(jnp.asarray(x)))

    tables = {}
    for label, path in results_io.log_paths(folder).items():
        log, _ = results_io.load_log(path)
        jumps = plan_jumps.plan_jumps(log, normalize, _HORIZON.value)
        tables[label] = plan_jumps.jump_table(jumps)
    out = {"folder": folder, "horizon": _HORIZON.value, "units": "normalized", "tables": tables}
    results_io.write_json(os.path.join(folder, "plan_jumps.json"), out)
    print("| setting | decision | share | jump (p90) | ‖a‖ | ‖Δa‖ | ends within horizon |")
    print("| --- | --- | ---: | --- | ---: | ---: | ---: |")
    for label, table in tables.items():
        for name, r in table.items():
            print(
                f"| {label} | {name} | {r['share']:.3f} | {r['jump']:.3f} ({r['jump_p90']:.3f}) "
                f"| {r['action_norm']:.2f} | {r['action_change']:.2f} | {r['ends_soon']:.3f} |"
            )


if __name__ == "__main__":
    app.run(main)
