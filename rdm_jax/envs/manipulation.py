"""Manipulation on MJX: open a box, close a box, close a fridge (RLBench stand-ins).

Models (`assets/manipulation/`, primitive geoms only): a table, a hinged object and a
parallel gripper. `box.xml` (open-box, close-box) has a lid hinged along x at the back top
edge of a box, with a horizontal bar handle 6 cm in front of the lid; `fridge.xml`
(close-fridge) has a door hinged along z at the front left edge of a cabinet, with a
vertical bar handle 6 cm in front of the door. The gripper (`gripper.xml`) is a free
floating body on three world-axis slide joints plus two finger slides (opening along y),
all position-actuated. The finger and palm capsules cross the bar at right angles
(vertical fingers for the lid's horizontal bar; fingers pointing along +x, a fork, for the
fridge's vertical bar), so the squeeze never pushes the bar out. Only they collide: fingers
with the handle and the lid / door panel, the palm with the handle (five contact pairs,
all capsule-capsule or capsule-box). No gravity (the hinged part stays where it is left,
slowed by hinge damping), Euler with 10 ms steps, `FRAME_SKIP` = 4 physics steps per env
step (40 ms), Newton with 6 solver iterations, contact solimp 0.95-0.99 (stiffer than
MuJoCo's default; with the default, MJX let the squeezed handle creep out of the grasp).

qpos / qvel: [hinge angle, gripper x, y, z, left finger, right finger] (nq = nv = 6). The
hinge angle is 0 when closed and grows as the object opens; joint range [0, 2] rad.

Observation, float32 [OBS_SIZE = 12]:
  [0:3]  gripper grip point xyz (m, world; the point between the fingers)
  [3]    gripper opening: distance between the two finger axes (m; 0.07 open, 0 shut)
  [4:7]  handle centre xyz (m, world; from the hinge angle, exact)
  [7]    hinge angle (rad)
  [8]    hinge angular velocity (rad/s)
  [9:12] gripper velocity xyz (m/s)

Action, [ACTION_SIZE = 4] clipped to [-1, 1]: a[0:3] moves the gripper's position target to
grip point + ACTION_SCALE · a[0:3] (1.5 cm per step at |a| = 1; the target is clipped to
the workspace), a[3] is the gripper command: each finger's target distance from the grip
point is MAX_FINGER · (1 - a[3]) / 2, so -1 opens fully and +1 closes (squeezing whatever
is between the fingers).

Reward: progress of the hinge angle toward the goal, r = (d(θ) - d(θ')) / arc with
d(θ) = max(direction · (goal - θ), 0) and arc = |goal - centre of the reset range|, so an
episode's return is about 1 when it reaches the goal from a typical start.
`metrics["success"]` is 1.0 while direction · (θ - goal) >= 0 (see `SPECS`: open-box
θ >= 1.3 rad, close-box θ <= 0.15 rad, close-fridge θ <= 0.15 rad). Episodes never
terminate (done = 0); they last `EPISODE_LENGTH` = 200 steps (8 s) by the wrappers.

Reset (from the key): hinge angle ~ U(angle range), gripper grip point ~ start + U(±3 cm)
per axis, fingers open, velocities 0.

All three tasks share one compiled function: the per-task arrays live in a `TaskParams`
pytree that the pure `task_reset` / `task_step` take as an argument (the two models have
the same structure), as in `maze2d`. `ManipulationEnv.reset` / `step` (brax API) close
over it and add the action checks. As after any MuJoCo step, derived fields of
`pipeline_state` (xpos, contacts, ...) are those of the start of the last physics step;
at reset they are not computed.

Mid-episode disturbances (grasp pull, hinge nudge) are in `manipulation_disturbance`.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from rdm_jax.envs import maze2d
from rdm_jax.envs.validation import check_action

EPISODE_LENGTH = 200  # env steps per episode (8 s); enforced by wrappers, not here.
FRAME_SKIP = 4  # physics steps (10 ms each) per env step.
ACTION_SCALE = 0.015  # m of gripper-target displacement per step at |a| = 1.
MAX_FINGER = 0.035  # m, each finger's distance from the grip point when fully open.
OBS_SIZE = 12
ACTION_SIZE = 4
START_NOISE = 0.03  # m, half-width of the uniform noise on the gripper start (per axis).
ASSET_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "manipulation")

# qpos / qvel indices.
HINGE = 0
GRIPPER = slice(1, 4)
FINGERS = slice(4, 6)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static description of one task.

    Attributes:
      xml: file name in `ASSET_DIR`.
      angle_range: (low, high) of the uniform initial hinge angle (rad).
      goal: success threshold on the hinge angle (rad).
      direction: +1 to open (success θ >= goal), -1 to close (success θ <= goal).
      gripper_start: nominal initial grip point (m, world).
      approach: pre-grasp offset from the handle (m, world) from which the open fingers
        can move straight onto the bar: from above for the lid's horizontal bar, from -x
        (in front of the open door) for the fridge's vertical bar. Used by scripted
        controllers (`rdm_jax.data.manipulation_data`), not by the physics.
    """

    xml: str
    angle_range: tuple[float, float]
    goal: float
    direction: int
    gripper_start: tuple[float, float, float]
    approach: tuple[float, float, float]


