"""Manipulation disturbances: the grasp pulled away and the hinge nudged mid-episode.

The paper's RLBench runs nudge the object and perturb the grasp. Here a `DisturbanceWrapper`
around a `manipulation.ManipulationEnv` fires the events of its `kind` (`DISTURBANCES`,
`disturbance_events`) at fixed env steps: the grasp pull at `GRASP_STEP`, the hinge nudge at
`NUDGE_STEP`; `disturb` is the pure state change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper
from mujoco import mjx

from rdm_jax.envs.manipulation import (
    FINGERS,
    GRIPPER,
    HINGE,
    MAX_FINGER,
    ManipulationEnv,
    TaskParams,
    task_metrics,
    task_observation,
)

GRASP_STEP = 40  # env step at which the grasp is pulled away (mid drive in the demos).
GRASP_PULL = 0.05  # m the grip point is moved back toward its start; the fingers open.
NUDGE_STEP = 100  # env step at which the hinge is nudged back (after a demo has finished).
NUDGE_ANGLE = 0.3  # rad the hinge is turned against the task's direction.
DISTURBANCES = ("none", "grasp", "nudge", "both")  # values of `DisturbanceWrapper(kind=...)`


def disturbance_events(kind: str) -> tuple[tuple[int, str], ...]:
    """The (env step, "grasp" | "nudge") events of disturbance `kind`, in step order.

    Raises:
      ValueError: `kind` is not one of `DISTURBANCES`.
    """
    if kind not in DISTURBANCES:
        raise ValueError(f"disturbance kind={kind!r}; expected one of {DISTURBANCES}.")
    events = ((GRASP_STEP, "grasp"), (NUDGE_STEP, "nudge"))
    return tuple(e for e in events if kind in (e[1], "both"))


def disturb(params: TaskParams, data: mjx.Data, grasp: jax.Array, nudge: jax.Array) -> mjx.Data:
    """Applies the grasp pull (where `grasp`) and the hinge nudge (where `nudge`). Pure.

    Grasp pull: the grip point moves `GRASP_PULL` toward `gripper_start` (up / back from a
    held handle; at most onto the start), the fingers open fully, gripper velocities are
    zeroed. Nudge: the hinge angle moves `NUDGE_ANGLE` against `direction` (clipped to the
    joint range [0, 2]) and its velocity is zeroed. Actuator targets need no change: every
    step sets them anew from the state.

    Args:
      grasp, nudge: [] bool.

    Returns:
      The changed data (derived fields are not recomputed; the observation reads qpos/qvel).
    """
    qpos, qvel = data.qpos, data.qvel
    away = params.gripper_start - qpos[GRIPPER]
    dist = jnp.linalg.norm(away)
    step = away * jnp.minimum(GRASP_PULL, dist) / jnp.maximum(dist, 1e-6)  # never past start
    pulled = qpos.at[GRIPPER].add(step).at[FINGERS].set(MAX_FINGER)
    qpos = jnp.where(grasp, pulled, qpos)
    qvel = jnp.where(grasp, qvel.at[GRIPPER].set(0.0), qvel)
    angle = jnp.clip(qpos[HINGE] - params.direction * NUDGE_ANGLE, 0.0, 2.0)
    qpos = jnp.where(nudge, qpos.at[HINGE].set(angle), qpos)
    qvel = jnp.where(nudge, qvel.at[HINGE].set(0.0), qvel)
    return data.replace(qpos=qpos, qvel=qvel)


class DisturbanceWrapper(Wrapper):
    """A `ManipulationEnv` whose grasp is pulled away and / or hinge nudged mid-episode.

    `kind` (one of `DISTURBANCES`; events from `disturbance_events`): "grasp" fires at env
    step `GRASP_STEP`, "nudge" at `NUDGE_STEP`, "both" both. A disturbance fires inside that
    `step` call after the physics, so the observation it returns is the disturbed state;
    reward and metrics are those of the undisturbed physics step (the next step's reward
    counts the nudge's lost progress). state.info: "disturb_t" int32 [] (env steps since
    reset), "disturbed" float32 [] (1.0 in a step that fired).
    """

    def __init__(self, env: ManipulationEnv, kind: str = "both"):
        steps = {name: step for step, name in disturbance_events(kind)}  # checks `kind`
        if not isinstance(env, ManipulationEnv):
            raise ValueError(
                f"DisturbanceWrapper wraps a ManipulationEnv directly; got {type(env).__name__}."
            )
        super().__init__(env)
        self.kind = kind
        self._grasp_step = steps.get("grasp", -1)  # -1: never
        self._nudge_step = steps.get("nudge", -1)

    def reset(self, rng: jax.Array) -> State:
        """The inner reset with the disturbance clock at 0."""
        state = self.env.reset(rng)
        info = {
            **state.info,
            "disturb_t": jnp.zeros((), jnp.int32),
            "disturbed": jnp.zeros((), jnp.float32),
        }
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """The inner step, then this step's disturbance (if any). Shapes as `ManipulationEnv`."""
        t = state.info["disturb_t"] + 1
        state = self.env.step(state, action)
        grasp, nudge = t == self._grasp_step, t == self._nudge_step
        params = self.env.params
        data = disturb(params, state.pipeline_state, grasp, nudge)
        info = {**state.info, "disturb_t": t, "disturbed": (grasp | nudge).astype(jnp.float32)}
        return state.replace(
            pipeline_state=data,
            obs=task_observation(params, data),
            metrics={**state.metrics, **task_metrics(params, data)},
            info=info,
        )
