"""The Maze2D data controller: its settings and D4RL's waypoint logic.

`MazeDataConfig` holds the static settings of the noisy waypoint PD controller that
`maze_data` runs (action noise, gains, the goal threshold and time limit, goal noise and the
`WaypointRule`). Under the "d4rl" rule the controller follows D4RL's
`pointmaze/waypoint_controller.py`: `d4rl_waypoint_step` (jittable; the MJX backend's) and
its numpy twins `_native_next_cell` / `_native_waypoint_xy` (the native backend's). The
"cell" rule is `maze2d.maze_waypoint_action` (`mazes.waypoint_policy`).
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax.envs import maze2d, mazes


class WaypointRule(enum.StrEnum):
    """When the data controller moves on to the next waypoint (`MazeDataConfig`)."""

    D4RL = "d4rl"  # within solve_thresh of the current waypoint (waypoint_controller.py).
    CELL = "cell"  # on entering the next cell (generator v1; faster segments than D4RL's).


DEFAULT_WAYPOINT_RULE = WaypointRule.D4RL
# D4RL's waypoints: a path cell's nominal point minus U(0, WAYPOINT_JITTER) per axis.
WAYPOINT_JITTER = 0.2


@dataclasses.dataclass(frozen=True)
class MazeDataConfig:
    """Static generation settings (hashable; a static argument of the jitted chunk).

    Attributes:
      action_noise: σ of the Gaussian added to the PD action before clipping (D4RL: 0.5).
      solve_thresh: goal reached when ‖xy − goal cell point‖ < this (D4RL: 0.1).
      max_segment_steps: steps with one goal before a forced switch (D4RL: episode length).
      goal_noise: new goals are a cell's nominal point + U(±goal_noise) (D4RL: 0.1).
      p_gain: PD position gain (D4RL: 10).
      d_gain: PD velocity gain (D4RL: 1, written -1 with its sign convention).
      waypoint_rule: when the controller moves to the next waypoint (`WaypointRule`;
        D4RL's "d4rl" by default, "cell" for generator v1's data).
    """

    action_noise: float = 0.5
    solve_thresh: float = 0.1
    max_segment_steps: int = 300
    goal_noise: float = 0.1
    p_gain: float = 10.0
    d_gain: float = 1.0
    waypoint_rule: WaypointRule = DEFAULT_WAYPOINT_RULE

    def __post_init__(self):
        try:
            object.__setattr__(self, "waypoint_rule", WaypointRule(self.waypoint_rule))
        except ValueError:
            choices = [r.value for r in WaypointRule]
            raise ValueError(
                f"Unknown waypoint_rule {self.waypoint_rule!r}; expected one of {choices}."
            ) from None
        if not self.action_noise >= 0:
            raise ValueError(f"action_noise must be >= 0; got {self.action_noise}.")
        if not self.solve_thresh > 0:
            raise ValueError(f"solve_thresh must be > 0; got {self.solve_thresh}.")
        if self.max_segment_steps < 1:
            raise ValueError(f"max_segment_steps must be >= 1; got {self.max_segment_steps}.")


def _flat(cell: jax.Array) -> jax.Array:
    """Row-major index of a cell of `mazes.GRID_SHAPE` (clipped to the grid). [2] -> []."""
    n_rows, n_cols = mazes.GRID_SHAPE
    cell = jnp.clip(cell, 0, jnp.array([n_rows - 1, n_cols - 1]))
    return cell[0] * n_cols + cell[1]


def _next_cell(params: maze2d.MazeParams, cell: jax.Array, goal_cell: jax.Array) -> jax.Array:
    """Next cell from `cell` toward `goal_cell` on a shortest path ([2] int32 each)."""
    k = params.next_cell[_flat(cell), _flat(goal_cell)]
    n_cols = mazes.GRID_SHAPE[1]
    return jnp.stack([k // n_cols, k % n_cols]).astype(jnp.int32)


def d4rl_start_cell(params: maze2d.MazeParams, xy: jax.Array, goal_cell: jax.Array) -> jax.Array:
    """The cell D4RL's controller plans from: (round(x), round(y)) of the position.

    Where that cell is a wall (the mass within 0.1 of a wall's edge, since the walls sit
    0.2 below the nominal grid), the cell that contains the mass. [2] float -> [2] int32.
    """
    rounded = jnp.round(xy).astype(jnp.int32)
    # In `next_cell`, a wall maps to itself toward every other cell.
    is_wall = (_next_cell(params, rounded, goal_cell) == rounded).all() & (
        _flat(rounded) != _flat(goal_cell)
    )
    return jnp.where(is_wall, mazes.xy_to_cell(xy), rounded)


def d4rl_waypoint_xy(cell: jax.Array, goal_cell: jax.Array, jitter: jax.Array) -> jax.Array:
    """D4RL's waypoint of a path cell: its nominal point minus `jitter` [2] (none at the
    goal cell, whose waypoint is the goal cell's nominal point). -> [2] float32."""
    at_goal = (cell == goal_cell).all()
    return mazes.cell_to_xy(cell) - jnp.where(at_goal, 0.0, jitter)


