"""Dataset names, their D4RL sizes, and the provenance stored in every generated file.

The leaf of `rdm_jax.data`'s generators: `generate` (the dispatch) and each generator
module (`maze_data`, `locomotion_data`, `manipulation_data`) import it, and it imports none
of them, so the package has no import cycle.
"""

from __future__ import annotations

import functools
import os
import subprocess
from collections.abc import Callable

import rdm_jax

ProgressFn = Callable[[int, int], None]  # progress(steps done, total steps)

LOCOMOTION_KINDS = ("medium", "medium-replay", "expert", "medium-expert")
LOCOMOTION_DATASETS = tuple(f"{e}-{k}" for e in ("hopper", "walker2d") for k in LOCOMOTION_KINDS)
MAZE_DATASETS = ("maze2d-umaze", "maze2d-medium", "maze2d-large")
MANIPULATION_DATASETS = ("open-box-demos", "close-box-demos", "close-fridge-demos")
DATASET_NAMES = MAZE_DATASETS + LOCOMOTION_DATASETS + MANIPULATION_DATASETS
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
    **{name: 60_000 for name in MANIPULATION_DATASETS},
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
