"""Offline dataset generation: the one entry point over Maze2D, locomotion and manipulation.

`generate_dataset(name, ...)` dispatches on the D4RL-style name ("maze2d-umaze",
"hopper-medium-expert", "open-box-demos", ...) to `maze_data.generate_maze_dataset`,
`locomotion_data.generate_locomotion_dataset` or
`manipulation_data.generate_manipulation_dataset`, imported lazily (a maze user never
imports brax). The names, sizes and `code_version()` (the provenance every generated file
stores in its `metadata` group) live in `names`, re-exported here; the generator modules
import `names`, not this module, so there is no import cycle."""

from __future__ import annotations

from typing import Any

from rdm_jax.data.names import (  # noqa: F401  (re-exported: generate.DATASET_NAMES, ...)
    DATASET_NAMES,
    DEFAULT_STEPS,
    LOCOMOTION_DATASETS,
    LOCOMOTION_KINDS,
    MANIPULATION_DATASETS,
    MAZE_DATASETS,
    ProgressFn,
    check_dataset_name,
    code_version,
)


def _module(name: str):
    """The generator module of dataset `name` (imported lazily)."""
    check_dataset_name(name)
    if name in MAZE_DATASETS:
        from rdm_jax.data import maze_data

        return maze_data
    if name in MANIPULATION_DATASETS:
        from rdm_jax.data import manipulation_data

        return manipulation_data
    from rdm_jax.data import locomotion_data

    return locomotion_data


def generator_version(name: str) -> int:
    """The GENERATOR_VERSION of the module that generates `name` (part of cache keys)."""
    return _module(name).GENERATOR_VERSION


def default_physics(name: str) -> str:
    """The physics/backend used when none is given: "mjx" for Maze2D and manipulation,
    "native" for locomotion."""
    return _module(name).DEFAULT_PHYSICS


def data_options(name: str, options: dict[str, Any]) -> dict[str, Any]:
    """`options` with the generator's defaults filled in (what determines the data).

    Raises:
      ValueError: an option the generator of `name` does not take.
    """
    return _module(name).data_options(name, options)


def generate_dataset(
    name: str,
    num_steps: int | None = None,
    seed: int = 0,
    physics: str | None = None,
    progress: ProgressFn | None = None,
    **options: Any,
):
    """Generates dataset `name` in memory (no caching; see `rdm_jax.data.cache`).

    Args:
      name: one of `DATASET_NAMES`.
      num_steps: transitions (default `DEFAULT_STEPS[name]`).
      seed: root seed.
      physics: maze: "mjx" | "native" (the backend; default "mjx"); locomotion: "native"
        (the only one; native MuJoCo with the gym XML options); manipulation: "mjx".
      progress: progress(steps done, total), called between chunks.
      **options: generator-specific keyword arguments (maze: action_noise, chunk_size,
        max_segment_steps; locomotion: policy_dir, num_envs; manipulation: action_noise,
        waypoint_noise, chunk_size).

    Returns:
      A `TransitionData` whose metadata records env, physics, policy, seed, steps, versions.
    """
    module = _module(name)
    num_steps = DEFAULT_STEPS[name] if num_steps is None else int(num_steps)
    physics = default_physics(name) if physics is None else physics
    return module.generate(name, num_steps, seed, physics, progress=progress, **options)
