"""Normalized score vs random-action probability ε per method (the ε sweep).

  python scripts/epsilon_plot.py results/hopper-medium-expert

Reads `<workdir>/sweep/stochastic_eps*/` (scripts/epsilon_sweep.sh) and the ε = 0.03 table
`<workdir>/sweep/stochastic_table/` (scripts/stochastic_table.sh), keeps the settings that
every folder has, and writes `<workdir>/sweep/epsilon.png` and `epsilon.json` (rows: ε,
setting, score mean ± SE over seeds, diffusion steps per env step, episodes).
"""

from __future__ import annotations

import glob
import json
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from rdm_jax import plot_style, results_io


def collect(workdir: str) -> list[dict]:
    """Rows of every ε folder under `<workdir>/sweep/`, keyed by the folder's ε.

    Raises:
      FileNotFoundError: no ε folder found.
    """
    folders = sorted(glob.glob(os.path.join(workdir, "sweep", "stochastic_eps*")))
    table = os.path.join(workdir, "sweep", "stochastic_table")
    folders += [table] if os.path.isdir(table) else []
    if not folders:
        raise FileNotFoundError(f"No sweep/stochastic_eps* or stochastic_table under {workdir!r}.")
    rows = []
    for folder in folders:
        res = results_io.load_results(folder)
        eps = float(res["meta"]["epsilon"])
        for r in res["summary"]:
            per_step = r.get("diffusion_steps_per_step_mean")
            if per_step is None:
                per_step = r["diffusion_steps_mean"] / max(r["length_mean"], 1.0)
            rows.append(
                {
                    "epsilon": eps,
                    "setting": r["setting"].split("-f")[0]
                    if r["method"] == "rdm"
                    else r["setting"],
                    "method": r["method"],
                    "score_mean": r["normalized_score_mean"],
                    "score_se": r["normalized_score_se"],
                    "diffusion_steps_per_step": per_step,
                    "episodes": r["n_episodes"],
                    "results": os.path.relpath(folder, workdir),
                }
            )
    every = set.intersection(
        *({r["setting"] for r in rows if r["epsilon"] == e} for e in {r["epsilon"] for r in rows})
    )
    return sorted(
        (r for r in rows if r["setting"] in every), key=lambda r: (r["setting"], r["epsilon"])
    )


def main(argv: list[str]) -> None:
    if len(argv) != 2:
        raise SystemExit(f"usage: {argv[0]} WORKDIR; got {argv[1:]}")
    workdir = argv[1]
    rows = collect(workdir)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for setting in dict.fromkeys(r["setting"] for r in rows):
        pts = [r for r in rows if r["setting"] == setting]
        color = plot_style.METHOD_COLORS.get(pts[0]["method"])
        style = "--" if setting.startswith("dd-s8") else "-"
        ax.errorbar(
            [r["epsilon"] for r in pts],
            [r["score_mean"] for r in pts],
            yerr=[r["score_se"] for r in pts],
            marker="o",
            capsize=3,
            ls=style,
            color=color,
            label=setting,
        )
    ax.set_xlabel("random-action probability ε")
    ax.set_ylabel("normalized return")
    ax.set_title(f"{os.path.basename(os.path.normpath(workdir))}: score vs ε")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    out = os.path.join(workdir, "sweep", "epsilon.png")
    fig.savefig(out, dpi=120, bbox_inches="tight")
    with open(os.path.join(workdir, "sweep", "epsilon.json"), "w") as f:
        json.dump(rows, f, indent=1)
    for r in rows:
        print(
            f"{r['epsilon']:5.2f} {r['setting']:14s} {r['score_mean']:6.1f} ± {r['score_se']:4.1f}"
            f"  {r['diffusion_steps_per_step']:5.2f}/step  n={r['episodes']}"
        )
    print(out)


if __name__ == "__main__":
    main(sys.argv)
