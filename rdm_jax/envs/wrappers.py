"""brax wrappers: a NaN/inf action check, random actions and state interventions.

`FiniteActionCheck` raises on non-finite actions (the envs check only the action's shape).
The disturbances are pure (`reset` / `step`, keys carried in `state.info`). All act on one
unbatched env: wrap the single env first, then batch (brax `VmapWrapper`, `jax.vmap`).

Episode limits: brax's `EpisodeWrapper(env, episode_length, action_repeat=1)` already does
it (done = 1 once `info["steps"]` reaches the limit, `info["truncation"]` marks time-outs);
`with_episode_limit` applies it with the env's D4RL length. Our envs never terminate on their
own except locomotion's healthy checks.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper
from mujoco import mjx

# Salts for the wrappers' keys: `fold_in(reset_rng, salt)` keeps the inner env's reset (it
# gets `rng` unchanged) identical to the unwrapped env's.
_STOCHASTIC_SALT = 0x5A17
_INTERVENTION_SALT = 0x1A7E


def _raise_if_not_finite(action: np.ndarray, env_name: str) -> None:
    """Host side of `FiniteActionCheck`: ValueError naming the env and the action."""
    action = np.asarray(action)
    if not np.all(np.isfinite(action)):
        raise ValueError(
            f"{env_name}: action {np.array2string(action, precision=4)} contains NaN or inf; "
            "expected finite values in [-1, 1]."
        )


class FiniteActionCheck(Wrapper):
    """Raises `ValueError` when an action has a NaN or inf entry; otherwise a no-op.

    `step(state, action)` takes the inner env's unbatched state and action [action_size]
    and returns the inner env's next state unchanged (bit for bit: the action is passed
    on as given). The check runs before the inner step. Eagerly it raises directly; under
    `jit` it is a `jax.debug.callback` that raises on the host, surfacing as a
    `jax.errors.JaxRuntimeError` carrying the same message. Under `vmap` the callback runs
    once per batch element (each sees its own [action_size] action).

    Cost: one host callback per step under `jit` (a device-to-host sync on an
    accelerator), and JAX does not put executables with host callbacks in its persistent
    compilation cache. Use it for debugging and user-facing entry points, not fast
    rollouts; `rdm_jax.envs.make(..., check_finite_actions=True)` applies it.

    Attributes:
      env_name: the inner env's `name` (or its class name), used in the message.
    """

    def __init__(self, env: Env):
        super().__init__(env)
        self.env_name = str(getattr(env, "name", type(env.unwrapped).__name__))

    def step(self, state: State, action: jax.Array) -> State:
        checked = jnp.asarray(action)
        if isinstance(checked, jax.core.Tracer):
            jax.debug.callback(_raise_if_not_finite, checked, self.env_name)
        else:
            _raise_if_not_finite(np.asarray(checked), self.env_name)
        return self.env.step(state, action)


class StochasticActionWrapper(Wrapper):
    """With probability ε per step, executes a uniform random action in [-1, 1]^A instead.

    state.info: "stochastic_key" (split every step), "random_action" float32 [] (1.0 when
    replaced), "executed_action" float32 [A] (what the inner env received).
    """

    def __init__(self, env: Env, epsilon: float = 0.03):
        epsilon = float(epsilon)
        if not (math.isfinite(epsilon) and 0.0 <= epsilon <= 1.0):
            raise ValueError(f"epsilon must be in [0, 1]; got {epsilon}.")
        super().__init__(env)
        self.epsilon = epsilon

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        info = {
            **state.info,
            "stochastic_key": jax.random.fold_in(rng, _STOCHASTIC_SALT),
            "random_action": jnp.zeros((), jnp.float32),
            "executed_action": jnp.zeros((self.action_size,), jnp.float32),
        }
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        key, k_coin, k_action = jax.random.split(state.info["stochastic_key"], 3)
        replace = jax.random.bernoulli(k_coin, self.epsilon)
        action = jnp.asarray(action, jnp.float32)
        random_action = jax.random.uniform(k_action, action.shape, minval=-1.0, maxval=1.0)
        executed = jnp.where(replace, random_action, action)
        state = self.env.step(state, executed)
        info = {
            **state.info,
            "stochastic_key": key,
            "random_action": replace.astype(jnp.float32),
            "executed_action": executed,
        }
        return state.replace(info=info)


class Intervention(NamedTuple):
    """One scheduled state change.

    Attributes:
      step: fires inside the `step`-th call to `env.step` after reset (>= 1), after the
        physics, so the observation that call returns (s_step) is the changed state.
      kind: "push" (qvel += payload [nv]), "shift" (qpos += payload [nq]) or "teleport"
        (qpos = payload[:nq]; qvel = payload[nq:] if given (length nq + nv), else 0).
      payload: floats, lengths as above.
    """

    step: int
    kind: str
    payload: tuple[float, ...]


class RandomIntervention(NamedTuple):
    """A state change that fires with probability `prob` at every step.

    Attributes:
      prob: per-step probability in [0, 1].
      kind: "push" (qvel += scale * N(0, I)) or "shift" (qpos += scale * N(0, I)).
      scale: standard deviation of the change.
    """

    prob: float
    kind: str
    scale: float


class _Table(NamedTuple):
    """Scheduled interventions as affine maps: q' = q * scale + bias (per entry)."""

    steps: jax.Array  # [K] int32
    qpos_scale: jax.Array  # [K, nq]
    qpos_bias: jax.Array  # [K, nq]
    qvel_scale: jax.Array  # [K, nv]
    qvel_bias: jax.Array  # [K, nv]


