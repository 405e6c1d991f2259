"""Maze2D / Multi2D on MJX: D4RL's force-actuated point mass among box walls.

Physics follow D4RL's `point_maze` MJCF (d4rl/pointmaze/maze_model.py): sphere of radius 0.1
and density 1000 (mass 4.18879), slide joints x and y with damping 1, motors with gear 100
and ctrlrange [-1, 1], timestep 0.01, Euler, 20 solver iterations, no gravity, frictionless
contacts (condim 1), geom margin 0.002, frame skip 1, and qvel clipped to [-5, 5] before
every step. Walls are D4RL's 1 x 1 x 0.4 cells, merged into fewer boxes
(`mazes.wall_boxes`), placed so that observations are in D4RL's coordinates (see
`rdm_jax/envs/mazes.py`). The particle sits at the world origin, so qpos = world xy = obs xy.
D4RL's ground-plane contact (normal along z, which has no joint) is dropped: it cannot
change the x/y motion.

maze2d-*: D4RL's fixed evaluation goal ('G' cell). multi2d-*: a goal drawn per episode from
the reset key (a random open cell's nominal point + U(-0.1, 0.1), like D4RL's `set_target`).
Both start at a random open cell (goal cell included) + U(-s, s) with qvel ~ N(0, s^2),
s = `reset_noise_scale` = 0.1 as in D4RL. Episodes never terminate; use brax's
`EpisodeWrapper` with `EPISODE_LENGTHS`.

One compiled function for all layouts: every layout gets the same model structure (walls
padded to `N_WALL_BOXES` boxes, the extra ones far outside the maze; grid tables padded to
`mazes.GRID_SHAPE`), and the per-layout arrays live in a `MazeParams` pytree. The pure
functions `maze_reset` / `maze_step` take it as an argument, so
`jax.jit(maze_step, static_argnums=1)` traces once per `MazeConfig` and serves all three
layouts. `MazeEnv.reset` / `MazeEnv.step` (brax API) close over it instead.

`pipeline_state` holds the authoritative qpos/qvel/ctrl/mocap_pos. As after any MuJoCo step,
derived fields (xpos, contacts, ...) are those computed at the start of the last step; at
reset they are not computed (no `mjx.forward`: with it, compiling reset took 21 s on the
2-core CPU; without, 3 s).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from rdm_jax.envs import mazes
from rdm_jax.envs.validation import check_action

EPISODE_LENGTHS = {"umaze": 300, "medium": 600, "large": 800}
MAX_SPEED = 5.0  # D4RL's clip_velocity, applied before every step.
PARTICLE_RADIUS = 0.1
_N_OPEN = {m: len(mazes.open_cells(mazes.get_maze(m))) for m in mazes.MAZE_NAMES}
N_OPEN_MAX = max(_N_OPEN.values())
N_WALL_BOXES = max(len(mazes.wall_boxes(mazes.get_maze(m))) for m in mazes.MAZE_NAMES)
_FOVY = 45.0
_ASPECT = 4.0 / 3.0


def _mjcf(maze: mazes.MazeSpec, goal_radius: float) -> str:
    """MJCF of the point mass in `maze`; cameras: "top" (whole maze, rows downward)."""
    n_rows, n_cols = maze.shape
    cx = n_rows / 2 - 0.5 + mazes.WALL_OFFSET
    cy = n_cols / 2 - 0.5 + mazes.WALL_OFFSET
    tan = np.tan(np.deg2rad(_FOVY / 2))
    height = 0.2 + 1.05 * max(n_rows / 2 / tan, n_cols / 2 / (tan * _ASPECT))
    boxes = mazes.wall_boxes(maze)
    if len(boxes) > N_WALL_BOXES:
        raise ValueError(f"Maze {maze.name!r} needs {len(boxes)} boxes; at most {N_WALL_BOXES}.")
    walls = [
        f'    <geom name="wall_{k}" type="box" pos="{c[0]:.4f} {c[1]:.4f} 0" '
        f'size="{h[0]:.4f} {h[1]:.4f} 0.2" contype="0" conaffinity="1" material="wall"/>'
        for k, (c, h) in enumerate(boxes)
    ]
    # Padding boxes: far outside the maze (never touched), invisible (alpha 0).
    walls += [
        f'    <geom name="wall_{k}" type="box" pos="{-100.0 - 2 * k} -100 0" size="0.5 0.5 0.2" '
        f'contype="0" conaffinity="1" rgba="0 0 0 0"/>'
        for k in range(len(boxes), N_WALL_BOXES)
    ]
    walls = "\n".join(walls)
    goal = mazes.cell_to_xy(np.array(maze.goal_cell or (0, 0)))
    return f"""
