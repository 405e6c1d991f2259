"""Maze2D offline datasets by D4RL's recipe: one long run of a noisy waypoint controller.

D4RL (scripts/generation/generate_maze2d_datasets.py with `--noisy`, relabelled with sparse
rewards) and this module, step by step:

1. reset at a random open cell (+ U(±0.1), qvel ~ N(0, 0.1²)) with a random goal: a random
   open cell's nominal point + U(±0.1) (`infos/goal`);
2. every step: a = clip(PD(obs, waypoint) + N(0, σ²), -1, 1) with σ = `action_noise` (0.5)
   and PD gains 10 / 1, aimed at a waypoint of a shortest path to the goal cell, chosen by
   `waypoint_rule` (`WaypointRule`; the controller's settings and waypoint logic are in
   `maze_controller`):
   - "d4rl" (default; D4RL's `pointmaze/waypoint_controller.py`): when a goal is set, the
     waypoints are the cells of a shortest path from D4RL's gridified position
     (round(x), round(y)) to the goal cell, each at its nominal point minus U(0, 0.2) per axis
     (the goal cell's exactly at its nominal point); the controller aims at the current
     waypoint and moves on to the next one only once within `solve_thresh` (0.1) of it;
   - "cell" (the rule of generator v1, kept for the planners trained on it): aim at the
     geometric centre of the next shortest-path cell, switching as soon as the mass enters a
     new cell (`mazes.waypoint_policy`); 9-20 % shorter segments than D4RL's.
   Inside the goal's reach both aim at the goal cell's nominal point (D4RL's controller aims
   at the rounded target, not the noisy one);
3. the goal is *reached* when ‖xy − target‖ < `solve_thresh` (0.1), judged on the
   observation before the action, as D4RL does. On reaching it, or after
   `max_segment_steps` steps with one goal (D4RL: the env's 300 / 600 / 800), that step
   gets `timeouts = True` and a new random goal takes over from the next step;
4. reward = 1 if ‖xy_{t+1} − goal‖ ≤ 0.5 (the env's reward, after the step), terminals all
   False (the point mass never terminates); the last step of the run is a timeout too.

Episodes (`episode_bounds`) are therefore the segments between *data* goal switches (D4RL's
U-Maze file: 12,459 in 1M steps, 80.3 steps each). They are not Diffuser's training
episodes: Diffuser rewrites the timeouts at the *evaluation* goal (`maze2d_set_terminals`,
`maze_segments.segment_at_eval_goal`), which gives long paths. Deliberate differences from D4RL's
script: it re-records the pre-step observation after a goal switch (its loop skips
`s = ns`), we record the true state sequence; its time limit fires one step late (segments
of up to 301 steps); the "d4rl" rule's jitter is drawn when a waypoint becomes current rather
than for the whole path at once (the same distribution); a gridified start inside a wall
(possible within 0.1 of a wall's edge) falls back to the cell that contains the mass;
D4RL's velocity check (displacement per step < 0.1) cannot fail under the
±5 qvel clip and is omitted.

Randomness depends only on (seed, global step index): the action noise and the candidate
next goal of step t come from `fold_in(key, t)`, so chunking does not change the data and
both backends consume the same draws. Backends: "mjx" (default; one jitted `lax.scan` per
chunk, ~24k steps/s on a 2-core CPU) and "native" (a Python loop over `mujoco.mj_step` on
`env.mj_model`, ~12k steps/s there, used to cross-check the MJX physics).
"""

from __future__ import annotations

import functools
import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from rdm_jax import tasks
from rdm_jax.data.maze_controller import (
    DEFAULT_WAYPOINT_RULE,
    WAYPOINT_JITTER,
    MazeDataConfig,
    WaypointRule,
    _native_next_cell,
    _native_waypoint_xy,
    d4rl_waypoint_step,
)
from rdm_jax.data.names import DEFAULT_STEPS, ProgressFn, code_version
from rdm_jax.data.transitions import TransitionData
from rdm_jax.envs import maze2d, mazes

_LOG = logging.getLogger(__name__)

# Bump when the generated data for a given request changes (2: the "d4rl" waypoint rule is
# the default; "cell" requests give v1's data).
GENERATOR_VERSION = 2
MAZE_DATASETS = ("maze2d-umaze", "maze2d-medium", "maze2d-large")
BACKENDS = ("mjx", "native")  # values of `physics`
DEFAULT_PHYSICS = "mjx"
_OPTIONS = ("action_noise", "chunk_size", "max_segment_steps", "waypoint_rule")


