"""How closely episodes follow their plans, by plan position (`plan_jumps.tracking_by_index`).

  python scripts/plan_tracking.py RESULTS_FOLDER... [--settings=diffuser-s8,diffuser-s16]

For every logs/<setting>.npz of each folder (written by `experiments.evaluate` /
`experiments.sweep`; plans need not be logged), averages the logged distance between the
planned and the reached state over the steps at each plan index. Writes
RESULTS_FOLDER/tracking.json and prints a markdown table: one row per folder and setting,
one column per plan index (mean distance in the planner's normalized units).
"""

from __future__ import annotations

import os

from absl import app, flags

from rdm_jax import results_io
from rdm_jax.analysis import plan_jumps

_SETTINGS = flags.DEFINE_list("settings", None, "Only these settings (default: every log).")


def main(argv):
    folders = argv[1:]
    if not folders:
        raise app.UsageError("expected one or more RESULTS_FOLDER arguments; got none")
    rows = []
    for folder in folders:
        tables = {}
        for label, path in results_io.log_paths(folder).items():
            if _SETTINGS.value and label not in _SETTINGS.value:
                continue
            log, _ = results_io.load_log(path)
            tables[label] = plan_jumps.tracking_by_index(log)
            rows.append((folder, label, tables[label]))
        out = {"folder": folder, "units": "normalized", "tables": tables}
        results_io.write_json(os.path.join(folder, "tracking.json"), out)
    width = max((max(t, default=0) for _, _, t in rows), default=0) + 1
    print("| folder | setting | " + " | ".join(str(k) for k in range(width)) + " |")
    print("| --- | --- |" + " ---: |" * width)
    for folder, label, table in rows:
        cells = [f"{table[k]['distance']:.2f}" if k in table else "" for k in range(width)]
        print(f"| {folder} | {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    app.run(main)
