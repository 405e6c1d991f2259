"""Dataset cards: a small JSON summary written beside every generated file.

`dataset_card(data, env_name)` counts transitions and episodes, summarises episode lengths
and returns, gives the D4RL normalized score of the episode returns where it is meaningful,
and the per-dimension range of observations and actions. `format_card` prints it;
`write_card` stores it as `<dataset file>.card.json` (atomically) with the file's name, size
and SHA-256 under "file".

`d4rl.check_against_card(path)` is what `load_d4rl` runs before HDF5 opens a file: the
card beside the file, else `results/datasets/<file stem>.card.json` of the repository
(`d4rl.find_card`), and, when that card records the file's size and SHA-256, a file of
another size or digest is refused (`DatasetMismatchError`, naming the file, the card and
both values). Cards written before "file" existed only describe the data: nothing to check.

Maze2D: D4RL's normalized score is defined on the return of a fixed-length evaluation
episode (300 / 600 / 800 steps from a random start to the fixed goal). Our Maze2D episodes
are goal segments of varying length, so the card reports their returns as they are and
leaves `normalized_score` as None with a note.
"""

from __future__ import annotations

import json
import os

import numpy as np

from rdm_jax import integrity, tasks
from rdm_jax.data.d4rl import CARD_SUFFIX
from rdm_jax.data.transitions import TransitionData, episode_bounds
from rdm_jax.envs import env_name_from_dataset
from rdm_jax.envs import scores as scores_lib

_MAZE_NOTE = (
    "Episodes here are goal-to-goal segments of varying length; D4RL's normalized score "
    "applies to fixed-length evaluation episodes (maze2d: 300/600/800 steps to the fixed "
    "goal), not to these segments, so it is not computed."
)


def _summary(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, np.float64)
    return {
        "mean": float(x.mean()),
        "std": float(x.std()),
        "min": float(x.min()),
        "max": float(x.max()),
    }


def episode_returns(data: TransitionData) -> tuple[np.ndarray, np.ndarray]:
    """Undiscounted return and length of every episode (split by terminals and timeouts).

    Returns:
      (returns [E] float64, lengths [E] int64).
    """
    bounds = episode_bounds(data.terminals, data.timeouts)  # [E, 2]
    returns = np.add.reduceat(data.rewards.astype(np.float64), bounds[:, 0])
    return returns, bounds[:, 1] - bounds[:, 0]


def dataset_card(data: TransitionData, env_name: str) -> dict:
    """Summary statistics of `data`.

    Args:
      data: the dataset.
      env_name: its env or dataset name ("maze2d-umaze", "hopper-medium", ...); selects the
        D4RL reference scores.

    Returns:
      A JSON-serialisable dict: dataset, transitions, episodes, terminals, timeouts,
      episode_length / episode_return ({mean, std, min, max}), normalized_score
      ({mean, std, min, max} of 100 (R - R_random) / (R_expert - R_random), or None for
      Maze2D, see normalized_score_note), obs_min / obs_max [obs_dim], act_min / act_max
      [act_dim], metadata.
    """
    returns, lengths = episode_returns(data)
    env = env_name_from_dataset(env_name)
    task = tasks.find(env)
    if task is not None and not task.d4rl_normalized:
        normalized, note = None, _MAZE_NOTE
    elif env not in scores_lib.REF_SCORES:
        normalized, note = None, f"No D4RL reference scores for {env!r}; not computed."
    else:
        normalized = _summary(scores_lib.normalized_score(env_name, returns))
        note = "Normalized score of each episode's undiscounted return (D4RL references)."
    return {
        "dataset": env_name,
        "transitions": data.num_transitions,
        "episodes": len(returns),
        "terminals": int(data.terminals.sum()),
        "timeouts": int(data.timeouts.sum()),
        "episode_length": _summary(lengths),
        "episode_return": _summary(returns),
        "normalized_score": normalized,
        "normalized_score_note": note,
        "obs_min": data.observations.min(axis=0).astype(float).tolist(),
        "obs_max": data.observations.max(axis=0).astype(float).tolist(),
        "act_min": data.actions.min(axis=0).astype(float).tolist(),
        "act_max": data.actions.max(axis=0).astype(float).tolist(),
        "metadata": dict(data.metadata),
    }


def _fmt_stats(s: dict[str, float] | None) -> str:
    if s is None:
        return "n/a"
    return f"{s['mean']:.2f} ± {s['std']:.2f} (min {s['min']:.2f}, max {s['max']:.2f})"


def _fmt_vec(v: list[float]) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"


def format_card(card: dict) -> str:
    """Human-readable multi-line text of a `dataset_card` dict."""
    lines = [
        f"dataset      {card['dataset']}",
        f"transitions  {card['transitions']}",
        f"episodes     {card['episodes']} (terminals {card['terminals']}, "
        f"timeouts {card['timeouts']})",
        f"ep. length   {_fmt_stats(card['episode_length'])}",
        f"ep. return   {_fmt_stats(card['episode_return'])}",
        f"norm. score  {_fmt_stats(card['normalized_score'])}",
        f"             {card['normalized_score_note']}",
        f"obs min      {_fmt_vec(card['obs_min'])}",
        f"obs max      {_fmt_vec(card['obs_max'])}",
        f"act min      {_fmt_vec(card['act_min'])}",
        f"act max      {_fmt_vec(card['act_max'])}",
    ]
    lines += [f"meta         {k} = {v}" for k, v in sorted(card["metadata"].items())]
    return "\n".join(lines)


def card_path(dataset_path: str | os.PathLike) -> str:
    """`<dataset_path>.card.json`."""
    return os.fspath(dataset_path) + CARD_SUFFIX


def file_fields(dataset_path: str | os.PathLike) -> dict:
    """{"name", "size", "sha256"} of a dataset file: what its card records under "file"."""
    path = os.fspath(dataset_path)
    return {
        "name": os.path.basename(path),
        "size": os.path.getsize(path),
        "sha256": integrity.sha256_file(path),
    }


def write_card(dataset_path: str | os.PathLike, card: dict) -> str:
    """Writes `card` + the file's `file_fields` as JSON beside `dataset_path`. -> its path.

    Written atomically, after the dataset file (whose size and SHA-256 it records).
    """
    path = card_path(dataset_path)
    card = {**card, "file": file_fields(dataset_path)}
    integrity.write_atomic(path, json.dumps(card, indent=1, sort_keys=True) + "\n")
    return path