class _Keys(NamedTuple):
    """Named streams of the root key."""

    reset: jax.Array
    noise: jax.Array
    goal: jax.Array


class _Carry(NamedTuple):
    """Scan carry: the env state (its info holds the current goal), counters, the waypoint."""

    state: State  # info["goal"] [2], info["goal_cell"] [2] int32: the current goal
    t: jax.Array  # [] int32, global step index
    seg_t: jax.Array  # [] int32, steps since the last goal switch
    wp_cell: jax.Array  # [2] int32, the "d4rl" rule's current waypoint cell
    wp_xy: jax.Array  # [2] float32, its point (nominal point minus jitter)
    new_goal: jax.Array  # [] bool, a goal took over: plan the waypoints at this step


class _Draws(NamedTuple):
    """The random inputs of one step (a function of the seed and the step index only)."""

    noise: jax.Array  # [2] action noise, already scaled by σ
    goal: jax.Array  # [2] the goal that takes over if this step ends a segment
    goal_cell: jax.Array  # [2] int32, its cell
    jitter: jax.Array  # [2, 2] U(0, WAYPOINT_JITTER): for a first and an advanced waypoint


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
    # A stream of its own (fold_in of the goal stream), so the "cell" rule's draws are v1's.
    k_jitter = jax.random.fold_in(jax.random.fold_in(keys.goal, t), 1)
    jitter = WAYPOINT_JITTER * jax.random.uniform(k_jitter, (2, 2))
    return _Draws(noise=noise, goal=mazes.cell_to_xy(cell) + offset, goal_cell=cell, jitter=jitter)


def _env_config() -> maze2d.MazeConfig:
    # multi2d: the reset draws a random goal too.
    return maze2d.MazeConfig(kind="multi2d")


def _initial_carry(params: maze2d.MazeParams, keys: _Keys) -> _Carry:
    state = maze2d.maze_reset(params, _env_config(), keys.reset)
    zero = jnp.zeros((), jnp.int32)
    cell = state.info["goal_cell"]
    return _Carry(
        state=state,
        t=zero,
        seg_t=zero,
        wp_cell=cell,
        wp_xy=mazes.cell_to_xy(cell),
        new_goal=jnp.ones((), bool),
    )


def _step(params, cfg: MazeDataConfig, keys: _Keys, carry: _Carry) -> tuple[_Carry, _Record]:
    """One controller step, the physics step and the goal bookkeeping."""
    state = carry.state
    draws = _draws(params, cfg, keys, carry.t)
    goal_cell = state.info["goal_cell"]
    target = mazes.cell_to_xy(goal_cell)  # [2] nominal point of the goal cell
    xy, vel = state.obs[:2], state.obs[2:]
    wp_cell, wp_xy = carry.wp_cell, carry.wp_xy  # only the "d4rl" rule tracks waypoints
    if cfg.waypoint_rule == WaypointRule.D4RL:
        wp = d4rl_waypoint_step(
            params, xy, goal_cell, wp_cell, wp_xy, carry.new_goal, draws.jitter, cfg.solve_thresh
        )
        wp_cell, wp_xy = wp.wp_cell, wp.wp_xy
        pd = jnp.clip(cfg.p_gain * (wp.aim - xy) - cfg.d_gain * vel, -1.0, 1.0)
    else:
        pd = maze2d.maze_waypoint_action(params, state.obs, target, cfg.p_gain, cfg.d_gain)
    action = jnp.clip(pd + draws.noise, -1.0, 1.0)
    reached = jnp.linalg.norm(xy - target) < cfg.solve_thresh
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
        wp_cell=wp_cell,
        wp_xy=wp_xy,
        new_goal=timeout,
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


class _NativeCarry(NamedTuple):
    """The native loop's carry between chunks (numpy twins of `_Carry`'s fields)."""

    goal: np.ndarray  # [2]
    goal_cell: np.ndarray  # [2] int
    seg_t: int
    wp_cell: np.ndarray  # [2] int
    wp_xy: np.ndarray  # [2] float32
    new_goal: bool