_ABOVE = (0.0, 0.0, 0.08)
SPECS = {
    "open-box": TaskSpec("box.xml", (0.0, 0.1), 1.3, 1, (0.0, -0.2, 0.3), _ABOVE),
    "close-box": TaskSpec("box.xml", (1.2, 1.45), 0.15, -1, (0.0, -0.2, 0.3), _ABOVE),
    "close-fridge": TaskSpec(
        "fridge.xml", (1.0, 1.3), 0.15, -1, (-0.3, -0.2, 0.25), (-0.08, 0.0, 0.0)
    ),
}
TASK_NAMES = tuple(SPECS)


@struct.dataclass
class TaskParams:
    """Per-task arrays, equal shapes for every task (a pytree; pass it to jitted code)."""

    sys: mjx.Model
    hinge_pos: jax.Array  # [3] world position of the hinge axis
    hinge_axis: jax.Array  # [3] unit axis; positive angles open
    handle_offset: jax.Array  # [3] handle centre - hinge_pos at angle 0 (world frame)
    angle_range: jax.Array  # [2] (low, high) of the initial angle
    goal: jax.Array  # [] success threshold (rad)
    direction: jax.Array  # [] +1.0 open / -1.0 close
    arc: jax.Array  # [] |goal - centre of angle_range| (rad), the reward's scale
    gripper_start: jax.Array  # [3]
    approach: jax.Array  # [3] pre-grasp offset from the handle (`TaskSpec.approach`)
    ctrl_low: jax.Array  # [5] actuator control range (workspace of the grip point)
    ctrl_high: jax.Array  # [5]


def load_mj_model(name: str) -> mujoco.MjModel:
    """The native MuJoCo model of task `name`.

    Raises:
      ValueError: unknown `name`; the message lists `TASK_NAMES`.
    """
    if name not in SPECS:
        raise ValueError(f"Unknown manipulation env {name!r}; expected one of {list(SPECS)}.")
    return mujoco.MjModel.from_xml_path(os.path.join(ASSET_DIR, SPECS[name].xml))


def make_params(name: str) -> tuple[TaskParams, mujoco.MjModel]:
    """Builds the MuJoCo model of task `name` and its `TaskParams`.

    The hinge and handle geometry are read off the model (object body frame = world
    orientation), so the XML is the one source of those numbers. The two scenes have the
    same structure and names; with `maze2d.shareable_model` blanking the remaining static
    differences, all tasks share one compile of `task_step`.
    """
    mj_model = load_mj_model(name)
    spec = SPECS[name]
    hinge = mj_model.joint("hinge")
    body = mj_model.body(int(hinge.bodyid[0]))
    if not np.allclose(body.quat, [1, 0, 0, 0]):
        raise ValueError(f"{name}: the hinged body must not be rotated; got quat {body.quat}.")
    hinge_pos = body.pos + hinge.pos
    handle_offset = body.pos + mj_model.geom("handle").pos - hinge_pos
    lo, hi = spec.angle_range
    params = TaskParams(
        sys=maze2d.shareable_model(mjx.put_model(mj_model, impl="jax")),
        hinge_pos=jnp.asarray(hinge_pos, jnp.float32),
        hinge_axis=jnp.asarray(hinge.axis / np.linalg.norm(hinge.axis), jnp.float32),
        handle_offset=jnp.asarray(handle_offset, jnp.float32),
        angle_range=jnp.asarray(spec.angle_range, jnp.float32),
        goal=jnp.asarray(spec.goal, jnp.float32),
        direction=jnp.asarray(spec.direction, jnp.float32),
        arc=jnp.asarray(abs(spec.goal - (lo + hi) / 2), jnp.float32),
        gripper_start=jnp.asarray(spec.gripper_start, jnp.float32),
        approach=jnp.asarray(spec.approach, jnp.float32),
        ctrl_low=jnp.asarray(mj_model.actuator_ctrlrange[:, 0], jnp.float32),
        ctrl_high=jnp.asarray(mj_model.actuator_ctrlrange[:, 1], jnp.float32),
    )
    return params, mj_model


