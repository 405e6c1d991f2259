"""How well the plan likelihood predicts failures (the KL-vs-failure separation).

From the per-step likelihoods of plans in use (`calibration.record_in_use_kl`, an
`InUseKL`) and per-step failures (`maze_failures` for Maze2D: wall contacts and large
tracking errors):

* `failure_within`: the label "a failure happens in the next k steps" and where it is known;
* `roc_auc`: how well a score separates positives from negatives (Mann–Whitney U);
* `separation`: the ROC AUC of L_t per failure kind, window k and likelihood context;
* `separation_report`: all of it for one recorded run;
* `run_separation`: runs the episodes and reports them (`scripts/kl_separation.py`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.stats

from rdm_jax import calibration, evaluation, provenance, rollout, tasks
from rdm_jax import checkpoint as ckpt
from rdm_jax import replan as rp
from rdm_jax.calibration import InUseKL


def failure_within(fail: np.ndarray, alive: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Labels "a failure happens in the next k steps" and where the label is known.

    label[b, t] = any(fail[b, t+1 … t+k]) over the steps the episode took. A step without
    a failure in its window is known only if the whole window lies inside the episode
    (an episode cut by the time limit says nothing about the steps after it).

    Args:
      fail: [B, T] bool, a failure at that step (e.g. a wall contact, a fall).
      alive: [B, T] bool, the step was taken.
      k: window length (>= 1).

    Returns:
      (label [B, T] bool, known [B, T] bool).
    """
    if k < 1:
        raise ValueError(f"k={k}; expected a window of >= 1 steps.")
    fail = np.asarray(fail, bool) & np.asarray(alive, bool)
    alive = np.asarray(alive, bool)
    b, t = fail.shape
    label = np.zeros((b, t), bool)
    lengths = alive.sum(axis=1)
    for j in range(1, k + 1):
        label[:, : t - j] |= fail[:, j:]
    inside = np.arange(t)[None, :] + k < lengths[:, None]
    return label, alive & (label | inside)


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of `scores` as a predictor of `labels` (Mann–Whitney U).

    AUC = P(score of a positive > score of a negative) + ½ P(equal), with average ranks
    for ties. 0.5 = no separation, 1 = perfect. NaN if either class is empty.

    Args:
      scores: [M] finite floats; labels: [M] bool.
    """
    scores = np.asarray(scores, np.float64).ravel()
    labels = np.asarray(labels, bool).ravel()
    if scores.shape != labels.shape:
        raise ValueError(f"scores {scores.shape} and labels {labels.shape} differ in shape.")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite; drop the steps without a KL first.")
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = scipy.stats.rankdata(scores)  # average ranks (1-based) for ties
    u = ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def maze_failures(
    log: rollout.EpisodeLog,
    maze_name: str,
    *,
    tracking_error: float | None = None,
    tracking_quantile: float = 0.9,
    wall_margin: float = 0.02,
) -> tuple[dict[str, np.ndarray], float]:
    """Per-step failures of Maze2D episodes: wall contacts and large tracking errors.

    A wall contact is an observed position within `PARTICLE_RADIUS + wall_margin` of a
    wall (`mazes.wall_distance`); a tracking error is ‖s̄_t − s_t‖ (normalized units,
    `log.distance`) above `tracking_error`, or, where that is None, above the
    `tracking_quantile` of the episodes' own distances (the PD tracker always lags its
    plan a little: on the shipped U-Maze planner the distance is ~0.2–0.4 at most steps).

    Args:
      log: numpy EpisodeLog [B, T, ...] (observations (x, y, vx, vy)).
      maze_name: e.g. "maze2d-umaze".

    Returns:
      ({"wall": [B, T] bool, "tracking": [B, T] bool, "any": [B, T] bool}, the tracking
      threshold used).
    """
    from rdm_jax.envs import maze2d, mazes  # MJX only where maze failures are asked for

    alive = np.asarray(log.alive, bool)
    xy = np.asarray(log.obs)[..., :2]
    reach = maze2d.PARTICLE_RADIUS + wall_margin
    wall = (mazes.wall_distance(mazes.get_maze(maze_name), xy) <= reach) & alive
    dist = np.asarray(log.distance)
    known = np.isfinite(dist) & alive
    if tracking_error is None:
        if not known.any():
            raise ValueError("No finite tracking distances to take a quantile of.")
        tracking_error = float(np.quantile(dist[known], tracking_quantile))
    tracking = known & (np.where(known, dist, 0.0) > tracking_error)
    return {"wall": wall, "tracking": tracking, "any": wall | tracking}, float(tracking_error)


def separation(
    rec: InUseKL, failures: dict[str, np.ndarray], ks: Sequence[int]
) -> list[dict[str, Any]]:
    """ROC AUC of L_t as a predictor of a failure within the next k steps.

    For every failure kind, k and context: the steps with a KL and a known label
    (`failure_within`), the positives among them and the AUC (`roc_auc`).

    Returns:
      rows {"failure", "context", "k", "n", "positives", "auc"}.
    """
    alive = np.asarray(rec.log.alive, bool)
    rows = []
    for kind, fail in failures.items():
        for k in ks:
            label, known = failure_within(fail, alive, int(k))
            for c in rec.contexts:
                kl = rec.context_kl(c)
                use = known & np.isfinite(kl)
                rows.append(
                    {
                        "failure": kind,
                        "context": c,
                        "k": int(k),
                        "n": int(use.sum()),
                        "positives": int(label[use].sum()),
                        "auc": roc_auc(kl[use], label[use]),
                    }
                )
    return rows


def episode_failures(
    log: rollout.EpisodeLog,
    env_name: str,
    *,
    tracking_error: float | None = None,
    tracking_quantile: float = 0.9,
    wall_margin: float = 0.02,
) -> tuple[dict[str, np.ndarray], float | None]:
    """Per-step failures [B, T] bool by kind, for the env's task.

    Maze2D: wall contacts and tracking errors (`maze_failures`, with these arguments);
    any other env: a fall, `log.done` > 0 ({"fall": ...}).

    Returns:
      (failures by kind, the tracking threshold used; None outside Maze2D).
    """
    if tasks.task_of(env_name).is_maze:
        return maze_failures(
            log,
            env_name,
            tracking_error=tracking_error,
            tracking_quantile=tracking_quantile,
            wall_margin=wall_margin,
        )
    return {"fall": np.asarray(log.done) > 0}, None


def separation_report(
    rec: InUseKL,
    env_name: str,
    ks: Sequence[int],
    age_edges: Sequence[int],
    *,
    tracking_error: float | None = None,
    tracking_quantile: float = 0.9,
    wall_margin: float = 0.02,
) -> dict[str, Any]:
    """The KL-vs-failure separation of a recorded run, as `scripts/kl_separation.py` writes it.

    Failures from `episode_failures`; ROC AUC per failure kind, window k and context
    (`separation`), also for each context divided by the median KL of its plan-age bin
    ("<context>/age", `calibration.with_age_normalized` over `age_edges`); and the KL
    quantiles 0.5, 0.9, 0.99 per plan age (`calibration.quantiles_by_age`).

    Args:
      rec: the per-step KL of plans in use [B, T, C] and the log [B, T, ...].
      env_name: the env the episodes ran on.
      ks: windows k (a failure within the next k steps).
      age_edges: plan-age bin edges.
      tracking_error, tracking_quantile, wall_margin: as in `maze_failures`.

    Returns:
      {"failure_definition", "failure_rate", "steps", "separation",
      "kl_quantiles_by_age", "forwards", "probe_forwards"}.
    """
    failures, tracking = episode_failures(
        rec.log,
        env_name,
        tracking_error=tracking_error,
        tracking_quantile=tracking_quantile,
        wall_margin=wall_margin,
    )
    edges = [int(e) for e in age_edges]
    table = separation(calibration.with_age_normalized(rec, edges), failures, ks)
    by_age = {
        c: {q: calibration.quantiles_by_age(rec, c, q, edges) for q in (0.5, 0.9, 0.99)}
        for c in rec.contexts
    }
    alive = rec.log.alive
    return {
        "failure_definition": {
            "wall": f"observed xy within PARTICLE_RADIUS + {wall_margin} of a wall",
            "tracking": f"‖s̄_t − s_t‖ > {tracking} (normalized; quantile "
            f"{tracking_quantile} of the run's distances unless --tracking_error >= 0)",
            "fall": "env done",
            "label": "a failure at one of steps t+1 … t+k (steps with a KL and a known label)",
        },
        "failure_rate": {k: float(v[alive].mean()) for k, v in failures.items()},
        "steps": int(alive.sum()),
        "separation": table,
        "kl_quantiles_by_age": by_age,
        "forwards": rec.forwards,
        "probe_forwards": rec.probe_forwards,
    }


def run_separation(
    loaded: ckpt.Checkpoint,
    eval_env: evaluation.EvalEnv,
    episodes: rp.ReplanConfig,
    seed: int,
    n_episodes: int,
    ks: Sequence[int],
    age_edges: Sequence[int],
    *,
    checkpoint: str,
    epsilon: float,
    controller: str | None = "pd",
    tracking_error: float | None = None,
    tracking_quantile: float = 0.9,
    wall_margin: float = 0.02,
) -> dict[str, Any]:
    """Runs the episodes and returns what `scripts/kl_separation.py` writes.

    `n_episodes` episodes (keys `evaluation.episode_keys((seed,), n_episodes)`) replan as
    `episodes` says, recording the KL of the plan in use in every likelihood context
    (`calibration.record_in_use_kl`); then `separation_report` of the run.

    Args:
      loaded: the checkpoint; eval_env: the evaluation env (its ε and T).
      episodes: how the episodes replan (a method that ignores the likelihood keeps plans
        of every age).
      seed, n_episodes: the episodes' seed and count.
      ks, age_edges, tracking_error, tracking_quantile, wall_margin: as in
        `separation_report`.
      checkpoint: the checkpoint's path, recorded repository-relative.
      epsilon: the env's random-action probability, recorded.
      controller: the planners' action controller ("pd": Maze2D's waypoint tracker).

    Returns:
      {"checkpoint", "env_name", "episode_length", "epsilon", "seed", "episodes",
      "episode_config", the `separation_report` keys, "wall_time_s" (with compilation),
      "wall_time_note"}.
    """
    keys, _ = evaluation.episode_keys((seed,), n_episodes)
    t0 = time.perf_counter()
    rec = calibration.record_in_use_kl(loaded, episodes, eval_env, keys, controller=controller)
    wall = time.perf_counter() - t0
    report = separation_report(
        rec,
        eval_env.name,
        ks,
        age_edges,
        tracking_error=tracking_error,
        tracking_quantile=tracking_quantile,
        wall_margin=wall_margin,
    )
    return {
        "checkpoint": provenance.repo_path(checkpoint),
        "env_name": eval_env.name,
        "episode_length": eval_env.episode_length,
        "epsilon": epsilon,
        "seed": seed,
        "episodes": n_episodes,
        "episode_config": dataclasses.asdict(episodes),
        **report,
        "wall_time_s": wall,
        "wall_time_note": "includes compilation",
    }


def format_separation(table: Sequence[dict[str, Any]]) -> str:
    """`separation` rows as a text table: failure, context, k, n, positives, AUC."""
    lines = [f"{'failure':9} {'context':20} {'k':>3} {'n':>6} {'pos':>5} {'AUC':>6}"]
    for r in table:
        lines.append(
            f"{r['failure']:9} {r['context']:20} {r['k']:3d} {r['n']:6d} {r['positives']:5d} "
            f"{r['auc']:6.3f}"
        )
    return "\n".join(lines)
