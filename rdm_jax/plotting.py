"""PNG plots of evaluations (matplotlib, Agg backend; no display needed).

* `plot_kl_curve`: the plan likelihood L_t along one episode, the RDM thresholds, and the
  replanning events (future / scratch / past) marked where they happened.
* `plot_budget`: normalized return vs total diffusion steps per episode, one line per method
  (mean ± SE over seeds; from `records.summarize` rows).
* `plot_results`: every plot of a results folder (these two and, for Maze2D,
  `maze_plots.plot_maze_plans`).

The Maze2D figures (plans on the layout, an episode's GIF frames) are in `maze_plots`; the
shared styles (`EVENT_STYLE`, `METHOD_COLORS`) in `plot_style`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from rdm_jax.enums import Condition
from rdm_jax.maze_plots import plot_maze_plans
from rdm_jax.plot_style import EVENT_STYLE, METHOD_COLORS, _save, plt
from rdm_jax.replan import Decision


def plot_kl_curve(
    path: str,
    kl: np.ndarray,
    decision: np.ndarray,
    alive: np.ndarray | None = None,
    *,
    future_threshold: float | None = None,
    scratch_threshold: float | None = None,
    title: str = "",
    markers: Sequence[tuple[float, str]] = (),
) -> str:
    """KL L_t along an episode with replanning events.

    Args:
      path: output PNG.
      kl: [T] plan likelihood (NaN where not computed: first step, exhausted plans).
      decision: [T] int `replan.Decision` per step.
      alive: [T] bool steps taken (default all).
      future_threshold, scratch_threshold: drawn as horizontal lines when given and finite.
      markers: (step, label) pairs drawn as labelled vertical lines (e.g. an intervention).

    Returns:
      `path`.
    """
    kl = np.asarray(kl, np.float64)
    decision = np.asarray(decision)
    if kl.ndim != 1 or kl.shape != decision.shape:
        raise ValueError(f"kl {kl.shape} and decision {decision.shape} must both be [T].")
    alive = np.ones(kl.shape, bool) if alive is None else np.asarray(alive, bool)
    t = np.arange(len(kl))
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.plot(t[alive], kl[alive], color="tab:blue", lw=1.2, label="KL $L_t$")
    finite = kl[alive & np.isfinite(kl)]
    base = float(finite.min()) if finite.size else 0.0
    for d, style in EVENT_STYLE.items():
        steps = t[alive & (decision == int(d))]
        if steps.size:
            y = np.where(np.isfinite(kl[steps]), kl[steps], base)
            ax.scatter(steps, y, s=28, zorder=3, **style)
    for value, name, ls in (
        (future_threshold, "future threshold", "--"),
        (scratch_threshold, "scratch threshold", ":"),
    ):
        if value is not None and math.isfinite(value):
            ax.axhline(value, color="k", ls=ls, lw=0.9, label=name)
    for step, label in markers:
        ax.axvline(step, color="tab:green", lw=1.2, alpha=0.8, label=label)
    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
        ax.set_yscale("log")
    ax.set_xlabel("env step t")
    ax.set_ylabel("KL (nats / element)")
    ax.set_title(title or "plan likelihood along an episode")
    ax.legend(fontsize=7, loc="upper right")
    return _save(fig, path)


def plot_budget(
    path: str,
    rows: Sequence[dict[str, Any]],
    *,
    x: str = "diffusion_steps",
    y: str = "normalized_score",
    title: str = "",
) -> str:
    """Normalized return vs total diffusion steps, one line per method (mean ± SE).

    Args:
      path: output PNG.
      rows: `records.summarize` rows (need method, `{x}_mean`, `{y}_mean`, `{y}_se`).
      x, y: the metrics to plot.

    Returns:
      `path`.
    """
    if not rows:
        raise ValueError("plot_budget got no summary rows; expected at least one setting.")
    fig, ax = plt.subplots(figsize=(5.5, 4))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for m in methods:
        pts = sorted((r for r in rows if r["method"] == m), key=lambda r: r[f"{x}_mean"])
        xs = np.array([r[f"{x}_mean"] for r in pts], np.float64)
        ys = np.array([r[f"{y}_mean"] for r in pts], np.float64)
        se = np.array([r.get(f"{y}_se") for r in pts], np.float64)
        se = np.where(np.isfinite(se), se, 0.0)
        ax.errorbar(xs, ys, yerr=se, marker="o", capsize=3, label=m, color=METHOD_COLORS.get(m))
    xlabels = {
        "diffusion_steps": "diffusion steps per episode (all denoiser forwards)",
        "plan_forwards": "plan diffusion steps per episode (likelihood checks not counted)",
        "diffusion_steps_per_step": "diffusion steps per env step (all denoiser forwards)",
    }
    ax.set_xlabel(xlabels.get(x, x))
    ax.set_ylabel({"normalized_score": "normalized return", "success": "success rate"}.get(y, y))
    ax.set_title(title or "return vs diffusion budget")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def replanned(decision: np.ndarray, alive: np.ndarray | None = None) -> np.ndarray:
    """Indices [K] of the steps whose decision changed the plan (not KEEP), in order."""
    decision = np.asarray(decision)
    keep = decision != int(Decision.KEEP)
    if alive is not None:
        keep &= np.asarray(alive, bool)
    return np.flatnonzero(keep)


def plot_results(
    results_dir: str, episode: int = 0, note: str = "", episode_note: str = ""
) -> list[str]:
    """Writes every plot of an evaluate/sweep results folder into `<results_dir>/plots/`.

    * `budget.png` — normalized return (manipulation: success rate) vs diffusion steps per
      method (all settings);
    * `budget_plan.png` — the same vs plan diffusion steps only (likelihood checks not
      counted, as the paper counts), where the summary has them;
    * `budget_per_step.png` — the same vs diffusion steps per env step lived (fair where
      episodes end at different lengths), where the summary has them;
    * `kl_<setting>.png` — the KL curve of episode `episode` for settings that compute it;
    * `maze_<setting>.png` — Maze2D plans and path of `episode`, where plans were logged.

    Args:
      results_dir: a folder written by `results_io.write_results`.
      episode: row of the logs (seed-major: seed i, episode j is row i × episodes + j).
      note: a last title line of every plot (e.g. where the full table is), if not empty.
      episode_note: a title line of the plots of `episode` (KL curve, maze), if not empty.

    Returns:
      The PNG paths written.
    """
    from rdm_jax import envs, results_io, tasks  # Late: keeps `plotting` importable alone.

    def titled(text: str, *lines: str) -> str:
        return "\n".join(t for t in (text, *lines, note) if t)

    res = results_io.load_results(results_dir)
    meta, rows = res["meta"], res["summary"]
    out = os.path.join(results_dir, "plots")
    env_name = envs.env_name_from_dataset(meta["env_name"])
    task = tasks.find(env_name)
    y = task.score if task is not None else "normalized_score"
    budget = os.path.join(out, "budget.png")
    paths = [plot_budget(budget, rows, y=y, title=titled(f"{env_name}: budget"))]
    if rows and "plan_forwards_mean" in rows[0]:  # the paper's count (newer results)
        title = titled(f"{env_name}: budget without likelihood checks")
        path = os.path.join(out, "budget_plan.png")
        paths.append(plot_budget(path, rows, x="plan_forwards", y=y, title=title))
    if rows and "diffusion_steps_per_step_mean" in rows[0]:  # newer results
        title = titled(f"{env_name}: budget per env step")
        path = os.path.join(out, "budget_per_step.png")
        paths.append(plot_budget(path, rows, x="diffusion_steps_per_step", y=y, title=title))
    for label, setting in meta["settings"].items():
        log, pairs = results_io.load_log(os.path.join(results_dir, "logs", f"{label}.npz"))
        if not 0 <= episode < len(pairs):
            raise ValueError(f"episode={episode} is outside the {len(pairs)} logged episodes.")
        seed, ep = (int(v) for v in pairs[episode])
        alive = log.alive[episode]
        kl = log.kl[episode]
        if np.isfinite(kl[alive]).any():
            paths.append(
                plot_kl_curve(
                    os.path.join(out, f"kl_{label}.png"),
                    kl,
                    log.decision[episode],
                    alive,
                    future_threshold=setting.get("future_threshold"),
                    scratch_threshold=setting.get("scratch_threshold"),
                    title=titled(f"{label}: seed {seed}, episode {ep}", episode_note),
                )
            )
        has_plans = log.plan.ndim == 4 and log.plan.shape[0] > episode and log.plan.shape[2] > 0
        if task is not None and task.is_maze and has_plans:
            steps = replanned(log.decision[episode], alive)
            plans = log.plan[episode][steps][..., :2]  # [K, H, 2]
            goal = plans[0, -1] if setting_is_goal(meta) else None
            paths.append(
                plot_maze_plans(
                    os.path.join(out, f"maze_{label}.png"),
                    env_name,
                    log.obs[episode][alive][:, :2],
                    plans,
                    steps,
                    log.decision[episode][steps],
                    goal,
                    title=titled(f"{label}: seed {seed}, episode {ep}", episode_note),
                )
            )
    return paths


def setting_is_goal(meta: dict[str, Any]) -> bool:
    """Whether the results' planner inpaints a goal at the last plan position."""
    return meta.get("model_config", {}).get("condition") == Condition.GOAL
