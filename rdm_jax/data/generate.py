"""Offline dataset generation: the one entry point over Maze2D, locomotion and manipulation.

`generate_dataset(name, ...)` dispatches on the D4RL-style name ("maze2d-umaze",
"hopper-medium-expert", "open-box-demos", ...) to `maze_data.generate_maze_dataset`,
`locomotion_data.generate_locomotion_dataset` or
`manipulation_data.generate_manipulation_dataset`. `code_version()` is the provenance every
generated file stores in its `metadata` group. The generator modules are imported lazily
(they import this module for `code_version`).
"""

from __future__ import annotations

import functools
import os
import subprocess
from collections.abc import Callable
from typing import Any

import rdm_jax

ProgressFn = Callable[[int, int], None]  # progress(steps done, total steps)

LOCOMOTION_KINDS = ("medium", "medium-replay", "expert", "medium-expert")
LOCOMOTION_DATASETS = tuple(f"{e}-{k}" for e in ("hopper", "walker2d") for k in LOCOMOTION_KINDS)
_MAZE_DATASETS = ("maze2d-umaze", "maze2d-medium", "maze2d-large")
_MANIPULATION_DATASETS = ("open-box-demos", "close-box-demos", "close-fridge-demos")
DATASET_NAMES = _MAZE_DATASETS + LOCOMOTION_DATASETS + _MANIPULATION_DATASETS
# D4RL's sizes: maze2d 1M / 2M / 4M; locomotion v2 medium and expert 1M each,
# medium-expert their concatenation, medium-replay hopper 402k / walker2d 302k.
DEFAULT_STEPS = {
    "maze2d-umaze": 1_000_000,
    "maze2d-medium": 2_000_000,
    "maze2d-large": 4_000_000,
    **{f"{e}-medium": 1_000_000 for e in ("hopper", "walker2d")},
    **{f"{e}-expert": 1_000_000 for e in ("hopper", "walker2d")},
    **{f"{e}-medium-expert": 2_000_000 for e in ("hopper", "walker2d")},
    "hopper-medium-replay": 402_000,
    "walker2d-medium-replay": 302_000,
    # Scripted manipulation demonstrations: 300 episodes of 200 steps.
    **{name: 60_000 for name in _MANIPULATION_DATASETS},
}


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, str | int]:
    """Provenance of the running code: package version, git commit and dirty flag.

    Returns:
      {"rdm_jax_version": "0.1.0", "git_commit": 40 hex digits or "unknown",
       "git_dirty": 1 if the package directory has uncommitted changes, 0 if clean,
       -1 if unknown}.
    """
    root = os.path.dirname(os.path.dirname(os.path.abspath(rdm_jax.__file__)))
    commit, dirty = "unknown", -1

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", root, *args], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = int(bool(git("status", "--porcelain", "--", "rdm_jax")))
    except (OSError, subprocess.SubprocessError):
        pass
    return {"rdm_jax_version": rdm_jax.__version__, "git_commit": commit, "git_dirty": dirty}


def check_dataset_name(name: str) -> str:
    """Returns `name` if it is a dataset this package can generate.

    Raises:
      ValueError: unknown name; the message lists `DATASET_NAMES`.
    """
    if name not in DATASET_NAMES:
        raise ValueError(f"Unknown dataset {name!r}; expected one of {list(DATASET_NAMES)}.")
    return name


def _module(name: str):
    """The generator module of dataset `name` (imported lazily)."""
    check_dataset_name(name)
    if name in _MAZE_DATASETS:
        from rdm_jax.data import maze_data

        return maze_data
    if name in _MANIPULATION_DATASETS:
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