<mujoco model="maze2d">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1"
          contype="0" conaffinity="0"/>
  </default>
  <asset>
    <texture type="2d" name="groundplane" builtin="checker" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" width="100" height="100"/>
    <material name="groundplane" texture="groundplane" texrepeat="20 20"/>
    <material name="wall" rgba=".7 .5 .3 1"/>
  </asset>
  <visual>
    <headlight ambient=".4 .4 .4" diffuse=".8 .8 .8" specular="0.1 0.1 0.1"/>
    <map znear=".01"/>
  </visual>
  <worldbody>
    <camera name="top" mode="fixed" pos="{cx:.4f} {cy:.4f} {height:.4f}"
            xyaxes="0 1 0 -1 0 0" fovy="{_FOVY}"/>
    <geom name="ground" type="plane" size="40 40 0.25" pos="{cx:.4f} {cy:.4f} -0.1"
          material="groundplane"/>
    <body name="particle" pos="0 0 0">
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
      <geom name="particle_geom" type="sphere" size="{PARTICLE_RADIUS}" contype="1"
            rgba="0.1 0.3 1.0 1"/>
    </body>
    <body name="target" mocap="true" pos="{goal[0]:.4f} {goal[1]:.4f} 0">
      <geom name="target_geom" type="cylinder" size="{goal_radius} 0.005" pos="0 0 -0.09"
            rgba="0.9 0.2 0.2 0.5"/>
    </body>
{walls}
  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"""


def shareable_model(sys: mjx.Model) -> mjx.Model:
    """`sys` with the static fields blanked that differ between models of one structure.

    Shared by the Maze2D layouts and the manipulation scenes, so each family compiles once.

    `signature` (a hash of the model, used only to match an mjSpec) and the JAX backend's
    `geom_rbound_hfield` (bounding radii, used only for height fields; we have none) are
    static pytree metadata in MJX, so they would make every layout a new compile. If a later
    MJX renames them, layouts simply stop sharing compiles.
    """
    if hasattr(sys, "signature"):
        sys = sys.replace(signature=np.uint64(0))
    impl = getattr(sys, "_impl", None)
    if impl is not None and hasattr(impl, "geom_rbound_hfield"):
        blank = np.zeros_like(impl.geom_rbound_hfield)
        sys = sys.replace(_impl=impl.replace(geom_rbound_hfield=blank))
    return sys


@struct.dataclass
class MazeParams:
    """Per-layout arrays, equal shapes for every layout (a pytree; pass it to jitted code)."""

    sys: mjx.Model
    open_cells: jax.Array  # [N_OPEN_MAX, 2] int32; rows >= n_open repeat row 0
    n_open: jax.Array  # [] int32
    fixed_goal_cell: jax.Array  # [2] int32, the 'G' cell
    next_cell: jax.Array  # [n_grid, n_grid] int32, mazes.next_cell_table on GRID_SHAPE


@dataclasses.dataclass(frozen=True)
class MazeConfig:
    """Static settings (hashable; a static argument of the pure functions).

    Attributes:
      kind: "maze2d" (fixed goal) or "multi2d" (goal drawn at reset); names errors.
      goal_radius: reward radius around the goal.
      reset_noise_scale: start = cell + U(-s, s), qvel ~ N(0, s^2).
      goal_noise_scale: multi2d goal = cell + U(-s, s).
    """

    kind: str = "maze2d"
    goal_radius: float = 0.5
    reset_noise_scale: float = 0.1
    goal_noise_scale: float = 0.1

    def __post_init__(self):
        if self.kind not in ("maze2d", "multi2d"):
            raise ValueError(f"kind must be 'maze2d' or 'multi2d'; got {self.kind!r}.")
        if not self.goal_radius > 0:
            raise ValueError(f"goal_radius must be > 0; got {self.goal_radius}.")
        if self.reset_noise_scale < 0 or self.goal_noise_scale < 0:
            raise ValueError(
                f"noise scales must be >= 0; got reset_noise_scale={self.reset_noise_scale}, "
                f"goal_noise_scale={self.goal_noise_scale}."
            )


def make_params(
    maze: mazes.MazeSpec, goal_radius: float = 0.5
) -> tuple[MazeParams, mujoco.MjModel]:
    """Builds the MuJoCo model of `maze` and its `MazeParams`."""
    mj_model = mujoco.MjModel.from_xml_string(_mjcf(maze, goal_radius))
    cells = mazes.open_cells(maze)  # [n_open, 2]
    if len(cells) > N_OPEN_MAX:
        raise ValueError(f"Maze {maze.name!r} has {len(cells)} open cells; at most {N_OPEN_MAX}.")
    padded = np.concatenate([cells, np.repeat(cells[:1], N_OPEN_MAX - len(cells), 0)])
    params = MazeParams(
        sys=shareable_model(mjx.put_model(mj_model, impl="jax")),
        open_cells=jnp.asarray(padded, jnp.int32),
        n_open=jnp.asarray(len(cells), jnp.int32),
        fixed_goal_cell=jnp.asarray(maze.goal_cell or (0, 0), jnp.int32),
        next_cell=jnp.asarray(mazes.next_cell_table(mazes.pad_maze(maze, mazes.GRID_SHAPE))),
    )
    return params, mj_model


def maze_observation(data: mjx.Data) -> jax.Array:
    """(x, y, vx, vy) from the physics state. Pure. -> [4]."""
    return jnp.concatenate([data.qpos, data.qvel]).astype(jnp.float32)


def maze_reset_to(
    params: MazeParams,
    qpos: jax.Array,
    qvel: jax.Array,
    goal: jax.Array,
    goal_cell: jax.Array | None = None,
) -> State:
    """A state at qpos [2], qvel [2] with goal [2] (goal_cell [2] defaults to its cell)."""
    goal = jnp.asarray(goal, jnp.float32)
    if goal_cell is None:
        goal_cell = mazes.xy_to_cell(goal)
    data = mjx.make_data(params.sys)
    data = data.replace(
        qpos=jnp.asarray(qpos, jnp.float32),
        qvel=jnp.asarray(qvel, jnp.float32),
        mocap_pos=data.mocap_pos.at[0, :2].set(goal),
    )
    obs = maze_observation(data)
    zero = jnp.zeros((), jnp.float32)
    return State(
        pipeline_state=data,
        obs=obs,
        reward=zero,
        done=zero,
        metrics={"dist_to_goal": jnp.linalg.norm(obs[:2] - goal)},
        info={"goal": goal, "goal_cell": jnp.asarray(goal_cell, jnp.int32)},
    )


def _uniform_cell(params: MazeParams, rng: jax.Array) -> jax.Array:
    return params.open_cells[jax.random.randint(rng, (), 0, params.n_open)]  # [2]


def maze_reset(params: MazeParams, cfg: MazeConfig, rng: jax.Array) -> State:
    """Random open start cell (+ noise); goal fixed (maze2d) or drawn (multi2d)."""
    k_start, k_qpos, k_qvel, k_goal, k_goal_noise = jax.random.split(rng, 5)
    s = cfg.reset_noise_scale
    qpos = mazes.cell_to_xy(_uniform_cell(params, k_start))
    qpos = qpos + jax.random.uniform(k_qpos, (2,), minval=-s, maxval=s)
    qvel = s * jax.random.normal(k_qvel, (2,))
    if cfg.kind == "multi2d":
        goal_cell = _uniform_cell(params, k_goal)
        g = cfg.goal_noise_scale
        goal = mazes.cell_to_xy(goal_cell)
        goal = goal + jax.random.uniform(k_goal_noise, (2,), minval=-g, maxval=g)
    else:
        goal_cell = params.fixed_goal_cell
        goal = mazes.cell_to_xy(goal_cell)
    return maze_reset_to(params, qpos, qvel, goal, goal_cell)


def maze_step(params: MazeParams, cfg: MazeConfig, state: State, action: jax.Array) -> State:
    """One physics step (10 ms) with the clipped action; qvel clipped to ±5 first."""
    action = check_action(action, 2, cfg.kind)
    data = state.pipeline_state
    data = data.replace(
        qvel=jnp.clip(data.qvel, -MAX_SPEED, MAX_SPEED), ctrl=jnp.clip(action, -1.0, 1.0)
    )
    data = mjx.step(params.sys, data)
    obs = maze_observation(data)
    dist = jnp.linalg.norm(obs[:2] - state.info["goal"])
    reward = (dist <= cfg.goal_radius).astype(jnp.float32)
    metrics = {**state.metrics, "dist_to_goal": dist}
    return state.replace(pipeline_state=data, obs=obs, reward=reward, metrics=metrics)


def maze_waypoint_action(
    params: MazeParams,
    obs: jax.Array,
    goal_xy: jax.Array,
    p_gain: float = 10.0,
    d_gain: float = 1.0,
) -> jax.Array:
    """`mazes.waypoint_policy` on this layout: PD toward the next shortest-path cell. -> [2]."""
    return mazes.waypoint_policy(
        params.next_cell, mazes.GRID_SHAPE[1], obs, goal_xy, p_gain, d_gain
    )


class MazeEnv(Env):
    """Point-mass maze behind brax's `Env` API (pure `reset` / `step`, unbatched).

    obs = (x, y, vx, vy) [4]; action [2] clipped to [-1, 1]; reward 1.0 if
    ‖xy − goal‖ ≤ goal_radius else 0.0 (after the step); done is always 0.
    state.info: "goal" float32 [2] (the target, for inpainting), "goal_cell" int32 [2].
    state.metrics: "dist_to_goal" [].

    Attributes: name, maze (`MazeSpec`), config (`MazeConfig`), params (`MazeParams`),
    sys (mjx.Model), mj_model (mujoco.MjModel), episode_length (D4RL's, or None).
    """

    def __init__(self, name: str, maze: mazes.MazeSpec, config: MazeConfig):
        if config.kind == "maze2d" and maze.goal_cell is None:
            raise ValueError(f"Maze {maze.name!r} has no 'G' cell for a fixed goal.")
        self.name = name
        self.maze = maze
        self.config = config
        self.params, self.mj_model = make_params(maze, config.goal_radius)
        self.episode_length = EPISODE_LENGTHS.get(maze.name)

    @property
    def sys(self) -> mjx.Model:
        return self.params.sys

    @property
    def observation_size(self) -> int:
        return 4

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Seconds per env step (frame skip 1)."""
        return float(self.mj_model.opt.timestep)

    def observation(self, data: mjx.Data) -> jax.Array:
        """(x, y, vx, vy) [4]; see `maze_observation`."""
        return maze_observation(data)

    def reset(self, rng: jax.Array) -> State:
        """See `maze_reset`."""
        return maze_reset(self.params, self.config, rng)

    def reset_to(
        self, qpos: jax.Array, qvel: jax.Array, goal: jax.Array, goal_cell: jax.Array | None = None
    ) -> State:
        """See `maze_reset_to`."""
        return maze_reset_to(self.params, qpos, qvel, goal, goal_cell)

    def step(self, state: State, action: jax.Array) -> State:
        """See `maze_step`."""
        return maze_step(self.params, self.config, state, action)

    def waypoint_action(self, obs: jax.Array, goal_xy: jax.Array, **gains: float) -> jax.Array:
        """See `maze_waypoint_action`. [4], [2] -> [2]."""
        return maze_waypoint_action(self.params, obs, goal_xy, **gains)


def make_maze(
    name: str,
    goal_radius: float = 0.5,
    reset_noise_scale: float = 0.1,
    goal_noise_scale: float = 0.1,
) -> MazeEnv:
    """Builds "maze2d-umaze|medium|large" (fixed goal) or "multi2d-..." (goal per episode).

    Raises:
      ValueError: unknown name (the message lists the known ones) or bad parameters.
    """
    names = [f"{k}-{m}" for k in ("maze2d", "multi2d") for m in mazes.MAZE_NAMES]
    if name not in names:
        raise ValueError(f"Unknown maze env {name!r}; expected one of {names}.")
    kind, maze_name = name.split("-", 1)
    config = MazeConfig(
        kind=kind,
        goal_radius=goal_radius,
        reset_noise_scale=reset_noise_scale,
        goal_noise_scale=goal_noise_scale,
    )
    return MazeEnv(name, mazes.get_maze(maze_name), config)
