"""What the plot modules share: the Agg backend, replanning-event and method styles, the PNG
writer.

Importing this module selects matplotlib's Agg backend (no display needed) before pyplot is
imported; `plotting` and `maze_plots` take `plt` from here, so that order always holds.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt

from rdm_jax.replan import Decision

EVENT_STYLE = {
    Decision.FUTURE: dict(color="tab:orange", marker="v", label="replan: future context"),
    Decision.SCRATCH: dict(color="tab:red", marker="o", label="replan: from scratch"),
    Decision.PAST: dict(color="tab:purple", marker="s", label="replan: past context"),
}
METHOD_COLORS = {
    "rdm": "tab:blue",
    "dd": "tab:green",
    "diffuser": "tab:gray",
    "sdm": "tab:brown",
    "rpdm": "tab:purple",
}


def _save(fig, path: str) -> str:
    """Writes `fig` to `path` (PNG, 120 dpi, parent folders made), closes it; -> `path`."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
