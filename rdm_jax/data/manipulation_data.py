"""Scripted demonstrations for the manipulation tasks, in the D4RL layout.

Datasets `open-box-demos`, `close-box-demos`, `close-fridge-demos`: fixed-length episodes
(`manipulation.EPISODE_LENGTH` = 200 steps, reset from the env's own randomisation) of a
waypoint controller with noise, `scripted_action`:

  REACH    move to the task's approach point (`TaskSpec.approach` from the grasp point =
           handle + waypoint offset: above the lid's bar, beside the fridge's), open;
  DESCEND  move straight onto the grasp point, open;
  GRASP    hold there and close the gripper for `close_steps` steps;
  DRIVE    move the grip point along the handle's arc: the target is the handle position
           `arc_step` rad further along the hinge's motion plus the grip-to-handle offset
           measured when DRIVE began, until the angle is `overshoot` rad past the goal;
  RELEASE  hold and open for `release_steps` steps;
  RETREAT  back off by `RETREAT_OFFSET` from where it released and stay there.

Actions are a = clip((target - grip point) / ACTION_SCALE, -1, 1) ⊕ gripper command, plus
N(0, action_noise²) noise on all four entries before clipping. Each episode draws one
waypoint offset ~ N(0, waypoint_noise²) per axis (the grasp point misses the handle centre
by it), so some grasps land off the handle or slip and the episode fails; the success
rate is in the metadata. There is no re-grasp.

Layout: observations / next_observations [N, 12], actions [N, 4], rewards [N] (the env's
progress reward), terminals [N] all False (the tasks never terminate), timeouts [N] True at
the last step of every episode (and at N - 1), infos/success [N] bool (the env's success
after the step), infos/phase [N] int32 (the controller phase that chose the action).

Randomness depends only on (seed, episode index): episode j uses `fold_in(key, j)` for its
reset, waypoint offset and action noise, so the batch size (`chunk_size` episodes per
jitted `vmap` of a `lax.scan`) does not change the data. Episodes are concatenated in index
order and the last one is cut at `num_steps`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from rdm_jax.data.names import DEFAULT_STEPS, ProgressFn, code_version
from rdm_jax.data.transitions import TransitionData
from rdm_jax.envs import manipulation

GENERATOR_VERSION = 1  # Bump when the generated data for a given request changes.
DEMO_SUFFIX = "-demos"
MANIPULATION_DATASETS = tuple(f"{t}{DEMO_SUFFIX}" for t in manipulation.TASK_NAMES)
BACKENDS = ("mjx",)  # values of `physics`
DEFAULT_PHYSICS = "mjx"
_OPTIONS = ("action_noise", "waypoint_noise", "chunk_size")

# Controller phases (values of infos/phase).
REACH, DESCEND, GRASP, DRIVE, RELEASE, RETREAT = range(6)
PHASE_NAMES = ("reach", "descend", "grasp", "drive", "release", "retreat")
_GRIP = jnp.asarray([-1.0, -1.0, 1.0, 1.0, -1.0, -1.0])  # gripper command per phase
RETREAT_OFFSET = (0.0, 0.0, 0.1)  # m, retreat displacement from the release point


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static settings of the scripted controller (hashable; a static jit argument).

    Attributes:
      reach_tol: m; REACH ends when the grip point is this close to its waypoint.
      grasp_tol: m; DESCEND ends when the grip point is this close to the grasp point.
      close_steps: steps of GRASP (closing the fingers).
      release_steps: steps of RELEASE (opening the fingers).
      arc_step: rad of hinge motion the DRIVE target leads the current angle by.
      overshoot: rad past the goal at which DRIVE ends.
    """

    reach_tol: float = 0.01
    grasp_tol: float = 0.005
    close_steps: int = 6
    release_steps: int = 5
    arc_step: float = 0.05
    overshoot: float = 0.1

    def __post_init__(self):
        if not (self.reach_tol > 0 and self.grasp_tol > 0 and self.arc_step > 0):
            raise ValueError(
                f"reach_tol, grasp_tol and arc_step must be > 0; got {self.reach_tol}, "
                f"{self.grasp_tol}, {self.arc_step}."
            )