def _build_table(schedule: tuple[Intervention, ...], nq: int, nv: int) -> _Table:
    rows = {"steps": [], "qpos_scale": [], "qpos_bias": [], "qvel_scale": [], "qvel_bias": []}
    seen = set()
    for item in schedule:
        step, kind, payload = int(item.step), item.kind, tuple(float(p) for p in item.payload)
        if step < 1:
            raise ValueError(f"Intervention step must be >= 1; got {step}.")
        if step in seen:
            raise ValueError(f"Two interventions at step {step}; expected at most one per step.")
        seen.add(step)
        ones_q, zeros_q, ones_v, zeros_v = [1.0] * nq, [0.0] * nq, [1.0] * nv, [0.0] * nv
        if kind == "push" and len(payload) == nv:
            maps = (ones_q, zeros_q, ones_v, list(payload))
        elif kind == "shift" and len(payload) == nq:
            maps = (ones_q, list(payload), ones_v, zeros_v)
        elif kind == "teleport" and len(payload) in (nq, nq + nv):
            qvel = list(payload[nq:]) or zeros_v
            maps = (zeros_q, list(payload[:nq]), zeros_v, qvel)
        else:
            raise ValueError(
                f"Bad intervention {item}; expected kind 'push' (payload length nv={nv}), "
                f"'shift' (nq={nq}) or 'teleport' (nq={nq} or nq+nv={nq + nv})."
            )
        rows["steps"].append(step)
        for name, value in zip(list(rows)[1:], maps, strict=True):
            rows[name].append(value)
    k = len(schedule)
    return _Table(
        steps=jnp.asarray(rows["steps"], jnp.int32).reshape(k),
        qpos_scale=jnp.asarray(rows["qpos_scale"], jnp.float32).reshape(k, nq),
        qpos_bias=jnp.asarray(rows["qpos_bias"], jnp.float32).reshape(k, nq),
        qvel_scale=jnp.asarray(rows["qvel_scale"], jnp.float32).reshape(k, nv),
        qvel_bias=jnp.asarray(rows["qvel_bias"], jnp.float32).reshape(k, nv),
    )


