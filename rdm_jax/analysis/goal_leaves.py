"""How maze episodes arrive at the goal and whether they leave it again, per setting.

From per-step rewards and observations (`rollout.EpisodeLog`): the fraction of episodes that
reach the goal (a reward > 0 at some step), the first arrival step (mean, median), the speed
|qvel| at arrival, the episodes that leave the goal after arriving (a rewarded step followed
by an unrewarded one), the number of leaves, the steps off the goal per leave and the median
steps from first arrival to a leave. The Maze2D reward is 1 inside the goal radius, so a
leave costs return one step at a time.
"""

from __future__ import annotations

import os

import numpy as np

from rdm_jax import results_io


def goal_stats(reward: np.ndarray, obs: np.ndarray) -> dict[str, float | int | None]:
    """Arrival and leave statistics of a batch of maze episodes.

    Args:
      reward: [E, T] per-step rewards (> 0 at the goal).
      obs: [E, T, 4] observations (x, y, vx, vy).

    Returns:
      Dict of episodes, reached (fraction), first_arrival_mean / _median (steps, over the
      episodes that arrive), arrival_speed_mean, episodes_leaving, leaves, steps_off_per_leave
      and leave_after_arrival_median (None where no episode arrives or leaves).
    """
    reward = np.asarray(reward) > 0
    if reward.ndim != 2 or obs.shape[:2] != reward.shape:
        raise ValueError(
            f"reward {reward.shape} and obs {obs.shape}; expected [E, T] and [E, T, 4]."
        )
    n, t_max = reward.shape
    first = np.where(reward.any(1), reward.argmax(1), t_max)
    arrived = first < t_max
    speed = np.linalg.norm(obs[..., 2:4], axis=-1)
    leaves, off, since = np.zeros(n, int), [], []
    for e in np.flatnonzero(arrived):
        r = reward[e]
        for t in np.flatnonzero(r[:-1] & ~r[1:]) + 1:  # rewarded at t - 1, not at t
            back = np.flatnonzero(r[t:])
            off.append(int(back[0]) if back.size else t_max - t)
            since.append(int(t - first[e]))
            leaves[e] += 1

    def stat(values, fn):
        return float(fn(values)) if len(values) else None

    return {
        "episodes": n,
        "reached": float(arrived.mean()),
        "first_arrival_mean": stat(first[arrived], np.mean),
        "first_arrival_median": stat(first[arrived], np.median),
        "arrival_speed_mean": stat(speed[arrived, first[arrived]], np.mean),
        "episodes_leaving": int((leaves > 0).sum()),
        "leaves": int(leaves.sum()),
        "steps_off_per_leave": stat(off, np.mean),
        "leave_after_arrival_median": stat(since, np.median),
    }


def _fmt(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


def folder_goal_stats(folder: str) -> dict[str, dict[str, float | int | None]]:
    """`goal_stats` of each setting's log in an evaluate / sweep folder (`logs/<setting>.npz`).

    Returns:
      "<normpath(folder)>:<setting>" -> `goal_stats`, settings in file-name order.

    Raises:
      FileNotFoundError: the folder has no logs/*.npz.
    """
    out = {}
    for setting, path in results_io.log_paths(folder).items():
        log, _ = results_io.load_log(path)
        out[f"{os.path.normpath(folder)}:{setting}"] = goal_stats(
            np.asarray(log.reward), np.asarray(log.obs)
        )
    return out


def format_goal_stats(key: str, s: dict[str, float | int | None]) -> str:
    """One line of `goal_stats` `s` for the setting `key`."""
    return (
        f"{key}: reached {s['reached']:.2f}, first arrival {_fmt(s['first_arrival_mean'])}"
        f" (median {_fmt(s['first_arrival_median'])}) at speed "
        f"{_fmt(s['arrival_speed_mean'])}; {s['episodes_leaving']} of {s['episodes']} "
        f"episodes leave ({s['leaves']} leaves, {_fmt(s['steps_off_per_leave'])} steps "
        f"off each, median {_fmt(s['leave_after_arrival_median'])} steps after arriving)"
    )
