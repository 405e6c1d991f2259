"""Maze2D figures: the layout, plans and executed path (PNG), and an episode's GIF frames.

* `plot_maze_plans`: a Maze2D layout (walls from `rdm_jax.envs.mazes`) with the first plan,
  the replanned plans and the executed path.
* `maze_episode_frames`: RGB frames (for a GIF, `envs.render.write_video`) of one Maze2D
  episode: the path so far, the plan in use, the replans and the goal, step by step.

Maze drawing convention: cell (i, j) is row i, column j of the layout; observation x runs
along rows and y along columns (`mazes`), so the plot puts y on the horizontal axis and x on
the vertical axis, rows downward — the picture looks like the layout's text.
"""

from __future__ import annotations

import numpy as np
from matplotlib import patches

from rdm_jax.envs import mazes
from rdm_jax.plot_style import EVENT_STYLE, _save, plt
from rdm_jax.replan import Decision


def draw_maze(ax, maze: mazes.MazeSpec) -> None:
    """Draws the wall cells of `maze` on `ax` (y horizontal, x vertical, rows downward)."""
    n_rows, n_cols = maze.shape
    for i, j in zip(*np.nonzero(maze.walls), strict=True):
        # Cell (i, j) spans x in [i - 0.7, i + 0.3], y in [j - 0.7, j + 0.3] (mazes docstring).
        lo = np.array([j, i], np.float64) - 0.5 + mazes.WALL_OFFSET
        ax.add_patch(patches.Rectangle(tuple(lo), 1.0, 1.0, color="0.25", lw=0))
    ax.set_xlim(-0.5 + mazes.WALL_OFFSET, n_cols - 0.5 + mazes.WALL_OFFSET)
    ax.set_ylim(n_rows - 0.5 + mazes.WALL_OFFSET, -0.5 + mazes.WALL_OFFSET)
    ax.set_aspect("equal")
    ax.set_xlabel("y")
    ax.set_ylabel("x")


def plot_maze_plans(
    path: str,
    maze_name: str,
    executed_xy: np.ndarray,
    plans_xy: np.ndarray,
    plan_steps: np.ndarray,
    plan_decisions: np.ndarray,
    goal_xy: np.ndarray | None = None,
    *,
    title: str = "",
) -> str:
    """A maze with the first plan, the replanned plans and the executed path.

    Args:
      path: output PNG.
      maze_name: "umaze" | "medium" | "large" (or "maze2d-umaze", ...).
      executed_xy: [T, 2] positions visited.
      plans_xy: [K, H, 2] plans (observation space) made at `plan_steps` [K]; the first is
        the initial plan.
      plan_decisions: [K] `replan.Decision` that produced each plan.
      goal_xy: [2] the goal (starred).

    Returns:
      `path`.
    """
    maze = mazes.get_maze(maze_name)
    plans_xy = np.asarray(plans_xy)
    executed_xy = np.asarray(executed_xy)
    if plans_xy.ndim != 3 or plans_xy.shape[-1] != 2 or executed_xy.shape[-1:] != (2,):
        raise ValueError(
            f"plans_xy {plans_xy.shape} must be [K, H, 2] and executed_xy "
            f"{executed_xy.shape} [T, 2]."
        )
    fig, ax = plt.subplots(figsize=(5, 5))
    draw_maze(ax, maze)
    # Observation (x, y) is drawn at (horizontal y, vertical x).
    for k in range(1, len(plans_xy)):
        d = Decision(int(plan_decisions[k]))
        color = EVENT_STYLE.get(d, {}).get("color", "tab:gray")
        ax.plot(plans_xy[k, :, 1], plans_xy[k, :, 0], color=color, lw=0.8, alpha=0.5)
    if len(plans_xy):
        ax.plot(plans_xy[0, :, 1], plans_xy[0, :, 0], color="tab:cyan", lw=2, label="first plan")
    ax.plot(executed_xy[:, 1], executed_xy[:, 0], color="k", lw=1.6, label="executed path")
    ax.scatter(executed_xy[:1, 1], executed_xy[:1, 0], color="k", marker="o", zorder=4)
    if goal_xy is not None:
        ax.scatter([goal_xy[1]], [goal_xy[0]], color="gold", marker="*", s=220, zorder=5)
    for d, style in EVENT_STYLE.items():
        if np.any(np.asarray(plan_decisions[1:]) == int(d)):
            ax.plot([], [], color=style["color"], lw=0.8, label=style["label"].replace(":", ""))
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(
        title or f"{maze.name}: {len(plans_xy)} plans, {max(len(plans_xy) - 1, 0)} replans"
    )
    return _save(fig, path)


def _plan_origin(decisions: np.ndarray) -> np.ndarray:
    """[T] the decision that made the plan in use at each step (the last non-KEEP one so far;
    SCRATCH before any)."""
    changed = decisions != int(Decision.KEEP)
    last = np.maximum.accumulate(np.where(changed, np.arange(len(decisions)), -1))
    return np.where(last >= 0, decisions[np.maximum(last, 0)], int(Decision.SCRATCH))


