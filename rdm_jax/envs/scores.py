"""D4RL normalized scores: 100 (R − R_random) / (R_expert − R_random).

Reference returns are D4RL's `ref_min_score` / `ref_max_score` (hopper and walker2d from
d4rl/infos.py; maze2d-*-v1 from d4rl/pointmaze/__init__.py). Multi2D has no D4RL entry and
uses the Maze2D references of its layout, as Diffuser does.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rdm_jax.envs import env_name_from_dataset


class RefScore(NamedTuple):
    """Undiscounted episode returns of D4RL's random (min) and expert (max) policies."""

    min: float
    max: float


REF_SCORES: dict[str, RefScore] = {
    "hopper": RefScore(-20.272305, 3234.3),
    "walker2d": RefScore(1.629008, 4592.3),
    "maze2d-umaze": RefScore(23.85, 161.86),
    "maze2d-medium": RefScore(13.13, 277.39),
    "maze2d-large": RefScore(6.7, 273.99),
}
for _maze in ("umaze", "medium", "large"):
    REF_SCORES[f"multi2d-{_maze}"] = REF_SCORES[f"maze2d-{_maze}"]


def ref_score(env_or_dataset_name: str) -> RefScore:
    """The (min, max) references for "hopper", "hopper-medium-expert", "maze2d-large-v1", ...

    Raises:
      ValueError: no reference for that name; the message lists the known ones.
    """
    name = env_name_from_dataset(env_or_dataset_name)
    if name not in REF_SCORES:
        raise ValueError(
            f"No D4RL reference score for {env_or_dataset_name!r}; expected one of "
            f"{sorted(REF_SCORES)} (optionally with a dataset suffix such as '-medium-expert')."
        )
    return REF_SCORES[name]


def normalized_score(env_or_dataset_name: str, returns):
    """100 (R − min) / (max − min), elementwise.

    Args:
      env_or_dataset_name: env or D4RL dataset name, see `ref_score`.
      returns: a float or an array of episode returns (numpy or JAX; any shape).

    Returns:
      A float for a Python/NumPy scalar, else an array of the input's shape (a JAX array
      stays a JAX array, float32).
    """
    ref = ref_score(env_or_dataset_name)
    scale = 100.0 / (ref.max - ref.min)
    if isinstance(returns, (int, float, np.number)):
        return float((returns - ref.min) * scale)
    if isinstance(returns, np.ndarray | list | tuple):
        return (np.asarray(returns, dtype=np.float64) - ref.min) * scale
    return (returns - ref.min) * scale  # JAX arrays (and tracers)
