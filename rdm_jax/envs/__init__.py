"""Environments: MJX Hopper / Walker2d, Maze2D and manipulation behind brax's `Env` API.

`make(name, **kwargs)` is the one entry point; it returns a `brax.envs.base.Env`.
"""

from __future__ import annotations

from typing import Any

from rdm_jax import tasks
from rdm_jax.enums import PHYSICS_ACTIVE as PHYSICS_ACTIVE  # the info key host physics reads
from rdm_jax.enums import PhysicsBackend
from rdm_jax.tasks import Domain

# The env names of each domain, from the task registry (`rdm_jax.tasks`).
LOCOMOTION_ENVS = tasks.names(Domain.LOCOMOTION)
MAZE_ENVS = tasks.names(Domain.MAZE)
MANIPULATION_ENVS = tasks.names(Domain.MANIPULATION)
ENV_NAMES = LOCOMOTION_ENVS + MAZE_ENVS + MANIPULATION_ENVS
# Physics engines behind `make` (the native ones: locomotion, CPU); `PhysicsBackend` values.
BACKENDS = tuple(b.value for b in PhysicsBackend)


def parse_backend(backend: str | PhysicsBackend) -> PhysicsBackend:
    """`backend` as a `PhysicsBackend`, or a ValueError naming it and the choices."""
    try:
        return PhysicsBackend(backend)
    except ValueError:
        raise ValueError(
            f"Unknown physics backend={backend!r}; expected one of {BACKENDS}."
        ) from None


def make(
    name: str,
    backend: str | PhysicsBackend = PhysicsBackend.MJX,
    *,
    check_finite_actions: bool = False,
    **kwargs: Any,
):
    """Builds an environment by name.

    Args:
      name: one of `ENV_NAMES` ("hopper", "walker2d", "open-box", ...). A dataset
        name such as "hopper-medium-expert" also works: the part before the first
        dataset suffix selects the env.
      backend: a `PhysicsBackend` or its value: "mjx" (default: MuJoCo MJX, runs on any JAX
        device) or, for hopper / walker2d, "native" (MuJoCo's C library through a host
        callback; CPU only, the cross-check of MJX's physics; see `envs.native`) or
        "native_batched" (the same, bit for bit, with a vmapped batch stepped in one
        `mujoco.batch` call) or "native_ffi" (the same, bit for bit, as an XLA FFI call
        into C++ built on first use: the fastest CPU choice; needs a C++17 compiler and
        num_threads 1; see `envs.native_ffi`).
      check_finite_actions: wrap the env in `wrappers.FiniteActionCheck`, whose `step`
        raises `ValueError` (under `jit`: a `JaxRuntimeError` with the same message) on an
        action with a NaN/inf entry. Off by default: it costs a host callback per step
        under `jit`. Without it the envs check only the action's shape.
      **kwargs: passed to the env constructor (e.g. `physics="gym"|"fast"` for locomotion).

    Returns:
      A `brax.envs.base.Env` with pure `reset(rng)` / `step(state, action)` (a
      `FiniteActionCheck` around it if `check_finite_actions`).

    Raises:
      ValueError: for an unknown name (the message lists the known ones) or backend.
    """
    base = env_name_from_dataset(name)
    backend = parse_backend(backend)
    if backend.is_native and base not in LOCOMOTION_ENVS:
        raise ValueError(
            f"backend={backend.value!r} exists for {list(LOCOMOTION_ENVS)}, not {name!r}; "
            "use 'mjx'."
        )
    if base in LOCOMOTION_ENVS:
        if backend == PhysicsBackend.NATIVE_FFI:
            from rdm_jax.envs import native_ffi

            env = native_ffi.make_ffi_locomotion(base, **kwargs)
        elif backend.is_native:
            from rdm_jax.envs import native

            batched = backend == PhysicsBackend.NATIVE_BATCHED
            env = native.make_native_locomotion(base, batched=batched, **kwargs)
        else:
            from rdm_jax.envs import locomotion

            env = locomotion.make_locomotion(base, **kwargs)
    elif base in MAZE_ENVS:
        from rdm_jax.envs import maze2d

        env = maze2d.make_maze(base, **kwargs)
    elif base in MANIPULATION_ENVS:
        from rdm_jax.envs import manipulation

        env = manipulation.make_manipulation(base, **kwargs)
    else:
        raise ValueError(f"Unknown environment {name!r}; expected one of {list(ENV_NAMES)}.")
    if check_finite_actions:
        from rdm_jax.envs import wrappers

        env = wrappers.FiniteActionCheck(env)
    return env


def env_name_from_dataset(name: str) -> str:
    """Maps a dataset name ("hopper-medium-expert", "maze2d-umaze-v1") to its env name.

    Names that are already env names are returned unchanged; unknown names are returned
    unchanged too (the caller decides whether that is an error). `tasks.env_name`.
    """
    return tasks.env_name(name)
