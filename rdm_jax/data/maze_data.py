"""Maze2D offline datasets by D4RL's recipe: one long run of a noisy waypoint controller.

D4RL (scripts/generation/generate_maze2d_datasets.py with `--noisy`, relabelled with sparse
rewards) and this module, step by step:

1. reset at a random open cell (+ U(±0.1), qvel ~ N(0, 0.1²)) with a random goal: a random
   open cell's nominal point + U(±0.1) (`infos/goal`);
2. every step: a = clip(PD(obs, target) + N(0, σ²), -1, 1) with σ = `action_noise` (0.5) and
   the PD waypoint controller `mazes.waypoint_policy` (gains 10 / 1) aimed at the next cell
   of a shortest path, and inside the goal cell at the goal cell's nominal point (D4RL's
   controller also aims at the rounded target, not the noisy one);
3. the goal is *reached* when ‖xy − target‖ < `solve_thresh` (0.1), judged on the
   observation before the action, as D4RL does. On reaching it, or after
   `max_segment_steps` steps with one goal (D4RL: the env's 300 / 600 / 800), that step
   gets `timeouts = True` and a new random goal takes over from the next step;
4. reward = 1 if ‖xy_{t+1} − goal‖ ≤ 0.5 (the env's reward, after the step), terminals all
   False (the point mass never terminates); the last step of the run is a timeout too.

Episodes (`episode_bounds`) are therefore the segments between goal switches, what
Diffuser's `maze2d_set_terminals` approximates on D4RL's files. Deliberate differences from
D4RL's script: it re-records the pre-step observation after a goal switch (its loop skips
`s = ns`), we record the true state sequence; its time limit fires one step late (segments
of up to 301 steps); its waypoints get U(0, 0.2) jitter inside each cell, ours are the cell
centres; D4RL's velocity check (displacement per step < 0.1) cannot fail under the
±5 qvel clip and is omitted.

Randomness depends only on (seed, global step index): the action noise and the candidate
next goal of step t come from `fold_in(key, t)`, so chunking does not change the data and
both backends consume the same draws. Backends: "mjx" (default; one jitted `lax.scan` per
chunk, ~24k steps/s on a 2-core CPU) and "native" (a Python loop over `mujoco.mj_step` on
`env.mj_model`, ~12k steps/s there, used to cross-check the MJX physics).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from rdm_jax.data.d4rl import TransitionData
from rdm_jax.data.names import DEFAULT_STEPS, ProgressFn, code_version
from rdm_jax.envs import maze2d, mazes

_LOG = logging.getLogger(__name__)

GENERATOR_VERSION = 1  # Bump when the generated data for a given request changes.
MAZE_DATASETS = ("maze2d-umaze", "maze2d-medium", "maze2d-large")
BACKENDS = ("mjx", "native")  # values of `physics`
DEFAULT_PHYSICS = "mjx"
_OPTIONS = ("action_noise", "chunk_size", "max_segment_steps")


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
    """

    action_noise: float = 0.5
    solve_thresh: float = 0.1
    max_segment_steps: int = 300
    goal_noise: float = 0.1
    p_gain: float = 10.0
    d_gain: float = 1.0

    def __post_init__(self):
        if not self.action_noise >= 0:
            raise ValueError(f"action_noise must be >= 0; got {self.action_noise}.")
        if not self.solve_thresh > 0:
            raise ValueError(f"solve_thresh must be > 0; got {self.solve_thresh}.")
        if self.max_segment_steps < 1:
            raise ValueError(f"max_segment_steps must be >= 1; got {self.max_segment_steps}.")


class _Keys(NamedTuple):
    """Named streams of the root key."""

    reset: jax.Array
    noise: jax.Array
    goal: jax.Array


class _Carry(NamedTuple):
    """Scan carry: the env state (its info holds the current goal) and two counters."""

    state: State  # info["goal"] [2], info["goal_cell"] [2] int32: the current goal
    t: jax.Array  # [] int32, global step index
    seg_t: jax.Array  # [] int32, steps since the last goal switch


class _Draws(NamedTuple):
    """The random inputs of one step (a function of the seed and the step index only)."""

    noise: jax.Array  # [2] action noise, already scaled by σ
    goal: jax.Array  # [2] the goal that takes over if this step ends a segment
    goal_cell: jax.Array  # [2] int32, its cell