class InterventionWrapper(Wrapper):
    """Pushes / shifts / teleports the physics state at scheduled steps or at random.

    After the inner step, the change is written into `pipeline_state` (an mjx.Data) and the
    observation is recomputed with `env.observation(data)`. Reward and done of that step are
    the inner env's (computed before the change). With `forward=False` (default) derived
    fields of the data (xpos, contacts, ...) are not recomputed: the next physics step starts
    with a forward pass anyway, and observations built from qpos/qvel do not need it. Pass
    `forward=True` when the observation reads derived fields (costs one `mjx.forward` in the
    steps that intervene; both branches run under vmap).

    state.info: "intervention_t" int32 [] (steps since reset), "intervened" float32 [] (1.0
    in the step that changed the state), "intervention_key".
    """

    def __init__(
        self,
        env: Env,
        schedule: tuple[Intervention, ...] = (),
        random: RandomIntervention | None = None,
        forward: bool = False,
    ):
        super().__init__(env)
        nq, nv = int(env.sys.nq), int(env.sys.nv)
        self.schedule = tuple(Intervention(*item) for item in schedule)
        self._table = _build_table(self.schedule, nq, nv)
        if random is not None:
            random = RandomIntervention(*random)
            if not (math.isfinite(random.prob) and 0.0 <= random.prob <= 1.0):
                raise ValueError(f"RandomIntervention.prob must be in [0, 1]; got {random.prob}.")
            if random.kind not in ("push", "shift"):
                raise ValueError(
                    f"RandomIntervention.kind must be 'push' or 'shift'; got {random}."
                )
        self.random = random
        self.forward = forward

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        info = {
            **state.info,
            "intervention_t": jnp.zeros((), jnp.int32),
            "intervened": jnp.zeros((), jnp.float32),
            "intervention_key": jax.random.fold_in(rng, _INTERVENTION_SALT),
        }
        return state.replace(info=info)

    def _scheduled(self, t: jax.Array, qpos: jax.Array, qvel: jax.Array):
        tab = self._table
        if tab.steps.shape[0] == 0:
            return qpos, qvel, jnp.zeros((), bool)
        hit = tab.steps == t  # [K], at most one True
        k = jnp.argmax(hit)
        fired = jnp.any(hit)
        new_qpos = jnp.where(fired, qpos * tab.qpos_scale[k] + tab.qpos_bias[k], qpos)
        new_qvel = jnp.where(fired, qvel * tab.qvel_scale[k] + tab.qvel_bias[k], qvel)
        return new_qpos, new_qvel, fired

    def _random(self, key: jax.Array, qpos: jax.Array, qvel: jax.Array):
        if self.random is None:
            return qpos, qvel, jnp.zeros((), bool)
        k_coin, k_noise = jax.random.split(key)
        fired = jax.random.bernoulli(k_coin, self.random.prob)
        if self.random.kind == "push":
            delta = self.random.scale * jax.random.normal(k_noise, qvel.shape, qvel.dtype)
            return qpos, jnp.where(fired, qvel + delta, qvel), fired
        delta = self.random.scale * jax.random.normal(k_noise, qpos.shape, qpos.dtype)
        return jnp.where(fired, qpos + delta, qpos), qvel, fired

    def step(self, state: State, action: jax.Array) -> State:
        key, k_random = jax.random.split(state.info["intervention_key"])
        t = state.info["intervention_t"] + 1
        state = self.env.step(state, action)
        data: mjx.Data = state.pipeline_state
        qpos, qvel, fired_s = self._scheduled(t, data.qpos, data.qvel)
        qpos, qvel, fired_r = self._random(k_random, qpos, qvel)
        fired = fired_s | fired_r
        data = data.replace(qpos=qpos.astype(data.qpos.dtype), qvel=qvel.astype(data.qvel.dtype))
        if self.forward:
            sys = self.env.sys
            data = jax.lax.cond(fired, lambda d: mjx.forward(sys, d), lambda d: d, data)
        new_obs = self.env.observation(data)
        obs = jax.tree.map(lambda a, b: jnp.where(fired, a, b), new_obs, state.obs)
        info = {
            **state.info,
            "intervention_t": t,
            "intervened": fired.astype(jnp.float32),
            "intervention_key": key,
        }
        return state.replace(pipeline_state=data, obs=obs, info=info)


def with_episode_limit(env: Env, episode_length: int | None = None) -> EpisodeWrapper:
    """brax's `EpisodeWrapper` (action_repeat 1) with `env.episode_length` as the default.

    Raises:
      ValueError: no length given and the env has no `episode_length`.
    """
    length = episode_length if episode_length is not None else getattr(env, "episode_length", None)
    if length is None or int(length) < 1:
        raise ValueError(f"episode_length must be a positive int; got {length!r}.")
    return EpisodeWrapper(env, int(length), action_repeat=1)