def _native_chunk(
    env: maze2d.MazeEnv,
    cfg: MazeDataConfig,
    data: mujoco.MjData,
    carry: _NativeCarry,
    draws: _Draws,
    out: dict[str, np.ndarray],
    start: int,
) -> _NativeCarry:
    """The same step as `_step`, in numpy + `mujoco.mj_step`; writes rows start.. of `out`."""
    table = mazes.next_cell_table(mazes.pad_maze(env.maze, mazes.GRID_SHAPE))
    noise, new_goal, new_cell, jitter = (np.asarray(x) for x in draws)
    radius = env.config.goal_radius
    goal, goal_cell, seg_t = carry.goal, carry.goal_cell, carry.seg_t
    wp_cell, wp_xy, fresh = carry.wp_cell, carry.wp_xy, carry.new_goal
    for i in range(noise.shape[0]):
        obs = np.concatenate([data.qpos, data.qvel]).astype(np.float32)
        xy, vel = obs[:2], obs[2:]
        target = goal_cell.astype(np.float32)
        solved = np.linalg.norm(xy - target) < cfg.solve_thresh
        if cfg.waypoint_rule == WaypointRule.CELL:
            k_next = _native_next_cell(table, mazes.xy_to_cell(xy), goal_cell)
            same = np.all(mazes.xy_to_cell(xy) == goal_cell)
            target_pd = target if same else mazes.cell_center_xy(k_next)
        else:  # D4RL's waypoints (see `d4rl_waypoint_step`)
            if fresh:
                begin = np.round(xy).astype(np.int64)
                is_wall = np.all(_native_next_cell(table, begin, goal_cell) == begin) and np.any(
                    begin != goal_cell
                )
                begin = mazes.xy_to_cell(xy) if is_wall else begin
                wp_cell = _native_next_cell(table, begin, goal_cell)
                wp_xy = _native_waypoint_xy(wp_cell, goal_cell, jitter[i, 0])
            target_pd = target if solved else wp_xy
            if not solved and np.linalg.norm(xy - wp_xy) < cfg.solve_thresh:
                wp_cell = _native_next_cell(table, wp_cell, goal_cell)
                wp_xy = _native_waypoint_xy(wp_cell, goal_cell, jitter[i, 1])
        pd = np.clip(cfg.p_gain * (target_pd - xy) - cfg.d_gain * vel, -1.0, 1.0)
        action = np.clip(pd + noise[i], -1.0, 1.0).astype(np.float32)
        timeout = bool(solved or seg_t + 1 >= cfg.max_segment_steps)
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
        fresh = timeout
        if timeout:
            goal, goal_cell, seg_t = new_goal[i].copy(), new_cell[i].copy(), 0
        else:
            seg_t += 1
    return _NativeCarry(goal, goal_cell, seg_t, wp_cell, wp_xy, fresh)


def _check_request(name: str, num_steps: int, chunk_size: int, physics: str) -> None:
    if name not in MAZE_DATASETS:
        task = tasks.find(name)
        multi = task is not None and task.is_maze and not task.fixed_goal
        hint = " (Multi2D trains on the maze2d-* data of its layout)" if multi else ""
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
    waypoint_rule: WaypointRule | str = DEFAULT_WAYPOINT_RULE,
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
      waypoint_rule: "d4rl" (D4RL's waypoint controller, default) or "cell" (generator
        v1's rule); see `WaypointRule` and the module docstring.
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
    cfg = MazeDataConfig(
        action_noise=float(action_noise),
        max_segment_steps=max_segment_steps,
        waypoint_rule=waypoint_rule,
    )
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
        native = _NativeCarry(
            goal=np.asarray(carry.state.info["goal"]),
            goal_cell=np.asarray(carry.state.info["goal_cell"]),
            seg_t=0,
            wp_cell=np.asarray(carry.wp_cell),
            wp_xy=np.asarray(carry.wp_xy),
            new_goal=True,
        )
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
            native = _native_chunk(env, cfg, data, native, draws, out, start)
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
            f"waypoint rule {cfg.waypoint_rule.value!r}, "
            f"goal switch at dist<{cfg.solve_thresh} or {cfg.max_segment_steps} steps"
        ),
        "action_noise": cfg.action_noise,
        "waypoint_rule": cfg.waypoint_rule.value,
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
        "waypoint_rule": WaypointRule(options.get("waypoint_rule", DEFAULT_WAYPOINT_RULE)).value,
    }


def generate(name, num_steps, seed, physics, progress=None, **options) -> TransitionData:
    """`generate_maze_dataset` with the `generate.generate_dataset` signature."""
    return generate_maze_dataset(
        name, num_steps, seed, physics=physics, progress=progress, **options
    )