def handle_position(params: TaskParams, angle: jax.Array) -> jax.Array:
    """World position of the handle centre at hinge angle `angle` [] (Rodrigues). -> [3]."""
    u, v = params.hinge_axis, params.handle_offset
    c, s = jnp.cos(angle), jnp.sin(angle)
    return params.hinge_pos + v * c + jnp.cross(u, v) * s + u * jnp.dot(u, v) * (1.0 - c)


def task_observation(params: TaskParams, data: mjx.Data) -> jax.Array:
    """The observation (layout in the module docstring). Pure. -> [OBS_SIZE] float32."""
    qpos, qvel = data.qpos, data.qvel
    angle = qpos[HINGE]
    return jnp.concatenate(
        [
            qpos[GRIPPER],
            jnp.sum(qpos[FINGERS], keepdims=True),
            handle_position(params, angle),
            qpos[HINGE : HINGE + 1],
            qvel[HINGE : HINGE + 1],
            qvel[GRIPPER],
        ]
    ).astype(jnp.float32)


def _goal_distance(params: TaskParams, angle: jax.Array) -> jax.Array:
    """max(direction · (goal - angle), 0) / arc: remaining progress (0 at the goal). -> []."""
    return jnp.maximum(params.direction * (params.goal - angle), 0.0) / params.arc


def task_metrics(params: TaskParams, data: mjx.Data) -> dict[str, jax.Array]:
    """{"success": 1.0 past the goal else 0.0, "joint_angle": θ, "goal_distance": d(θ)}."""
    angle = data.qpos[HINGE]
    success = params.direction * (angle - params.goal) >= 0.0
    return {
        "success": success.astype(jnp.float32),
        "joint_angle": angle,
        "goal_distance": _goal_distance(params, angle),
    }


def task_reset_to(params: TaskParams, qpos: jax.Array, qvel: jax.Array) -> State:
    """A state at qpos [6], qvel [6] (order: hinge, gripper xyz, fingers); ctrl holds it."""
    data = mjx.make_data(params.sys)
    qpos = jnp.asarray(qpos, jnp.float32)
    ctrl = jnp.concatenate([qpos[GRIPPER], qpos[FINGERS]])
    data = data.replace(qpos=qpos, qvel=jnp.asarray(qvel, jnp.float32), ctrl=ctrl)
    zero = jnp.zeros((), jnp.float32)
    return State(
        pipeline_state=data,
        obs=task_observation(params, data),
        reward=zero,
        done=zero,
        metrics=task_metrics(params, data),
        info={},
    )


def initial_qpos(params: TaskParams, angle: jax.Array, gripper: jax.Array) -> jax.Array:
    """qpos [6] with hinge `angle` [], grip point `gripper` [3] and the fingers open."""
    fingers = jnp.full((2,), MAX_FINGER, jnp.float32)
    return jnp.concatenate([jnp.reshape(angle, (1,)), gripper, fingers]).astype(jnp.float32)


def task_reset(params: TaskParams, rng: jax.Array) -> State:
    """Random initial angle and gripper position (module docstring), zero velocities."""
    k_angle, k_gripper = jax.random.split(rng)
    lo, hi = params.angle_range[0], params.angle_range[1]
    angle = jax.random.uniform(k_angle, (), minval=lo, maxval=hi)
    noise = jax.random.uniform(k_gripper, (3,), minval=-START_NOISE, maxval=START_NOISE)
    qpos = initial_qpos(params, angle, params.gripper_start + noise)
    return task_reset_to(params, qpos, jnp.zeros_like(qpos))


def action_to_ctrl(params: TaskParams, data: mjx.Data, action: jax.Array) -> jax.Array:
    """Actuator targets [5] for `action` [4]: grip-point target and two finger targets."""
    action = jnp.clip(action, -1.0, 1.0)
    target = data.qpos[GRIPPER] + ACTION_SCALE * action[:3]
    finger = MAX_FINGER * (1.0 - action[3]) / 2.0
    ctrl = jnp.concatenate([target, jnp.stack([finger, finger])])
    return jnp.clip(ctrl, params.ctrl_low, params.ctrl_high)


def task_step(params: TaskParams, state: State, action: jax.Array) -> State:
    """One env step: new actuator targets, FRAME_SKIP physics steps, reward and metrics.

    Args:
      params: the task's `TaskParams`.
      state: unbatched State (batch with jax.vmap).
      action: [ACTION_SIZE], clipped to [-1, 1] (no shape check: see
        `ManipulationEnv.step`; NaN/inf: `wrappers.FiniteActionCheck`).

    Returns:
      The next State: obs [OBS_SIZE], reward [] = progress toward the goal, done [] = 0.
    """
    data = state.pipeline_state
    data = data.replace(ctrl=action_to_ctrl(params, data, action))
    data = jax.lax.fori_loop(0, FRAME_SKIP, lambda _, d: mjx.step(params.sys, d), data)
    metrics = task_metrics(params, data)
    reward = _goal_distance(params, state.pipeline_state.qpos[HINGE]) - metrics["goal_distance"]
    return state.replace(
        pipeline_state=data,
        obs=task_observation(params, data),
        reward=reward.astype(jnp.float32),
        metrics={**state.metrics, **metrics},
    )