class NoiseScales(NamedTuple):
    """The demonstrations' noise (traced: changing it does not recompile)."""

    action: jax.Array  # [] σ of the Gaussian added to every action entry before clipping
    waypoint: jax.Array  # [] σ (m) of the per-episode grasp-point offset, per axis


DEFAULT_NOISE = {"action_noise": 0.3, "waypoint_noise": 0.008}


def noise_scales(action_noise: float, waypoint_noise: float) -> NoiseScales:
    """Checked `NoiseScales` from two floats.

    Raises:
      ValueError: a negative or non-finite scale.
    """
    if not (0 <= action_noise < np.inf and 0 <= waypoint_noise < np.inf):
        raise ValueError(
            f"noise scales must be finite and >= 0; got action_noise={action_noise}, "
            f"waypoint_noise={waypoint_noise}."
        )
    return NoiseScales(jnp.float32(action_noise), jnp.float32(waypoint_noise))


class ControllerState(NamedTuple):
    """The scripted controller's memory (one episode)."""

    phase: jax.Array  # [] int32, one of REACH..RETREAT
    timer: jax.Array  # [] int32, steps spent in the current phase
    grip_offset: jax.Array  # [3] grip point - handle when DRIVE began
    anchor: jax.Array  # [3] grip point when RELEASE began


def controller_init() -> ControllerState:
    """The state at the start of an episode (REACH)."""
    zero = jnp.zeros((), jnp.int32)
    return ControllerState(zero, zero, jnp.zeros(3), jnp.zeros(3))


def scripted_action(
    params: manipulation.TaskParams,
    cfg: ControllerConfig,
    ctrl: ControllerState,
    obs: jax.Array,
    offset: jax.Array,
) -> tuple[jax.Array, ControllerState]:
    """The noiseless waypoint action for `obs` (see the module docstring). Pure.

    Args:
      params: the task's `TaskParams`.
      cfg: controller settings.
      ctrl: the controller state before this step.
      obs: [OBS_SIZE] observation (layout in `rdm_jax.envs.manipulation`).
      offset: [3] this episode's grasp-point offset from the handle centre (m).

    Returns:
      (action [4] in [-1, 1], the controller state after choosing it).
    """
    grip, handle, angle = obs[0:3], obs[4:7], obs[7]
    grasp_point = handle + offset
    above = grasp_point + params.approach
    stop_angle = params.goal + params.direction * cfg.overshoot
    # Does the current phase end before this step's action?
    ends = jnp.stack(
        [
            jnp.linalg.norm(grip - above) < cfg.reach_tol,
            jnp.linalg.norm(grip - grasp_point) < cfg.grasp_tol,
            ctrl.timer + 1 >= cfg.close_steps,
            params.direction * (angle - stop_angle) >= 0.0,
            ctrl.timer + 1 >= cfg.release_steps,
            False,
        ]
    )[ctrl.phase]
    phase = ctrl.phase + ends.astype(jnp.int32)
    ctrl = ControllerState(
        phase=phase,
        timer=jnp.where(ends, 0, ctrl.timer + 1),
        grip_offset=jnp.where(ends & (phase == DRIVE), grip - handle, ctrl.grip_offset),
        anchor=jnp.where(ends & (phase == RELEASE), grip, ctrl.anchor),
    )
    ahead = manipulation.handle_position(params, angle + params.direction * cfg.arc_step)
    targets = jnp.stack(
        [
            above,
            grasp_point,
            grasp_point,
            ahead + ctrl.grip_offset,
            ctrl.anchor,
            ctrl.anchor + jnp.asarray(RETREAT_OFFSET),
        ]
    )  # [6, 3]
    move = jnp.clip((targets[phase] - grip) / manipulation.ACTION_SCALE, -1.0, 1.0)
    return jnp.concatenate([move, _GRIP[phase][None]]), ctrl


