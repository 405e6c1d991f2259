"""Diffuser's Maze2D episodes: a Maze2D dataset split at the evaluation goal.

The generated data (`maze_data`, as D4RL's files) ends an episode at every data-goal switch.
Diffuser instead ends one where the mass leaves the env's fixed evaluation goal
(`maze2d_set_terminals`), which gives long paths through many data goals:
`fixed_goal_timeouts` computes those timeouts, `segment_at_eval_goal` applies them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rdm_jax.data.transitions import TransitionData
from rdm_jax.envs import mazes


def fixed_goal_timeouts(data: TransitionData, name: str, radius: float = 0.5) -> np.ndarray:
    """Diffuser's `maze2d_set_terminals` episode split, for comparison with ours.

    Diffuser ignores goal switches and ends an episode at step t iff the mass is within
    `radius` of the env's *fixed* evaluation goal at t and not at t + 1, so its episodes span
    many goal segments (long windows of H = 128 / 256 fit inside them).

    Args:
      data: a Maze2D dataset [N].
      name: its maze2d-* name (selects the fixed goal).

    Returns:
      bool [N] timeouts (pass them to `dataclasses.replace`-style rebuilding of the data).
    """
    goal = mazes.maze_goal_xy(mazes.get_maze(name))  # [2]
    at_goal = np.linalg.norm(data.observations[:, :2] - goal, axis=-1) < radius  # [N]
    timeouts = np.zeros_like(at_goal)
    timeouts[:-1] = at_goal[:-1] & ~at_goal[1:]
    return timeouts


def segment_at_eval_goal(data: TransitionData, name: str, radius: float = 0.5) -> TransitionData:
    """`data` with Diffuser's Maze2D episodes: timeouts from `fixed_goal_timeouts`.

    Diffuser trains its Maze2D planners on these episodes (`maze2d_set_terminals` with
    `use_padding=False`): long paths that pass through many data goals, so every window of
    H steps lies inside a path and the state at H−1 is usually mid-path. The last step of
    the run stays a timeout (the run is truncated there).

    Args:
      data: a Maze2D dataset [N] (any waypoint rule).
      name: its maze2d-* / multi2d-* name (selects the layout's evaluation goal).

    Returns:
      A copy of `data` with new `timeouts` [N] and `metadata["segmentation"] = "eval_goal"`.
    """
    timeouts = fixed_goal_timeouts(data, name, radius)
    timeouts[-1] = True
    return dataclasses.replace(
        data,
        timeouts=timeouts,
        terminals=np.zeros_like(timeouts),
        metadata={**data.metadata, "segmentation": "eval_goal"},
    )