def maze_episode_frames(
    maze_name: str,
    executed_xy: np.ndarray,
    plans_xy: np.ndarray,
    decisions: np.ndarray,
    goal_xy: np.ndarray | None = None,
    *,
    every: int = 1,
    size_px: int = 400,
    title: str = "",
) -> np.ndarray:
    """Frames of one Maze2D episode, rendered off screen (matplotlib Agg canvas).

    Each frame shows the maze (`draw_maze`), the executed path up to that step, the plan in
    use at that step (colored by the decision that made it: `EVENT_STYLE`), markers where
    the plan changed so far (`EVENT_STYLE` marker and color of the kind), the start, the
    current position, the goal, and a title with the step and its decision.

    Frames are drawn at steps 0, every, 2·every, ... and always at the last step T − 1, so
    F = ceil(T / every), plus one where (T − 1) is not a multiple of `every`.

    Args:
      maze_name: "umaze" | "medium" | "large" (or "maze2d-umaze", ...).
      executed_xy: [T, 2] position (x, y) at each step (before acting).
      plans_xy: [T, H, 2] the plan in use at each step (after that step's decision), in
        observation space (`evaluation.plans_in_obs_space`; `EpisodeLog.plan[..., :2]`).
      decisions: [T] int `replan.Decision` of each step.
      goal_xy: [2] the goal (starred), or None.
      every: draw every `every`-th step (>= 1).
      size_px: frame width and height in pixels (>= 64).
      title: first line of every frame's title (e.g. "maze2d-umaze rdm, seed 100").

    Returns:
      uint8 [F, size_px, size_px, 3].

    Raises:
      ValueError: bad shapes (naming them), an unknown maze, every < 1 or size_px < 64.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    maze = mazes.get_maze(maze_name)
    executed_xy = np.asarray(executed_xy, np.float64)
    plans_xy = np.asarray(plans_xy, np.float64)
    decisions = np.asarray(decisions)
    t_len = executed_xy.shape[0] if executed_xy.ndim == 2 else -1
    if (
        executed_xy.ndim != 2
        or executed_xy.shape[1] != 2
        or t_len < 1
        or plans_xy.ndim != 3
        or plans_xy.shape[0] != t_len
        or plans_xy.shape[2] != 2
        or plans_xy.shape[1] < 1
        or decisions.shape != (t_len,)
    ):
        raise ValueError(
            f"executed_xy {executed_xy.shape}, plans_xy {plans_xy.shape} and decisions "
            f"{decisions.shape} must be [T, 2], [T, H, 2] and [T] with one T >= 1 and H >= 1."
        )
    if goal_xy is not None:
        goal_xy = np.asarray(goal_xy, np.float64)
        if goal_xy.shape != (2,):
            raise ValueError(f"goal_xy {goal_xy.shape} must be [2] (x, y) or None.")
    if every < 1:
        raise ValueError(f"every={every}; expected >= 1.")
    if size_px < 64:
        raise ValueError(f"size_px={size_px}; expected >= 64.")
    decisions = decisions.astype(np.int64)
    origin = _plan_origin(decisions)
    steps = list(range(0, t_len, every))
    if steps[-1] != t_len - 1:
        steps.append(t_len - 1)

    dpi = 100
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.12, 0.1, 0.84, 0.8))
    draw_maze(ax, maze)
    ax.tick_params(labelsize=7)
    ax.xaxis.label.set_size(8)
    ax.yaxis.label.set_size(8)
    # Observation (x, y) is drawn at (horizontal y, vertical x), as in `plot_maze_plans`.
    (plan_line,) = ax.plot([], [], lw=2.0, alpha=0.75, zorder=2)
    (path_line,) = ax.plot([], [], color="k", lw=1.6, zorder=3, label="executed path")
    ax.scatter(executed_xy[:1, 1], executed_xy[:1, 0], color="k", marker="o", s=20, zorder=4)
    (here,) = ax.plot([], [], color="tab:blue", marker="o", ms=8, ls="", zorder=6)
    events = {
        d: ax.scatter(
            [],
            [],
            s=30,
            zorder=5,
            color=style["color"],
            marker=style["marker"],
            label=style["label"],
        )
        for d, style in EVENT_STYLE.items()
    }
    if goal_xy is not None:
        ax.scatter(
            [goal_xy[1]],
            [goal_xy[0]],
            color="gold",
            marker="*",
            s=220,
            zorder=5,
            edgecolors="k",
            linewidths=0.5,
        )
    kinds = [d for d in EVENT_STYLE if np.any(decisions == int(d))]
    handles = [path_line] + [events[d] for d in kinds]
    ax.legend(handles=handles, fontsize=6, loc="lower right", framealpha=0.8)
    heading = ax.set_title("", fontsize=8)
    width, height = canvas.get_width_height()
    frames = np.empty((len(steps), height, width, 3), np.uint8)
    for i, t in enumerate(steps):
        color = EVENT_STYLE.get(Decision(int(origin[t])), {}).get("color", "tab:gray")
        plan_line.set_data(plans_xy[t, :, 1], plans_xy[t, :, 0])
        plan_line.set_color(color)
        path_line.set_data(executed_xy[: t + 1, 1], executed_xy[: t + 1, 0])
        here.set_data(executed_xy[t : t + 1, 1], executed_xy[t : t + 1, 0])
        for d, scatter in events.items():
            at = np.flatnonzero(decisions[: t + 1] == int(d))
            scatter.set_offsets(executed_xy[at][:, ::-1] if at.size else np.empty((0, 2)))
        n_replans = int(np.count_nonzero(decisions[1 : t + 1] != int(Decision.KEEP)))
        name = Decision(int(decisions[t])).name.lower()
        text = f"step {t}/{t_len - 1}: {name} ({n_replans} replans so far)"
        heading.set_text(f"{title}\n{text}" if title else text)
        canvas.draw()
        frames[i] = np.asarray(canvas.buffer_rgba())[..., :3]
    return frames