class _EpisodeKeys(NamedTuple):
    """Named streams of one episode's key."""

    reset: jax.Array
    offset: jax.Array
    noise: jax.Array


class _Carry(NamedTuple):
    """Scan carry of one episode."""

    state: State
    ctrl: ControllerState


class Record(NamedTuple):
    """What one step writes into the dataset (per episode: [T, ...] arrays)."""

    obs: jax.Array  # [12]
    action: jax.Array  # [4]
    reward: jax.Array  # []
    success: jax.Array  # [] bool, after the step
    phase: jax.Array  # [] int32
    next_obs: jax.Array  # [12]


def run_episode(
    params: manipulation.TaskParams,
    cfg: ControllerConfig,
    noise: NoiseScales,
    key: jax.Array,
    length: int,
) -> Record:
    """One scripted episode of `length` steps as a `lax.scan`. -> Record of [length, ...]."""
    keys = _EpisodeKeys(*jax.random.split(key, 3))
    offset = noise.waypoint * jax.random.normal(keys.offset, (3,))

    def body(carry: _Carry, t: jax.Array) -> tuple[_Carry, Record]:
        raw, ctrl = scripted_action(params, cfg, carry.ctrl, carry.state.obs, offset)
        eps = jax.random.normal(jax.random.fold_in(keys.noise, t), (4,))
        action = jnp.clip(raw + noise.action * eps, -1.0, 1.0)
        nxt = manipulation.task_step(params, carry.state, action)
        success = nxt.metrics["success"] > 0
        record = Record(carry.state.obs, action, nxt.reward, success, ctrl.phase, nxt.obs)
        return _Carry(nxt, ctrl), record

    carry = _Carry(manipulation.task_reset(params, keys.reset), controller_init())
    _, records = jax.lax.scan(body, carry, jnp.arange(length, dtype=jnp.int32))
    return records


@functools.partial(jax.jit, static_argnames=("cfg", "length"))
def run_episodes(
    params: manipulation.TaskParams,
    cfg: ControllerConfig,
    noise: NoiseScales,
    root: jax.Array,
    indices: jax.Array,
    length: int,
) -> Record:
    """Episodes `indices` [B] (keys `fold_in(root, j)`), vmapped. -> Record of [B, T, ...]."""
    keys = jax.vmap(lambda j: jax.random.fold_in(root, j))(indices)
    return jax.vmap(lambda k: run_episode(params, cfg, noise, k, length))(keys)


def task_name(name: str) -> str:
    """ "open-box-demos" -> "open-box".

    Raises:
      ValueError: not one of `MANIPULATION_DATASETS`.
    """
    if name not in MANIPULATION_DATASETS:
        raise ValueError(
            f"Unknown manipulation dataset {name!r}; expected one of {list(MANIPULATION_DATASETS)}."
        )
    return name.removesuffix(DEMO_SUFFIX)


