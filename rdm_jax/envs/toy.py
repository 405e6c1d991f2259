"""A tiny, physics-free point environment for fast tests and examples.

s_{t+1} = s_t + dt · clip(a, −1, 1); obs = s. It follows the env contract of
`rdm_jax.envs` (brax `Env`, `sys` with nq/nv, `observation(data)`, `pipeline_state` with
`qpos`/`qvel`) so wrappers and planners run on it unchanged, in milliseconds.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

from rdm_jax.envs.validation import check_action


@struct.dataclass
class PointData:
    """Physics state of the point: qpos [dim] position, qvel [dim] last velocity."""

    qpos: jax.Array
    qvel: jax.Array


class PointEnv(Env):
    """A point in R^dim moving by its action; reward −‖s − goal‖; done outside |s|∞ > bound.

    Args:
      dim: state and action dimension.
      dt: step size.
      start: initial position [dim] (default zeros); `reset_noise` adds U(−n, n).
      goal: goal position [dim] (default zeros), also in `state.info["goal"]`.
      bound: the episode ends once any |s_i| exceeds it.
    """

    def __init__(self, dim=2, dt=1.0, start=None, goal=None, reset_noise=0.0, bound=10.0):
        self.name = "point"
        self._dim = int(dim)
        self.dt = float(dt)
        self.start = jnp.zeros(dim) if start is None else jnp.asarray(start, jnp.float32)
        self.goal = jnp.zeros(dim) if goal is None else jnp.asarray(goal, jnp.float32)
        self.reset_noise = float(reset_noise)
        self.bound = float(bound)
        self.sys = types.SimpleNamespace(nq=self._dim, nv=self._dim)
        self.mj_model = None

    @property
    def observation_size(self) -> int:
        return self._dim

    @property
    def action_size(self) -> int:
        return self._dim

    @property
    def backend(self) -> str:
        return "toy"

    def observation(self, data: PointData) -> jax.Array:
        """[dim] observation = position."""
        return data.qpos

    def reset(self, rng: jax.Array) -> State:
        noise = jax.random.uniform(rng, (self._dim,), minval=-1.0, maxval=1.0)
        data = PointData(qpos=self.start + self.reset_noise * noise, qvel=jnp.zeros(self._dim))
        zero = jnp.zeros((), jnp.float32)
        return State(data, self.observation(data), zero, zero, {}, {"goal": self.goal})

    def step(self, state: State, action: jax.Array) -> State:
        a = jnp.clip(check_action(action, self._dim, self.name), -1.0, 1.0)
        data = state.pipeline_state
        data = PointData(qpos=data.qpos + self.dt * a, qvel=a)
        reward = -jnp.linalg.norm(data.qpos - self.goal)
        done = (jnp.max(jnp.abs(data.qpos)) > self.bound).astype(jnp.float32)
        return state.replace(
            pipeline_state=data, obs=self.observation(data), reward=reward, done=done
        )