class ManipulationEnv(Env):
    """A hinged-object task behind brax's `Env` API (pure `reset` / `step`, unbatched).

    obs [OBS_SIZE = 12] and action [ACTION_SIZE = 4] as in the module docstring; reward
    is the progress of the hinge angle toward the goal; done is always 0;
    state.metrics: "success", "joint_angle", "goal_distance" (all []).

    Attributes: name, spec (`TaskSpec`), params (`TaskParams`), sys (mjx.Model),
    mj_model (mujoco.MjModel), episode_length (`EPISODE_LENGTH`).
    """

    def __init__(self, name: str):
        self.name = name
        self.spec = SPECS[name]
        self.params, self.mj_model = make_params(name)
        self.episode_length = EPISODE_LENGTH

    @property
    def sys(self) -> mjx.Model:
        return self.params.sys

    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Seconds per env step (timestep × FRAME_SKIP = 0.04)."""
        return float(self.mj_model.opt.timestep) * FRAME_SKIP

    def observation(self, data: mjx.Data) -> jax.Array:
        """[OBS_SIZE]; see `task_observation`."""
        return task_observation(self.params, data)

    def handle_position(self, angle: jax.Array) -> jax.Array:
        """[3]; see `handle_position`."""
        return handle_position(self.params, angle)

    def reset(self, rng: jax.Array) -> State:
        """See `task_reset`."""
        return task_reset(self.params, rng)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array | None = None) -> State:
        """See `task_reset_to`; qvel defaults to zeros."""
        qvel = jnp.zeros_like(jnp.asarray(qpos)) if qvel is None else qvel
        return task_reset_to(self.params, qpos, qvel)

    def step(self, state: State, action: jax.Array) -> State:
        """See `task_step`.

        Raises:
          ValueError: wrong action shape (NaN/inf: `wrappers.FiniteActionCheck`).
        """
        action = check_action(action, ACTION_SIZE, self.name)
        return task_step(self.params, state, action)


def make_manipulation(name: str, **kwargs: Any) -> ManipulationEnv:
    """Builds "open-box", "close-box" or "close-fridge".

    Args:
      name: one of `TASK_NAMES`.
      **kwargs: must be empty; present so that an unknown option gets a clear error.

    Raises:
      ValueError: unknown name (the message lists the known ones) or keyword argument.
    """
    if name not in SPECS:
        raise ValueError(f"Unknown manipulation env {name!r}; expected one of {list(SPECS)}.")
    if kwargs:
        raise ValueError(
            f"{name}: unknown keyword arguments {sorted(kwargs)}; the manipulation envs take "
            "none (NaN/inf checks: envs.make(..., check_finite_actions=True))."
        )
    return ManipulationEnv(name)


def qpos_from_obs(obs) -> np.ndarray:
    """Reconstructs qpos [..., 6] from observations [..., OBS_SIZE] (for rendering logs).

    The hinge angle, grip point and opening are observed; the opening is split evenly
    between the two fingers (the actuators command them symmetrically).
    """
    obs = np.asarray(obs, np.float64)
    if obs.shape[-1] != OBS_SIZE:
        raise ValueError(f"obs has shape {obs.shape}; expected [..., {OBS_SIZE}].")
    half = obs[..., 3:4] / 2.0
    return np.concatenate([obs[..., 7:8], obs[..., 0:3], half, half], axis=-1)


def success_from_obs(name: str, obs) -> np.ndarray:
    """Success of task `name` read off logged observations.

    Args:
      name: one of `TASK_NAMES`.
      obs: [..., T, OBS_SIZE] observations (the hinge angle is channel 7).

    Returns:
      (final [...], ever [...]) float64 arrays: 1.0 where the last observation / any
      observation is past the goal (`TaskSpec.goal` in `TaskSpec.direction`), else 0.0.
    """
    if name not in SPECS:
        raise ValueError(f"Unknown manipulation env {name!r}; expected one of {list(SPECS)}.")
    obs = np.asarray(obs)
    if obs.ndim < 2 or obs.shape[-1] != OBS_SIZE:
        raise ValueError(f"obs has shape {obs.shape}; expected [..., T, {OBS_SIZE}].")
    spec = SPECS[name]
    past = spec.direction * (obs[..., 7] - spec.goal) >= 0.0
    return past[..., -1].astype(np.float64), past.any(axis=-1).astype(np.float64)