class _Record(NamedTuple):
    """What one step writes into the dataset."""

    obs: jax.Array  # [4]
    action: jax.Array  # [2]
    reward: jax.Array  # []
    timeout: jax.Array  # [] bool
    goal: jax.Array  # [2]
    next_obs: jax.Array  # [4]


def _split_keys(seed: int) -> _Keys:
    k_reset, k_noise, k_goal = jax.random.split(jax.random.PRNGKey(seed), 3)
    return _Keys(reset=k_reset, noise=k_noise, goal=k_goal)


def _draws(params: maze2d.MazeParams, cfg: MazeDataConfig, keys: _Keys, t: jax.Array) -> _Draws:
    """Step t's action noise and candidate goal."""
    noise = cfg.action_noise * jax.random.normal(jax.random.fold_in(keys.noise, t), (2,))
    k_cell, k_offset = jax.random.split(jax.random.fold_in(keys.goal, t))
    cell = params.open_cells[jax.random.randint(k_cell, (), 0, params.n_open)]
    offset = jax.random.uniform(k_offset, (2,), minval=-cfg.goal_noise, maxval=cfg.goal_noise)
    return _Draws(noise=noise, goal=mazes.cell_to_xy(cell) + offset, goal_cell=cell)


def _env_config() -> maze2d.MazeConfig:
    # multi2d: the reset draws a random goal too.
    return maze2d.MazeConfig(kind="multi2d")


def _initial_carry(params: maze2d.MazeParams, keys: _Keys) -> _Carry:
    state = maze2d.maze_reset(params, _env_config(), keys.reset)
    zero = jnp.zeros((), jnp.int32)
    return _Carry(state=state, t=zero, seg_t=zero)


def _step(params, cfg: MazeDataConfig, keys: _Keys, carry: _Carry) -> tuple[_Carry, _Record]:
    """One controller step, the physics step and the goal bookkeeping."""
    state = carry.state
    draws = _draws(params, cfg, keys, carry.t)
    target = mazes.cell_to_xy(state.info["goal_cell"])  # [2] nominal point of the goal cell
    pd = maze2d.maze_waypoint_action(params, state.obs, target, cfg.p_gain, cfg.d_gain)
    action = jnp.clip(pd + draws.noise, -1.0, 1.0)
    reached = jnp.linalg.norm(state.obs[:2] - target) < cfg.solve_thresh
    timeout = reached | (carry.seg_t + 1 >= cfg.max_segment_steps)
    nxt = maze2d.maze_step(params, _env_config(), state, action)
    record = _Record(state.obs, action, nxt.reward, timeout, state.info["goal"], nxt.obs)
    info = {
        **nxt.info,
        "goal": jnp.where(timeout, draws.goal, state.info["goal"]),
        "goal_cell": jnp.where(timeout, draws.goal_cell, state.info["goal_cell"]),
    }
    carry = _Carry(
        state=nxt.replace(info=info),
        t=carry.t + 1,
        seg_t=jnp.where(timeout, 0, carry.seg_t + 1),
    )
    return carry, record


@functools.partial(jax.jit, static_argnames=("cfg", "length"))
def _mjx_chunk(params, cfg: MazeDataConfig, keys: _Keys, carry: _Carry, length: int):
    """`length` steps as one scan. -> (carry, _Record of [length, ...] arrays)."""
    return jax.lax.scan(lambda c, _: _step(params, cfg, keys, c), carry, None, length)


_initial_carry_jit = jax.jit(_initial_carry)
_draws_for_steps = jax.jit(
    jax.vmap(_draws, in_axes=(None, None, None, 0)), static_argnames=("cfg",)
)  # t [C] -> _Draws of [C, ...]


