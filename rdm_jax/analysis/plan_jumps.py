"""How far each plan update moves the plan's next state, and the action that follows.

A plan update (a repair with future context, a plan from scratch) replaces the state the
old plan had for the next step. `plan_jumps` measures, at every step of logged episodes:

* jump: ‖new plan's next state − old plan's state for that same step‖, where the old plan's
  state is the one it would have reached had it been kept (its index + 2 at the previous
  step, clamped at H − 1 as the planner repeats the last state). A kept plan jumps 0.
* action: ‖a_t‖ (L2) and the change ‖a_t − a_{t−1}‖ the jump causes through the inverse
  dynamics.
* ending: whether the episode ends (done) within `horizon` steps after the update.

`jump_table` groups the steps by decision (keep / future / scratch / past) and averages.
Inputs are numpy `rollout.EpisodeLog`s whose plans were logged
(`--config.eval.log_plans=True`; `experiments.evaluate` saves them to logs/<setting>.npz in
observation space). Jumps are measured in the units the denoiser sees when a `normalize`
function is given (e.g. the checkpoint's observation normalizer), else in observation units.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rdm_jax.replan_config import Decision

DECISION_NAMES = {int(d): d.name.lower() for d in Decision}


def plan_jumps(
    log, normalize: Callable[[np.ndarray], np.ndarray] | None = None, horizon: int = 20
) -> dict[str, np.ndarray]:
    """Per-step jump, action size, action change and ending flags of logged episodes.

    Args:
      log: a numpy EpisodeLog [B, T, ...] with plans [B', T, H, obs_dim] logged for its first
        B' ≤ B episodes (the others are ignored).
      normalize: maps observations [..., obs_dim] to the planner's units; None: identity.
      horizon: steps after an update within which an ending counts (`ends_soon`).

    Returns:
      dict of arrays over the valid steps (t ≥ 1 of B' episodes, both t−1 and t alive):
      "decision" [n] int, "jump" [n], "action_norm" [n], "action_change" [n], "ends_soon" [n]
      bool, "episode" [n] int, "t" [n] int.

    Raises:
      ValueError: the log holds no plans (its plan array is [.., 0, 0]); the message says how
        to log them.
    """
    plan = np.asarray(log.plan)
    if plan.ndim != 4 or plan.shape[0] == 0 or plan.shape[2] == 0:
        raise ValueError(
            f"The log holds no plans (plan shape {plan.shape}); expected [B, T, H, obs_dim]: "
            "evaluate with --config.eval.log_plans=True (config.sweep.log_plans for sweeps)."
        )
    if normalize is not None:
        plan = np.asarray(normalize(plan))
    b, t_len, h = plan.shape[:3]
    idx = np.asarray(log.plan_index)[:b].astype(int)
    alive = np.asarray(log.alive)[:b].astype(bool)
    done = np.asarray(log.done)[:b].astype(bool)
    action = np.asarray(log.action)[:b]
    decision = np.asarray(log.decision)[:b].astype(int)
    rows = np.arange(b)[:, None]
    steps = np.arange(1, t_len)[None, :]
    new_next = plan[rows, steps, np.minimum(idx[:, 1:] + 1, h - 1)]
    old_next = plan[rows, steps - 1, np.minimum(idx[:, :-1] + 2, h - 1)]
    jump = np.linalg.norm(new_next - old_next, axis=-1)
    a_norm = np.linalg.norm(action[:, 1:], axis=-1)
    a_change = np.linalg.norm(action[:, 1:] - action[:, :-1], axis=-1)
    # An episode "ends soon" after step t if done is set at some step in [t, t + horizon).
    done_cum = np.concatenate([np.zeros((b, 1)), np.cumsum(done, axis=1)], axis=1)
    upper = np.minimum(np.arange(1, t_len) + horizon, t_len)
    ends_soon = (done_cum[:, upper] - done_cum[:, 1:t_len]) > 0
    valid = alive[:, 1:] & alive[:, :-1]
    episode = np.broadcast_to(rows, valid.shape)
    t_index = np.broadcast_to(steps, valid.shape)
    return {
        "decision": decision[:, 1:][valid],
        "jump": jump[valid],
        "action_norm": a_norm[valid],
        "action_change": a_change[valid],
        "ends_soon": ends_soon[valid],
        "episode": episode[valid],
        "t": t_index[valid],
    }


def jump_table(jumps: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Means per decision kind of `plan_jumps`' output.

    Returns:
      {decision name: {"steps", "share", "jump", "jump_p90", "action_norm",
      "action_change", "ends_soon"}} for every decision kind that occurs; "share" is its
      fraction of the valid steps, "ends_soon" the fraction of its steps after which the
      episode ended within the horizon.
    """
    n = max(1, len(jumps["decision"]))
    out = {}
    for code, name in DECISION_NAMES.items():
        m = jumps["decision"] == code
        if not m.any():
            continue
        out[name] = {
            "steps": int(m.sum()),
            "share": float(m.sum() / n),
            "jump": float(jumps["jump"][m].mean()),
            "jump_p90": float(np.quantile(jumps["jump"][m], 0.9)),
            "action_norm": float(jumps["action_norm"][m].mean()),
            "action_change": float(jumps["action_change"][m].mean()),
            "ends_soon": float(jumps["ends_soon"][m].mean()),
        }
    return out


def tracking_by_index(log) -> dict[int, dict[str, float]]:
    """How closely executed steps follow their plan, by the plan position they were at.

    Uses the distance every episode log carries (`EpisodeLog.distance`: ‖s̄_t − s_t‖ between
    the state the plan had for step t and the state reached, in the planner's normalized
    units), so no plans need to be logged. A planner whose plans the inverse dynamics cannot
    follow shows an error that grows with the plan index.

    Args:
      log: a numpy EpisodeLog [B, T, ...].

    Returns:
      {plan index k: {"steps": n, "distance": mean, "distance_p90": 90 % quantile}} over the
      alive steps whose plan index is k and whose distance is finite (the first step of an
      episode has none), for every k that occurs.
    """
    alive = np.asarray(log.alive).astype(bool)
    idx = np.asarray(log.plan_index).astype(int)
    dist = np.asarray(log.distance, np.float64)
    valid = alive & np.isfinite(dist)
    out = {}
    for k in np.unique(idx[valid]):
        d = dist[valid & (idx == k)]
        out[int(k)] = {
            "steps": int(d.size),
            "distance": float(d.mean()),
            "distance_p90": float(np.quantile(d, 0.9)),
        }
    return out
