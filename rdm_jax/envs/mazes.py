"""Maze2D layouts, cell geometry, shortest paths and a waypoint controller (pure numpy/JAX).

Layouts are D4RL's `U_MAZE`, `MEDIUM_MAZE` and `LARGE_MAZE` (d4rl/pointmaze/maze_model.py),
the ones the maze2d-*-v1 envs use. A layout is a tuple of row strings: '#' wall, 'O' open,
'G' the open cell that holds the fixed evaluation goal.

Coordinates follow D4RL exactly. Cell (i, j) is row i, column j of the layout; the
observation is (x, y, vx, vy) with x along rows and y along columns. D4RL resets and sets
targets at the *nominal* point (i, j) (`cell_to_xy`), but its walls sit 0.2 lower in both
axes (particle body at (1.2, 1.2), wall (i, j) at (i + 1, j + 1) in its MJCF), so the
geometric centre of cell (i, j) is (i - 0.2, j - 0.2) (`cell_center_xy`) and the cell spans
[i - 0.7, i + 0.3] x [j - 0.7, j + 0.3]. `xy_to_cell` returns the cell that contains a point.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

# Geometric centre of cell (i, j) minus its nominal D4RL point (i, j), in both axes.
WALL_OFFSET = -0.2
# Neighbour order for BFS and tie-breaking: up, down, left, right (rows, then columns).
_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))

_LAYOUTS = {
    "umaze": (
        "#####",
        "#GOO#",
        "###O#",
        "#OOO#",
        "#####",
    ),
    "medium": (
        "########",
        "#OO##OO#",
        "#OO#OOO#",
        "##OOO###",
        "#OO#OOO#",
        "#O#OO#O#",
        "#OOO#OG#",
        "########",
    ),
    "large": (
        "############",
        "#OOOO#OOOOO#",
        "#O##O#O#O#O#",
        "#OOOOOO#OOO#",
        "#O####O###O#",
        "#OO#O#OOOOO#",
        "##O#O#O#O###",
        "#OO#OOO#OGO#",
        "############",
    ),
}
MAZE_NAMES = tuple(_LAYOUTS)
# Smallest grid that holds every layout; padding to it gives all layouts equal array shapes.
GRID_SHAPE = (
    max(len(rows) for rows in _LAYOUTS.values()),
    max(len(rows[0]) for rows in _LAYOUTS.values()),
)


@dataclasses.dataclass(frozen=True)
class MazeSpec:
    """A maze layout. Hashable, so it can be a static argument or a closure constant.

    Attributes:
      name: e.g. "umaze".
      layout: row strings of equal length; '#' wall, 'O' open, 'G' open goal cell (at most one).
    """

    name: str
    layout: tuple[str, ...]

    def __post_init__(self):
        widths = {len(row) for row in self.layout}
        if len(widths) != 1:
            raise ValueError(
                f"Maze {self.name!r}: rows have lengths {sorted(widths)}; expected one."
            )
        bad = set("".join(self.layout)) - set("#OG")
        if bad:
            raise ValueError(f"Maze {self.name!r}: unknown tiles {sorted(bad)}; expected '#OG'.")
        if "".join(self.layout).count("G") > 1:
            raise ValueError(f"Maze {self.name!r}: more than one 'G' tile.")

    @property
    def shape(self) -> tuple[int, int]:
        """(n_rows, n_cols) of the grid."""
        return len(self.layout), len(self.layout[0])

    @functools.cached_property
    def walls(self) -> np.ndarray:
        """Wall mask, bool [n_rows, n_cols]."""
        return np.array([[c == "#" for c in row] for row in self.layout], dtype=bool)

    @property
    def goal_cell(self) -> tuple[int, int] | None:
        """The 'G' cell (D4RL's fixed evaluation target of maze2d-*-v1), or None."""
        for i, row in enumerate(self.layout):
            if "G" in row:
                return i, row.index("G")
        return None

    @property
    def start_cells(self) -> np.ndarray:
        """Cells D4RL resets to: every open cell, goal included. int32 [n_open, 2]."""
        return open_cells(self)


def get_maze(name: str) -> MazeSpec:
    """D4RL's layout "umaze", "medium" or "large" ("maze2d-"/"multi2d-" prefixes allowed)."""
    short = name.split("-", 1)[1] if name.startswith(("maze2d-", "multi2d-")) else name
    short = short.split("-v")[0]
    if short not in _LAYOUTS:
        raise ValueError(f"Unknown maze {name!r}; expected one of {list(MAZE_NAMES)}.")
    return MazeSpec(short, _LAYOUTS[short])


def _xp(x):
    return jnp if isinstance(x, jax.Array) else np


def cell_to_xy(cell):
    """D4RL's nominal point of a cell: (i, j) as floats. [..., 2] int -> [..., 2] float32."""
    xp = _xp(cell)
    return xp.asarray(cell).astype(xp.float32)


def cell_center_xy(cell):
    """Geometric centre of a cell: (i - 0.2, j - 0.2). [..., 2] int -> [..., 2] float32."""
    return cell_to_xy(cell) + np.float32(WALL_OFFSET)


def xy_to_cell(xy):
    """The cell containing a point: floor(xy - WALL_OFFSET + 0.5). [..., 2] -> [..., 2] int32.

    Works on numpy and JAX arrays (jittable); the result is not clipped to the grid.
    """
    xp = _xp(xy)
    return xp.floor(xp.asarray(xy) - WALL_OFFSET + 0.5).astype(xp.int32)


def open_cells(maze: MazeSpec) -> np.ndarray:
    """Open cells in row-major order. int32 [n_open, 2]."""
    return np.argwhere(~maze.walls).astype(np.int32)


def _check_open(maze: MazeSpec, cell, what: str) -> tuple[int, int]:
    i, j = (int(c) for c in cell)
    n_rows, n_cols = maze.shape
    if not (0 <= i < n_rows and 0 <= j < n_cols) or maze.walls[i, j]:
        raise ValueError(
            f"{what} {(i, j)} is not an open cell of maze {maze.name!r}; "
            f"open cells are {[tuple(c) for c in open_cells(maze).tolist()]}."
        )
    return i, j


def _distance_field(maze: MazeSpec, goal: tuple[int, int]) -> np.ndarray:
    """BFS steps to `goal` from every cell (4-connected); -1 for walls/unreachable. [rows, cols]."""
    dist = np.full(maze.shape, -1, dtype=np.int32)
    dist[goal] = 0
    queue = collections.deque([goal])
    n_rows, n_cols = maze.shape
    while queue:
        i, j = queue.popleft()
        for di, dj in _NEIGHBOURS:
            a, b = i + di, j + dj
            if 0 <= a < n_rows and 0 <= b < n_cols and not maze.walls[a, b] and dist[a, b] < 0:
                dist[a, b] = dist[i, j] + 1
                queue.append((a, b))
    return dist


def _next_cell(dist: np.ndarray, cell: tuple[int, int]) -> tuple[int, int]:
    """First neighbour (in `_NEIGHBOURS` order) one BFS step closer to the goal."""
    i, j = cell
    for di, dj in _NEIGHBOURS:
        a, b = i + di, j + dj
        if 0 <= a < dist.shape[0] and 0 <= b < dist.shape[1] and dist[a, b] == dist[i, j] - 1:
            return a, b
    raise AssertionError("unreachable: BFS field has no descending neighbour")


def shortest_path(maze: MazeSpec, start_cell, goal_cell) -> list[tuple[int, int]]:
    """A shortest 4-connected path of cells from start to goal, both included.

    Raises:
      ValueError: start or goal is not an open cell, or the goal is unreachable.
    """
    start = _check_open(maze, start_cell, "start_cell")
    goal = _check_open(maze, goal_cell, "goal_cell")
    dist = _distance_field(maze, goal)
    if dist[start] < 0:
        raise ValueError(f"goal_cell {goal} is unreachable from start_cell {start}.")
    path = [start]
    while path[-1] != goal:
        path.append(_next_cell(dist, path[-1]))
    return path


@functools.lru_cache(maxsize=16)
def next_cell_table(maze: MazeSpec) -> np.ndarray:
    """Next cell on a shortest path, for every (from, to) pair of grid cells.

    Cells are flattened row-major: k = i * n_cols + j. Entry [k_from, k_to] is the flat index
    of the next cell from `k_from` toward `k_to` (`k_to` itself when they are equal; `k_from`
    when either is a wall or they are disconnected). Same tie-breaking as `shortest_path`.

    Returns:
      int32 [n_cells, n_cells] with n_cells = n_rows * n_cols.
    """
    n_rows, n_cols = maze.shape
    n = n_rows * n_cols
    table = np.tile(np.arange(n, dtype=np.int32)[:, None], (1, n))
    for goal in map(tuple, open_cells(maze).tolist()):
        dist = _distance_field(maze, goal)
        k_to = goal[0] * n_cols + goal[1]
        for cell in map(tuple, np.argwhere(dist > 0).tolist()):
            a, b = _next_cell(dist, cell)
            table[cell[0] * n_cols + cell[1], k_to] = a * n_cols + b
    table.setflags(write=False)
    return table


def _pd_action(xy, vel, target, p_gain: float, d_gain: float, xp):
    return xp.clip(p_gain * (target - xy) - d_gain * vel, -1.0, 1.0)


def waypoint_action(
    obs: np.ndarray,
    maze: MazeSpec,
    goal_cell,
    goal_xy: np.ndarray | None = None,
    p_gain: float = 10.0,
    d_gain: float = 1.0,
) -> np.ndarray:
    """PD action toward the next cell of the shortest path (numpy reference, not jittable).

    a = clip(p_gain (target - xy) - d_gain v, -1, 1); target is the geometric centre of the
    next cell on `shortest_path(cell(xy), goal_cell)`, or `goal_xy` (default: the goal cell's
    nominal point) once the mass is inside the goal cell. D4RL's controller uses the same
    gains (p 10, d -1 with its sign convention).

    Args:
      obs: [4] (x, y, vx, vy).
      maze: the layout.
      goal_cell: (i, j), an open cell.
      goal_xy: [2] final target inside the goal cell.

    Returns:
      float32 [2] action in [-1, 1].
    """
    obs = np.asarray(obs, dtype=np.float32)
    xy, vel = obs[:2], obs[2:4]
    goal_cell = _check_open(maze, goal_cell, "goal_cell")
    target = cell_to_xy(goal_cell) if goal_xy is None else np.asarray(goal_xy, np.float32)
    cell = tuple(int(c) for c in xy_to_cell(xy))
    if cell != goal_cell:
        path = shortest_path(maze, cell, goal_cell)
        target = cell_center_xy(np.array(path[1]))
    return _pd_action(xy, vel, target, p_gain, d_gain, np).astype(np.float32)


def waypoint_policy(
    table: jax.Array,
    n_cols: int,
    obs: jax.Array,
    goal_xy: jax.Array,
    p_gain: float = 10.0,
    d_gain: float = 1.0,
) -> jax.Array:
    """Jittable `waypoint_action`: the shortest-path step is a gather in `table`.

    Args:
      table: `next_cell_table(maze)`, int32 [n_cells, n_cells] (an argument, so one compiled
        function serves every layout padded to the same grid, see `pad_maze`).
      n_cols: the table's grid width (static).
      obs: [4] (x, y, vx, vy).
      goal_xy: [2] target; the goal cell is `xy_to_cell(goal_xy)`.

    Returns:
      action [2] in [-1, 1]. vmap for batches.
    """
    n_rows = table.shape[0] // n_cols
    hi = jnp.array([n_rows - 1, n_cols - 1], jnp.int32)

    def flat(cell):
        cell = jnp.clip(cell, 0, hi)
        return cell[0] * n_cols + cell[1]

    xy, vel = obs[:2], obs[2:4]
    k_from = flat(xy_to_cell(xy))
    k_to = flat(xy_to_cell(goal_xy))
    k_next = table[k_from, k_to]
    next_cell = jnp.stack([k_next // n_cols, k_next % n_cols])
    target = jnp.where(k_from == k_to, goal_xy, cell_center_xy(next_cell))
    return _pd_action(xy, vel, target, p_gain, d_gain, jnp)


def make_waypoint_policy(
    maze: MazeSpec, p_gain: float = 10.0, d_gain: float = 1.0
) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """`waypoint_policy` with the maze's table closed over: policy(obs [4], goal_xy [2]) -> [2]."""
    table = jnp.asarray(next_cell_table(maze))  # [n_cells, n_cells]
    n_cols = maze.shape[1]
    return lambda obs, goal_xy: waypoint_policy(table, n_cols, obs, goal_xy, p_gain, d_gain)


def pad_maze(maze: MazeSpec, shape: tuple[int, int]) -> MazeSpec:
    """The same maze with wall rows/columns appended at the bottom/right up to `shape`."""
    n_rows, n_cols = maze.shape
    if shape[0] < n_rows or shape[1] < n_cols:
        raise ValueError(f"pad shape {shape} is smaller than maze {maze.name!r} {maze.shape}.")
    rows = [row + "#" * (shape[1] - n_cols) for row in maze.layout]
    rows += ["#" * shape[1]] * (shape[0] - n_rows)
    return MazeSpec(maze.name, tuple(rows))


def maze_goal_xy(maze: MazeSpec) -> np.ndarray:
    """The fixed evaluation target of maze2d-*-v1: the 'G' cell's nominal point. float32 [2]."""
    if maze.goal_cell is None:
        raise ValueError(f"Maze {maze.name!r} has no 'G' cell.")
    return cell_to_xy(np.array(maze.goal_cell))


def wall_boxes(maze: MazeSpec) -> list[tuple[np.ndarray, np.ndarray]]:
    """Covers the wall cells with few disjoint axis-aligned boxes (for the MJCF).

    Runs of walls along each row are merged, then identical runs in consecutive rows.

    Returns:
      list of (centre_xy [2], half_size_xy [2]) in observation coordinates.
    """
    n_rows, _ = maze.shape
    rows: list[list[tuple[int, int]]] = []
    for i in range(n_rows):
        runs, j, w = [], 0, maze.walls[i]
        while j < len(w):
            if w[j]:
                j0 = j
                while j < len(w) and w[j]:
                    j += 1
                runs.append((j0, j))  # columns [j0, j)
            else:
                j += 1
        rows.append(runs)
    boxes, active = [], {}  # active: run -> first row
    for i in range(n_rows + 1):
        current = set(rows[i]) if i < n_rows else set()
        for run in sorted(r for r in active if r not in current):
            i0 = active.pop(run)
            lo = np.array([i0, run[0]], np.float32) - 0.5 + WALL_OFFSET
            hi = np.array([i, run[1]], np.float32) - 0.5 + WALL_OFFSET
            boxes.append(((lo + hi) / 2, (hi - lo) / 2))
        for run in sorted(current):
            active.setdefault(run, i)
    return boxes


def wall_distance(maze: MazeSpec, xy) -> np.ndarray:
    """Distance from points to the nearest wall surface (0 inside a wall), numpy.

    The walls are `wall_boxes(maze)` (observation coordinates). A point mass of radius r
    touches a wall where the distance is <= r (`maze2d.PARTICLE_RADIUS`).

    Args:
      xy: [..., 2] positions.

    Returns:
      [...] float64 distances.
    """
    xy = np.asarray(xy, np.float64)
    if xy.shape[-1:] != (2,):
        raise ValueError(f"xy has shape {xy.shape}; expected [..., 2] positions.")
    best = np.full(xy.shape[:-1], np.inf)
    for centre, half in wall_boxes(maze):
        gap = np.maximum(np.abs(xy - centre) - half, 0.0)  # [..., 2] outside the box
        best = np.minimum(best, np.linalg.norm(gap, axis=-1))
    return best