def _native_chunk(
    env: maze2d.MazeEnv,
    cfg: MazeDataConfig,
    data: mujoco.MjData,
    goal: np.ndarray,
    goal_cell: np.ndarray,
    seg_t: int,
    draws: _Draws,
    out: dict[str, np.ndarray],
    start: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The same step as `_step`, in numpy + `mujoco.mj_step`; writes rows start.. of `out`."""
    table = mazes.next_cell_table(mazes.pad_maze(env.maze, mazes.GRID_SHAPE))
    n_rows, n_cols = mazes.GRID_SHAPE
    hi = np.array([n_rows - 1, n_cols - 1])
    noise, new_goal, new_cell = (np.asarray(x) for x in draws)
    radius = env.config.goal_radius
    for i in range(noise.shape[0]):
        obs = np.concatenate([data.qpos, data.qvel]).astype(np.float32)
        xy, vel = obs[:2], obs[2:]
        target = goal_cell.astype(np.float32)
        k_from = np.clip(mazes.xy_to_cell(xy), 0, hi) @ [n_cols, 1]
        k_to = np.clip(goal_cell, 0, hi) @ [n_cols, 1]
        k_next = table[k_from, k_to]
        if k_from != k_to:
            target_pd = mazes.cell_center_xy(np.array([k_next // n_cols, k_next % n_cols]))
        else:
            target_pd = target
        pd = np.clip(cfg.p_gain * (target_pd - xy) - cfg.d_gain * vel, -1.0, 1.0)
        action = np.clip(pd + noise[i], -1.0, 1.0).astype(np.float32)
        timeout = np.linalg.norm(xy - target) < cfg.solve_thresh
        timeout = bool(timeout or seg_t + 1 >= cfg.max_segment_steps)
        data.qvel[:] = np.clip(data.qvel, -maze2d.MAX_SPEED, maze2d.MAX_SPEED)
        data.ctrl[:] = action
        mujoco.mj_step(env.mj_model, data)
        nxt = np.concatenate([data.qpos, data.qvel]).astype(np.float32)
        row = start + i
        out["observations"][row] = obs
        out["actions"][row] = action
        out["rewards"][row] = float(np.linalg.norm(nxt[:2] - goal) <= radius)
        out["timeouts"][row] = timeout
        out["goal"][row] = goal
        out["next_observations"][row] = nxt
        if timeout:
            goal, goal_cell, seg_t = new_goal[i].copy(), new_cell[i].copy(), 0
        else:
            seg_t += 1
    return goal, goal_cell, seg_t


def _check_request(name: str, num_steps: int, chunk_size: int, physics: str) -> None:
    if name not in MAZE_DATASETS:
        hint = " (Multi2D trains on the maze2d-* data of its layout)" if "multi2d" in name else ""
        raise ValueError(f"Unknown maze dataset {name!r}; expected one of {MAZE_DATASETS}{hint}.")
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1; got {num_steps}.")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1; got {chunk_size}.")
    if physics not in BACKENDS:
        raise ValueError(f"Unknown maze physics {physics!r}; expected one of {BACKENDS}.")


def generate_maze_dataset(
    name: str = "maze2d-umaze",
    num_steps: int | None = None,
    seed: int = 0,
    action_noise: float = 0.5,
    physics: str = "mjx",
    chunk_size: int = 20_000,
    max_segment_steps: int | None = None,
    progress: ProgressFn | None = None,
) -> TransitionData:
    """Generates a Maze2D dataset by D4RL's recipe (see the module docstring).

    Args:
      name: "maze2d-umaze" | "maze2d-medium" | "maze2d-large".
      num_steps: N transitions (default D4RL's 1M / 2M / 4M, `DEFAULT_STEPS`).
      seed: root seed; the same (seed, settings, backend) gives identical data.
      action_noise: σ of the Gaussian action noise (D4RL: 0.5).
      physics: "mjx" (jitted scan, default) or "native" (Python loop over mujoco.mj_step).
      chunk_size: steps per jitted scan (bounds device memory; does not change the data).
      max_segment_steps: forced goal switch after this many steps (default: the env's
        episode length 300 / 600 / 800).
      progress: called after every chunk with (steps done, num_steps).

    Returns:
      TransitionData: observations [N, 4], actions [N, 2], rewards [N], terminals [N] (all
      False), timeouts [N] (True at every goal switch and at N-1), next_observations [N, 4],
      infos {"goal": [N, 2]}, and metadata (env, physics, policy, seed, steps, versions).
    """
    num_steps = DEFAULT_STEPS.get(name, 0) if num_steps is None else int(num_steps)
    _check_request(name, num_steps, chunk_size, physics)
    env = maze2d.make_maze(name)
    if max_segment_steps is None:
        max_segment_steps = env.episode_length
    cfg = MazeDataConfig(action_noise=float(action_noise), max_segment_steps=max_segment_steps)
    keys = _split_keys(seed)
    params = env.params
    carry = _initial_carry_jit(params, keys)
    n = num_steps
    out = {
        "observations": np.zeros((n, 4), np.float32),
        "actions": np.zeros((n, 2), np.float32),
        "rewards": np.zeros((n,), np.float32),
        "timeouts": np.zeros((n,), bool),
        "goal": np.zeros((n, 2), np.float32),
        "next_observations": np.zeros((n, 4), np.float32),
    }
    if physics == "native":
        data = mujoco.MjData(env.mj_model)
        data.qpos[:] = np.asarray(carry.state.pipeline_state.qpos)
        data.qvel[:] = np.asarray(carry.state.pipeline_state.qvel)
        goal = np.asarray(carry.state.info["goal"])
        goal_cell = np.asarray(carry.state.info["goal_cell"])
        seg_t = 0
    for start in range(0, n, chunk_size):
        stop = min(start + chunk_size, n)
        if physics == "mjx":
            # Always a full chunk (one compile); the tail of the last one is dropped.
            carry, rec = _mjx_chunk(params, cfg, keys, carry, chunk_size)
            rec = jax.tree.map(lambda x, k=stop - start: np.asarray(x[:k]), rec)
            out["observations"][start:stop] = rec.obs
            out["actions"][start:stop] = rec.action
            out["rewards"][start:stop] = rec.reward
            out["timeouts"][start:stop] = rec.timeout
            out["goal"][start:stop] = rec.goal
            out["next_observations"][start:stop] = rec.next_obs
        else:
            t = jnp.arange(start, stop, dtype=jnp.int32)
            draws = _draws_for_steps(params, cfg, keys, t)
            goal, goal_cell, seg_t = _native_chunk(
                env, cfg, data, goal, goal_cell, seg_t, draws, out, start
            )
        if progress is not None:
            progress(stop, n)
    out["timeouts"][-1] = True  # The run ends: the last segment is truncated.
    metadata = {
        "dataset": name,
        "env": name,
        "generator": f"rdm_jax.data.maze_data v{GENERATOR_VERSION}",
        "physics": "mjx" if physics == "mjx" else f"native-mujoco-{mujoco.__version__}",
        "policy": (
            f"waypoint PD (p={cfg.p_gain}, d={cfg.d_gain}) + N(0, {cfg.action_noise}^2) noise, "
            f"goal switch at dist<{cfg.solve_thresh} or {cfg.max_segment_steps} steps"
        ),
        "action_noise": cfg.action_noise,
        "max_segment_steps": cfg.max_segment_steps,
        "seed": int(seed),
        "steps": n,
        **code_version(),
    }
    return TransitionData(
        observations=out["observations"],
        actions=out["actions"],
        rewards=out["rewards"],
        terminals=np.zeros((n,), bool),
        timeouts=out["timeouts"],
        next_observations=out["next_observations"],
        infos={"goal": out["goal"]},
        metadata=metadata,
    )


def data_options(name: str, options: dict) -> dict:
    """`options` of `generate_maze_dataset` with defaults filled in (for cache keys).

    Raises:
      ValueError: an unknown option name.
    """
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise ValueError(f"{name}: unknown options {unknown}; expected some of {list(_OPTIONS)}.")
    maze = mazes.get_maze(name)
    max_segment_steps = options.get("max_segment_steps")
    return {
        **options,
        "action_noise": float(options.get("action_noise", 0.5)),
        "max_segment_steps": int(max_segment_steps or maze2d.EPISODE_LENGTHS[maze.name]),
    }


def generate(name, num_steps, seed, physics, progress=None, **options) -> TransitionData:
    """`generate_maze_dataset` with the `generate.generate_dataset` signature."""
    return generate_maze_dataset(
        name, num_steps, seed, physics=physics, progress=progress, **options
    )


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