class D4RLWaypoint(NamedTuple):
    """One step of D4RL's waypoint controller (`d4rl_waypoint_step`)."""

    aim: jax.Array  # [2] the point the PD controller aims at this step
    solved: jax.Array  # [] bool, within solve_thresh of the goal cell's nominal point
    wp_cell: jax.Array  # [2] int32, the current waypoint after this step
    wp_xy: jax.Array  # [2] float32


def d4rl_waypoint_step(
    params: maze2d.MazeParams,
    xy: jax.Array,
    goal_cell: jax.Array,
    wp_cell: jax.Array,
    wp_xy: jax.Array,
    new_goal: jax.Array,
    jitter: jax.Array,
    solve_thresh: float = 0.1,
) -> D4RLWaypoint:
    """D4RL's `WaypointController.get_action` waypoint logic, jittable.

    On a new goal the first waypoint is the next shortest-path cell from
    `d4rl_start_cell`. The controller aims at the current waypoint (at the goal cell's
    nominal point once within `solve_thresh` of it) and, after this step's action, moves on
    to the next waypoint iff the position is within `solve_thresh` of the current one.

    Args:
      params: the layout's `MazeParams`.
      xy: [2] position before the action; goal_cell: [2] int32.
      wp_cell, wp_xy: [2] the current waypoint (ignored when `new_goal`).
      new_goal: [] bool, the goal changed since the last step.
      jitter: [2, 2] U(0, 0.2) draws: row 0 for a first waypoint, row 1 for an advanced one.
      solve_thresh: D4RL's 0.1.

    Returns:
      `D4RLWaypoint`.
    """
    first = _next_cell(params, d4rl_start_cell(params, xy, goal_cell), goal_cell)
    wp_cell = jnp.where(new_goal, first, wp_cell)
    wp_xy = jnp.where(new_goal, d4rl_waypoint_xy(first, goal_cell, jitter[0]), wp_xy)
    target = mazes.cell_to_xy(goal_cell)
    solved = jnp.linalg.norm(xy - target) < solve_thresh
    aim = jnp.where(solved, target, wp_xy)
    advance = ~solved & (jnp.linalg.norm(xy - wp_xy) < solve_thresh)
    nxt = _next_cell(params, wp_cell, goal_cell)
    return D4RLWaypoint(
        aim=aim,
        solved=solved,
        wp_cell=jnp.where(advance, nxt, wp_cell),
        wp_xy=jnp.where(advance, d4rl_waypoint_xy(nxt, goal_cell, jitter[1]), wp_xy),
    )


def _native_next_cell(table: np.ndarray, cell: np.ndarray, goal_cell: np.ndarray) -> np.ndarray:
    """`_next_cell` in numpy, on a `mazes.next_cell_table`. [2] int each -> [2] int."""
    n_rows, n_cols = mazes.GRID_SHAPE
    hi = np.array([n_rows - 1, n_cols - 1])
    k = table[np.clip(cell, 0, hi) @ [n_cols, 1], np.clip(goal_cell, 0, hi) @ [n_cols, 1]]
    return np.array([k // n_cols, k % n_cols])


def _native_waypoint_xy(cell: np.ndarray, goal_cell: np.ndarray, jitter: np.ndarray):
    """`d4rl_waypoint_xy` in numpy. -> [2] float32."""
    at_goal = bool(np.all(cell == goal_cell))
    return mazes.cell_to_xy(cell) - (np.float32(0.0) if at_goal else jitter.astype(np.float32))
