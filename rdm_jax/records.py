"""Episode records: one record per episode of a batched log, and mean ± SE summaries.

`episode_records` turns a numpy `rollout.EpisodeLog` [B, T, ...] into one dict per episode
with `RECORD_FIELDS`:

| field | meaning |
| --- | --- |
| setting, method, seed, episode | what ran; episode key = fold_in(PRNGKey(seed), episode) |
| return, normalized_score | sum of rewards; D4RL score (`scores.normalized_score`, NaN if none) |
| success, success_ever | manipulation: past the goal at the last / any logged step (else NaN) |
| length | env steps taken (before `done`) |
| diffusion_steps | denoiser forwards the decisions needed, per sample: plans, repairs, |
|  | likelihood checks and both classifier-free-guidance passes counted |
| plan_forwards | of those, plans and repairs only (what the paper counts) |
| kl_forwards | of those, likelihood checks only (diffusion_steps = plan + kl) |
| forwards_executed | forwards the hardware ran under the runner mode (vmap runs every branch) |
| keeps, replans_future, replans_scratch, replans_past | decisions of each kind |
| wall_time_s | the batched call's time / its episode count (compile time excluded) |
| finite | no NaN/inf in observations and rewards |

`summarize` averages episodes within a seed, then reports mean ± standard error over seeds
(SE = sample std / √n_seeds; NaN for one seed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import rollout, tasks
from rdm_jax.envs import scores

RECORD_FIELDS = (
    "setting",
    "method",
    "seed",
    "episode",
    "return",
    "normalized_score",
    "success",
    "success_ever",
    "length",
    "diffusion_steps",
    "diffusion_steps_per_step",
    "plan_forwards",
    "kl_forwards",
    "forwards_executed",
    "keeps",
    "replans_future",
    "replans_scratch",
    "replans_past",
    "wall_time_s",
    "finite",
)


# Per-episode numbers that `summarize` averages (mean ± SE over seeds).
SUMMARY_METRICS = (
    "return",
    "normalized_score",
    "success",
    "success_ever",
    "length",
    "diffusion_steps",
    "diffusion_steps_per_step",
    "plan_forwards",
    "kl_forwards",
    "forwards_executed",
    "replans_future",
    "replans_scratch",
    "replans_past",
    "wall_time_s",
)


_DECISION_FIELDS = ("keeps", "replans_future", "replans_scratch", "replans_past")  # Decision order


def _score(env_name: str, returns: np.ndarray) -> np.ndarray:
    try:
        return np.asarray(scores.normalized_score(env_name, returns), np.float64)
    except ValueError:  # No D4RL reference (e.g. a toy env).
        return np.full(np.shape(returns), np.nan)


def _success(env_name: str, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(final [B], ever [B]) task success from logged obs [B, T, obs_dim]; NaN if no task."""
    task = tasks.find(env_name)
    if task is None or task.score != "success":
        nan = np.full(obs.shape[0], np.nan)
        return nan, nan
    from rdm_jax.envs import manipulation

    return manipulation.success_from_obs(task.name, obs)


def episode_records(
    log: rollout.EpisodeLog,
    planner: planner_lib.Planner,
    mode: str,
    env_name: str,
    label: str,
    pairs: np.ndarray,
    wall: np.ndarray,
) -> list[dict[str, Any]]:
    """One record per episode of a batched numpy log [B, T, ...] (see module docstring).

    Args:
      pairs: [B, 2] (seed, episode); wall: [B] seconds per episode (`wall_time_s`: the time
        of the batched call that ran the episode divided by that call's episode count).
    """
    summary = rollout.summarize(log, planner, mode)
    b = len(pairs)
    score = _score(env_name, summary.returns)
    success, success_ever = _success(env_name, log.obs)
    finite = np.isfinite(log.obs).all(axis=(1, 2)) & np.isfinite(log.reward).all(axis=1)
    records = []
    for i in range(b):
        rec = {
            "setting": label,
            "method": planner.spec.config.method,
            "seed": int(pairs[i, 0]),
            "episode": int(pairs[i, 1]),
            "return": float(summary.returns[i]),
            "normalized_score": float(score[i]),
            "success": float(success[i]),
            "success_ever": float(success_ever[i]),
            "length": int(summary.lengths[i]),
            "diffusion_steps": int(summary.forwards_needed[i]),
            # Per env step lived: episodes that fall early spend less, so budgets of methods
            # whose episodes last differently compare fairly only per step.
            "diffusion_steps_per_step": float(summary.forwards_needed[i])
            / max(int(summary.lengths[i]), 1),
            "plan_forwards": int(summary.plan_forwards[i]),
            "kl_forwards": int(summary.kl_forwards[i]),
            "forwards_executed": int(summary.forwards_executed[i]),
            "wall_time_s": float(wall[i]),
            "finite": bool(finite[i]),
        }
        for d, name in zip(rp.Decision, _DECISION_FIELDS, strict=True):
            rec[name] = int(summary.counts[i, int(d)])
        records.append({k: rec[k] for k in RECORD_FIELDS})
    return records


def mean_se(x: np.ndarray) -> tuple[float, float]:
    """(mean, standard error) of x [n] (SE NaN for n < 2)."""
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return float(x.mean()), math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x)))


def summarize(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per setting: `<metric>_mean` and `<metric>_se` over seeds for `SUMMARY_METRICS`.

    Episodes of one seed are averaged first, so the SE is over seeds (n = number of seeds).
    Rows keep the settings' first-seen order and carry setting, method, n_seeds, n_episodes.
    """
    order, groups = [], {}
    for r in records:
        if r["setting"] not in groups:
            order.append(r["setting"])
            groups[r["setting"]] = []
        groups[r["setting"]].append(r)
    rows = []
    for label in order:
        recs = groups[label]
        seeds = sorted({r["seed"] for r in recs})
        row = {
            "setting": label,
            "method": recs[0]["method"],
            "n_seeds": len(seeds),
            "n_episodes": len(recs),
        }
        for m in SUMMARY_METRICS:
            per_seed = [np.mean([r[m] for r in recs if r["seed"] == s]) for s in seeds]
            row[f"{m}_mean"], row[f"{m}_se"] = mean_se(np.array(per_seed))
        rows.append(row)
    return rows


def has_success(rows: Sequence[dict[str, Any]]) -> bool:
    """Whether `summarize` rows (or their JSON, NaN as None) carry a task success rate."""
    return any(r.get("success_mean") is not None and math.isfinite(r["success_mean"]) for r in rows)
