"""Gym-faithful MJX Hopper and Walker2d behind brax's `Env` interface.

Semantics follow gym's v3 envs (the ones D4RL used) as kept in gymnasium's Hopper-v4/v5 and
Walker2d-v4, with gymnasium's default arguments:

- model: the vendored `assets/hopper.xml` / `assets/walker2d.xml` (gymnasium 1.4.0), dt 0.002,
  frame skip 4, so one env step is 0.008 s;
- obs = qpos[1:] ⊕ clip(qvel, -10, 10)  (hopper 11, walker2d 17);
- reward = (x_after − x_before) / 0.008 + 1 − 1e−3 ‖a‖², where ‖a‖ is taken over the action
  as given (as gym does) while the physics sees the action clipped to the control range
  (MuJoCo clamps `ctrl` the same way). The healthy bonus 1 is paid on every step, the
  terminal one included (gym: `float(is_healthy or terminate_when_unhealthy)`);
- done = not healthy, evaluated after the step. Hopper: z > 0.7, −0.2 < angle < 0.2 and
  every entry of (qpos[2:] ⊕ qvel) — gym's `state_vector()[2:]`, velocities unclipped — in
  (−100, 100). Walker2d: 0.8 < z < 2 and −1 < angle < 1. z = qpos[1], angle = qpos[2];
- reset: qpos0 + U(±noise), qvel = U(±noise), noise 5e−3, then `mjx.forward`.

There is no time limit here: 1000-step episodes (`EPISODE_LENGTH`) are the wrappers' job
(brax's `EpisodeWrapper` or ours). `State.pipeline_state` is the `mjx.Data`.

Physics options (`PHYSICS`): "gym" is the XML as shipped (RK4, Newton solver, at most 100
iterations, 50 line-search iterations). "gym_lite" keeps RK4 and caps the solver at 8
iterations with 4 line-search iterations: MJX runs all line-search iterations of every solver
iteration under vmap, and in float32 the solver rarely meets the 1e-8 tolerance, so the caps
are where the batched speed comes from; Newton converges within 8 iterations on these robots,
so one env step agrees with "gym" to float32 noise (4 iterations do not suffice for
walker2d: 2e-3 one-step error). "fast" also switches to MuJoCo's Euler integrator (1 force
evaluation per step instead of RK4's 4): faster again, but a different discretisation
(one-step qpos error vs "gym" up to ~1e-2 hopper / ~4e-2 walker2d). Measured numbers:
benchmarks/bench_envs.py and BUILD_NOTES.md. `env.mj_model` always carries the same options
as `env.sys`, so native MuJoCo can replay any rollout.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx

from rdm_jax.enums import PHYSICS_ACTIVE
from rdm_jax.envs.validation import check_action

EPISODE_LENGTH = 1000  # Steps per episode in gym / D4RL; enforced by wrappers, not here.
FRAME_SKIP = 4  # MuJoCo steps per env step (gym's frame_skip).
ASSET_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")

_FORWARD_REWARD_WEIGHT = 1.0
_CTRL_COST_WEIGHT = 1e-3
_HEALTHY_REWARD = 1.0
_VEL_CLIP = 10.0


@dataclasses.dataclass(frozen=True)
class LocomotionSpec:
    """Static, per-robot gym constants.

    Attributes:
      xml: file name inside `ASSET_DIR`.
      observation_size: len(qpos) − 1 + len(qvel).
      healthy_z: open interval (low, high) for qpos[1].
      healthy_angle: open interval (low, high) for qpos[2].
      healthy_state: open interval for every entry of (qpos[2:] ⊕ qvel), or None for no check.
    """

    xml: str
    observation_size: int
    healthy_z: tuple[float, float]
    healthy_angle: tuple[float, float]
    healthy_state: tuple[float, float] | None


SPECS = {
    "hopper": LocomotionSpec("hopper.xml", 11, (0.7, float("inf")), (-0.2, 0.2), (-100.0, 100.0)),
    "walker2d": LocomotionSpec("walker2d.xml", 17, (0.8, 2.0), (-1.0, 1.0), None),
}


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """Overrides of the XML's `<option>`; None keeps the XML's value.

    Attributes:
      integrator: a `mujoco.mjtIntegrator` value.
      iterations: maximum constraint-solver iterations (early exit at `tolerance`).
      ls_iterations: line-search iterations per solver iteration (MJX runs all of them as a
        scan of conds, so they cost time even after convergence, and always under vmap).
    """

    integrator: int | None = None
    iterations: int | None = None
    ls_iterations: int | None = None


PHYSICS = {
    "gym": PhysicsOptions(),
    "gym_lite": PhysicsOptions(iterations=8, ls_iterations=4),
    "fast": PhysicsOptions(
        integrator=int(mujoco.mjtIntegrator.mjINT_EULER), iterations=8, ls_iterations=4
    ),
}


def load_mj_model(name: str, physics: str = "gym") -> mujoco.MjModel:
    """Loads the native MuJoCo model for `name` with the options of `physics` applied.

    Raises:
      ValueError: unknown `name` or `physics`; the message lists the choices.
    """
    if name not in SPECS:
        raise ValueError(f"Unknown locomotion env {name!r}; expected one of {sorted(SPECS)}.")
    if physics not in PHYSICS:
        raise ValueError(f"Unknown physics {physics!r}; expected one of {sorted(PHYSICS)}.")
    mj_model = mujoco.MjModel.from_xml_path(os.path.join(ASSET_DIR, SPECS[name].xml))
    options = PHYSICS[physics]
    if options.integrator is not None:
        mj_model.opt.integrator = options.integrator
    if options.iterations is not None:
        mj_model.opt.iterations = options.iterations
    if options.ls_iterations is not None:
        mj_model.opt.ls_iterations = options.ls_iterations
    return mj_model


def _in_open_interval(x: jax.Array, interval: tuple[float, float]) -> jax.Array:
    low, high = interval
    return jnp.logical_and(x > low, x < high)


class LocomotionEnv(Env):
    """MJX Hopper / Walker2d with gym's observation, reward and termination.

    Attributes:
      name: "hopper" or "walker2d".
      physics: a key of `PHYSICS`.
      spec: the robot's `LocomotionSpec`.
      mj_model: native `mujoco.MjModel` (same XML and options as `sys`).
      sys: the `mjx.Model` (impl "jax").
      dt: seconds per env step (timestep × FRAME_SKIP = 0.008).
    """

    def __init__(
        self,
        name: str,
        physics: str = "gym",
        reset_noise_scale: float = 5e-3,
    ):
        self.mj_model = load_mj_model(name, physics)
        self.name = name
        self.physics = physics
        self.spec = SPECS[name]
        self.sys = mjx.put_model(self.mj_model, impl="jax")
        self.dt = float(self.mj_model.opt.timestep) * FRAME_SKIP
        self.reset_noise_scale = float(reset_noise_scale)
        self._qpos0 = jnp.asarray(self.mj_model.qpos0, dtype=jnp.float32)  # [nq]
        ctrlrange = jnp.asarray(self.mj_model.actuator_ctrlrange, dtype=jnp.float32)  # [nu, 2]
        self._ctrl_low, self._ctrl_high = ctrlrange[:, 0], ctrlrange[:, 1]  # [nu] each
        expected = self.mj_model.nq - 1 + self.mj_model.nv
        if expected != self.spec.observation_size:
            raise ValueError(
                f"{name}: XML gives observation size {expected}; "
                f"expected {self.spec.observation_size}."
            )

    @property
    def observation_size(self) -> int:
        """11 (hopper) or 17 (walker2d)."""
        return self.spec.observation_size

    @property
    def action_size(self) -> int:
        """3 (hopper) or 6 (walker2d)."""
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        """Always "mjx" (MuJoCo XLA, impl "jax")."""
        return "mjx"

    def observation(self, data: mjx.Data) -> jax.Array:
        """Gym observation qpos[1:] ⊕ clip(qvel, ±10) of one (unbatched) `data`.

        Returns:
          [observation_size] float32.
        """
        qvel = jnp.clip(data.qvel, -_VEL_CLIP, _VEL_CLIP)
        return jnp.concatenate([data.qpos[1:], qvel])

    def is_healthy(self, data: mjx.Data) -> jax.Array:
        """Gym's healthy test on one `data`; a bool scalar (done = not healthy)."""
        spec = self.spec
        healthy = _in_open_interval(data.qpos[1], spec.healthy_z)
        healthy &= _in_open_interval(data.qpos[2], spec.healthy_angle)
        if spec.healthy_state is not None:
            state = jnp.concatenate([data.qpos[2:], data.qvel])  # gym's state_vector()[2:]
            healthy &= jnp.all(_in_open_interval(state, spec.healthy_state))
        return healthy

    def physics_step(
        self, data: mjx.Data, ctrl: jax.Array, active: jax.Array | None = None
    ) -> mjx.Data:
        """Applies `ctrl` [action_size] (already in range) for FRAME_SKIP MuJoCo steps.

        `active` ([] bool or None, `enums.PHYSICS_ACTIVE`) is ignored: MJX steps every row.
        """
        del active  # Unused: under vmap, skipping a row would not save work here.
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, FRAME_SKIP, lambda _, d: mjx.step(self.sys, d), data)

    def initial_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """The physics state at qpos [nq], qvel [nv] (`mjx.forward` applied); reset's hook."""
        return mjx.forward(self.sys, mjx.make_data(self.sys).replace(qpos=qpos, qvel=qvel))

    def reset(self, rng: jax.Array) -> State:
        """Gym reset: qpos0 + U(±noise), qvel = U(±noise), then forward kinematics.

        Args:
          rng: PRNG key.

        Returns:
          State with obs [observation_size], scalar reward/done 0, zero metrics.
        """
        key_qpos, key_qvel = jax.random.split(rng)
        noise = self.reset_noise_scale
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self._qpos0 + jax.random.uniform(key_qpos, (nq,), minval=-noise, maxval=noise)
        qvel = jax.random.uniform(key_qvel, (nv,), minval=-noise, maxval=noise)
        data = self.initial_data(qpos, qvel)
        zero = jnp.zeros((), dtype=jnp.float32)
        metrics = {
            "x_position": data.qpos[0],
            "x_velocity": zero,
            "reward_forward": zero,
            "reward_ctrl": zero,
            "reward_healthy": zero,
        }
        return State(data, self.observation(data), zero, zero, metrics, {})

    def step(self, state: State, action: jax.Array) -> State:
        """One env step (FRAME_SKIP physics steps) with gym's reward and termination.

        Args:
          state: the current State (unbatched; batch with jax.vmap / VmapWrapper).
          action: [action_size]; clipped to the control range for the physics.

        Returns:
          The next State; `done` is 1.0 when the new physics state is unhealthy.

        Raises:
          ValueError: wrong action shape (NaN/inf: `wrappers.FiniteActionCheck`).
        """
        action = check_action(action, self.action_size, self.name)
        data_before = state.pipeline_state
        ctrl = jnp.clip(action, self._ctrl_low, self._ctrl_high)
        data = self.physics_step(data_before, ctrl, state.info.get(PHYSICS_ACTIVE))
        x_velocity = (data.qpos[0] - data_before.qpos[0]) / self.dt
        reward_forward = _FORWARD_REWARD_WEIGHT * x_velocity
        reward_ctrl = -_CTRL_COST_WEIGHT * jnp.sum(jnp.square(action))
        reward_healthy = jnp.asarray(_HEALTHY_REWARD, dtype=jnp.float32)
        reward = reward_forward + reward_healthy + reward_ctrl
        done = 1.0 - self.is_healthy(data).astype(jnp.float32)
        metrics = {
            "x_position": data.qpos[0],
            "x_velocity": x_velocity,
            "reward_forward": reward_forward,
            "reward_ctrl": reward_ctrl,
            "reward_healthy": reward_healthy,
        }
        return state.replace(
            pipeline_state=data,
            obs=self.observation(data),
            reward=reward,
            done=done,
            metrics={**state.metrics, **metrics},
        )


def make_locomotion(
    name: str,
    physics: str = "gym",
    reset_noise_scale: float = 5e-3,
    **kwargs: Any,
) -> LocomotionEnv:
    """Builds a gym-faithful MJX locomotion env.

    Args:
      name: "hopper" or "walker2d".
      physics: "gym" (XML as shipped: RK4, default solver), "gym_lite" (RK4, 8 solver and
        4 line-search iterations) or "fast" (Euler, 8 and 4).
      reset_noise_scale: half-width of the uniform reset noise on qpos and qvel.
      **kwargs: must be empty; present so that an unknown option gets a clear error.

    Returns:
      A `LocomotionEnv` (obs 11 / action 3 for hopper, obs 17 / action 6 for walker2d).

    Raises:
      ValueError: unknown name, physics or keyword argument.
    """
    if kwargs:
        raise ValueError(
            f"{name}: unknown keyword arguments {sorted(kwargs)}; expected physics, "
            "reset_noise_scale (NaN/inf checks: envs.make(..., check_finite_actions=True))."
        )
    return LocomotionEnv(name, physics, reset_noise_scale)
