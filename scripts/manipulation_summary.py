"""Prints the manipulation success-rate table (Markdown) from results/manipulation/*/sweep/*.

  python scripts/manipulation_summary.py [--root=results/manipulation]

One row per setting, one column pair per task and condition (clean / disturbed): final
success rate ± SE over seeds, and diffusion steps per episode (plans + likelihood checks).
"""

from __future__ import annotations

import json
import os

from absl import app, flags

_ROOT = flags.DEFINE_string("root", "results/manipulation", "Folder of <task>/sweep/<cond>/.")
TASKS = ("open-box", "close-box", "close-fridge")
CONDITIONS = ("clean", "disturbed")


def _rows(path: str) -> list[dict]:
    with open(os.path.join(path, "summary.json")) as f:
        return json.load(f)


def _kind(setting: str) -> str:
    """A setting label without its calibrated numbers: 'rdm-f0.0158-s0.0814' -> 'rdm'."""
    method = setting.split("-")[0]
    return method if method in ("rdm", "rpdm", "sdm") else setting


def main(argv):
    del argv
    found = {}
    for task in TASKS:
        for cond in CONDITIONS:
            path = os.path.join(_ROOT.value, task, "sweep", cond)
            if os.path.isfile(os.path.join(path, "summary.json")):
                found[(task, cond)] = _rows(path)
    if not found:
        raise SystemExit(f"No results under {_ROOT.value!r}; run scripts/manipulation_table.sh.")
    cols = list(found)
    head = ["setting"] + [f"{t} {c}" for t, c in cols]
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    # Rows in the first column's order; RDM / RPDM points are matched by their order.
    n_points = {}
    labels = []
    for r in found[cols[0]]:
        kind = _kind(r["setting"])
        n_points[kind] = n_points.get(kind, 0) + 1
        labels.append((kind, n_points[kind]))
    for kind, k in labels:
        cells = [kind if kind not in ("rdm", "rpdm", "sdm") else f"{kind} #{k}"]
        for col in cols:
            same = [r for r in found[col] if _kind(r["setting"]) == kind]
            if len(same) < k:
                cells.append("–")
                continue
            r = same[k - 1]
            cells.append(
                f"{r['success_mean']:.2f} ± {r['success_se']:.2f} @ {r['diffusion_steps_mean']:.0f}"
            )
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    app.run(main)