def generate_manipulation_dataset(
    name: str = "open-box-demos",
    num_steps: int | None = None,
    seed: int = 0,
    physics: str = "mjx",
    action_noise: float = DEFAULT_NOISE["action_noise"],
    waypoint_noise: float = DEFAULT_NOISE["waypoint_noise"],
    chunk_size: int = 64,
    progress: ProgressFn | None = None,
) -> TransitionData:
    """Generates a scripted-demonstration dataset (see the module docstring).

    Args:
      name: one of `MANIPULATION_DATASETS`.
      num_steps: N transitions (default `DEFAULT_STEPS[name]`).
      seed: root seed; the same (seed, settings) gives identical data.
      physics: "mjx" (the only backend).
      action_noise: σ of the Gaussian action noise.
      waypoint_noise: σ (m) of the per-episode grasp-point offset.
      chunk_size: episodes per jitted batch (does not change the data).
      progress: called after every batch with (steps done, num_steps).

    Returns:
      TransitionData: observations / next_observations [N, 12], actions [N, 4], rewards,
      terminals (False), timeouts [N]; infos {"success": bool [N], "phase": int32 [N]};
      metadata with env, policy, noise, seed, steps, episodes, success rates, versions.
    """
    task = task_name(name)
    num_steps = DEFAULT_STEPS[name] if num_steps is None else int(num_steps)
    if num_steps < 1 or chunk_size < 1:
        raise ValueError(f"num_steps and chunk_size must be >= 1; got {num_steps}, {chunk_size}.")
    if physics not in BACKENDS:
        raise ValueError(f"Unknown manipulation physics {physics!r}; expected one of {BACKENDS}.")
    noise = noise_scales(float(action_noise), float(waypoint_noise))
    cfg = ControllerConfig()
    params, _ = manipulation.make_params(task)
    length = manipulation.EPISODE_LENGTH
    n_episodes = -(-num_steps // length)
    root = jax.random.PRNGKey(seed)
    parts = []
    for first in range(0, n_episodes, chunk_size):
        # Always a full batch (one compile); the episodes past n_episodes are dropped.
        indices = jnp.arange(first, first + chunk_size, dtype=jnp.int32)
        rec = run_episodes(params, cfg, noise, root, indices, length)
        count = min(chunk_size, n_episodes - first)
        parts.append(jax.tree.map(lambda x, c=count: np.asarray(x[:c]), rec))
        if progress is not None:
            progress(min((first + count) * length, num_steps), num_steps)
    rec = Record(*(np.concatenate(xs) for xs in zip(*parts, strict=True)))  # [E, T, ...]
    episode_success = rec.success.any(axis=1)  # [E]
    final_success = rec.success[:, -1]  # [E]
    flat = Record(*(x.reshape(-1, *x.shape[2:])[:num_steps] for x in rec))  # [N, ...]
    timeouts = np.zeros((n_episodes, length), bool)
    timeouts[:, -1] = True
    timeouts = timeouts.reshape(-1)[:num_steps]
    timeouts[-1] = True  # The run ends: the last episode may be truncated.
    metadata = {
        "dataset": name,
        "env": task,
        "generator": f"rdm_jax.data.manipulation_data v{GENERATOR_VERSION}",
        "physics": "mjx",
        "policy": (
            "scripted waypoints (reach, descend, grasp, drive along the arc, release, "
            f"retreat) + N(0, {action_noise}^2) action noise, "
            f"N(0, {waypoint_noise}^2) m grasp-point offset per episode"
        ),
        "action_noise": float(action_noise),
        "waypoint_noise": float(waypoint_noise),
        "episode_length": length,
        "episodes": int(n_episodes),
        "success_rate": float(episode_success.mean()),
        "final_success_rate": float(final_success.mean()),
        "seed": int(seed),
        "steps": int(num_steps),
        **code_version(),
    }
    return TransitionData(
        observations=flat.obs,
        actions=flat.action,
        rewards=flat.reward,
        terminals=np.zeros((num_steps,), bool),
        timeouts=timeouts,
        next_observations=flat.next_obs,
        infos={"success": flat.success, "phase": flat.phase.astype(np.int32)},
        metadata=metadata,
    )


def data_options(name: str, options: dict) -> dict:
    """`options` of `generate_manipulation_dataset` with defaults filled in (cache keys).

    Raises:
      ValueError: an unknown option name or dataset.
    """
    task_name(name)
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise ValueError(f"{name}: unknown options {unknown}; expected some of {list(_OPTIONS)}.")
    return {
        **options,
        **{k: float(options.get(k, v)) for k, v in DEFAULT_NOISE.items()},
    }


def generate(name, num_steps, seed, physics, progress=None, **options) -> TransitionData:
    """`generate_manipulation_dataset` with the `generate.generate_dataset` signature."""
    return generate_manipulation_dataset(
        name, num_steps, seed, physics=physics, progress=progress, **options
    )
