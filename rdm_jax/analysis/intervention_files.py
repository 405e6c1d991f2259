"""What a pushed episode writes: the KL curve, the GIF frames and episode.json.

`FILES` are the names in the output folder; `plot_episode` draws the KL with RDM's thresholds,
the replans and the push; `episode_frames` renders the episode (root x rebuilt from the
rewards, `root_x`); `episode_json` is the JSON content. The episode itself is
`analysis.intervention`.
"""

from __future__ import annotations

import dataclasses
import os
import types
from collections.abc import Sequence
from typing import Any

import numpy as np

from rdm_jax import plotting, provenance
from rdm_jax import replan as rp
from rdm_jax.analysis.intervention import EpisodeOptions, PushedEpisode, per_step_lists
from rdm_jax.envs import locomotion, render

FILES = ("episode.json", "kl_curve.png", "episode.gif")


def root_x(log, dt: float, x0: float = 0.0) -> np.ndarray:
    """Root x [T] before each step, rebuilt from the rewards (observations omit it).

    Locomotion's reward is Δx / dt + 1 (healthy bonus) − 1e−3 ‖a‖² (control cost of the
    action as given), so x_{t+1} = x_t + dt (r_t − 1 + 1e−3 ‖a_t‖²). Exact for ε = 0; with
    random actions the cost of a replaced action differs by at most 1e−3 · A per step.
    The reset's x noise (±5e−3) is not known: x_0 = `x0`.

    Args:
      log: one episode's numpy EpisodeLog (reward [T], action [T, A]).
    """
    cost = locomotion._CTRL_COST_WEIGHT * np.square(log.action).sum(-1)
    forward = np.asarray(log.reward) - locomotion._HEALTHY_REWARD + cost  # [T] Δx / dt
    return x0 + dt * np.concatenate([[0.0], np.cumsum(forward)[:-1]])


def episode_frames(env, log, opts: EpisodeOptions) -> np.ndarray:
    """uint8 [F, height, width, 3] of every `video_every`-th alive step.

    qpos = (root x from `root_x`, obs[:nq − 1]), qvel = obs[nq − 1:] (clipped to ±10 as
    observed; rendering reads positions only). Frames at and just after the push get a
    red border.
    """
    mj = env.mj_model
    nq = int(mj.nq)
    steps = np.flatnonzero(np.asarray(log.alive))[:: opts.video_every]  # [F]
    obs = np.asarray(log.obs, np.float64)[steps]  # [F, obs_dim]
    x = root_x(log, float(env.dt), float(mj.qpos0[0]))[steps]
    states = types.SimpleNamespace(  # render_frames reads qpos, qvel, mocap_pos
        qpos=np.concatenate([x[:, None], obs[:, : nq - 1]], axis=1),
        qvel=obs[:, nq - 1 :],
        mocap_pos=np.zeros((len(steps), 0, 3)),
    )
    frames = render.render_frames(env, states, width=opts.video_width, height=opts.video_height)
    pushed = (steps >= opts.push_step) & (steps < opts.push_step + 4 * opts.video_every)
    b = max(2, opts.video_height // 40)
    for i in np.flatnonzero(pushed):
        for sl in ((slice(None, b), slice(None)), (slice(-b, None), slice(None))):
            frames[i][sl] = (220, 30, 30)
        for sl in ((slice(None), slice(None, b)), (slice(None), slice(-b, None))):
            frames[i][sl] = (220, 30, 30)
    return frames


def payload_text(payload: Sequence[float]) -> str:
    """The push payload for a title: "p at qvel[i]" for one non-zero entry, else the list."""
    nonzero = [(i, p) for i, p in enumerate(payload) if p != 0.0]
    if len(nonzero) == 1:
        i, p = nonzero[0]
        return f"{p:g} at qvel[{i}]"
    return "[" + ", ".join(f"{p:g}" for p in payload) + "]"


def plot_episode(
    path: str,
    episode: PushedEpisode,
    setting: rp.ReplanConfig,
    rdm: rp.ReplanConfig,
    opts: EpisodeOptions,
    payload: Sequence[float],
    env_name: str,
) -> str:
    """The KL curve (`plotting.plot_kl_curve`) with RDM's thresholds, replans and the push.

    Plots the rule's KL for a method that uses the likelihood, else the probe's.
    """
    log, uses_kl = episode.log, setting.uses_likelihood
    return plotting.plot_kl_curve(
        path,
        np.asarray(log.kl) if uses_kl else episode.kl_probe,
        np.asarray(log.decision),
        np.asarray(log.alive, bool),
        future_threshold=rdm.future_threshold,
        scratch_threshold=rdm.scratch_threshold,
        title=f"{env_name} {opts.method}: seed {opts.seed}, push at step {opts.push_step}"
        + ("" if uses_kl else f" (KL of a probe; {opts.method} does not use it)"),
        markers=[(opts.push_step, f"push: qvel += {payload_text(payload)}")],
    )


def episode_json(
    episode: PushedEpisode,
    *,
    env_name: str,
    checkpoint_step: int,
    setting: rp.ReplanConfig,
    rdm: rp.ReplanConfig,
    opts: EpisodeOptions,
    out: str,
    cal_meta: dict[str, Any] | None,
    calibration_forwards: int,
    argv: Sequence[str],
    timing_s: dict[str, float],
) -> dict[str, Any]:
    """The content of episode.json: the setting, thresholds, push, totals, per-step lists.

    Paths (checkpoint, out, files, argv) are recorded repository-relative where they lie in
    the repository (`provenance.repo_path`).

    Args:
      episode: `summarize_pushed_episode`'s result.
      env_name, checkpoint_step: the planner's env and training step.
      setting, rdm: the episode's ReplanConfig and RDM's (thresholds, likelihood context).
      opts: the options the episode ran with; out: the output folder.
      cal_meta: the calibration's metadata (None without calibration).
      calibration_forwards: forwards the calibration cost the method (0 if it ignores the
        likelihood).
      argv: the command line.
      timing_s: wall time per phase, with "total".
    """
    uses_kl = setting.uses_likelihood
    paths = {f: os.path.join(out, f) for f in FILES}
    record = episode.record
    return {
        "env_name": env_name,
        "checkpoint": provenance.repo_path(opts.checkpoint),
        "checkpoint_step": checkpoint_step,
        "method": opts.method,
        "setting": dataclasses.asdict(setting),
        "thresholds": {
            "future": rdm.future_threshold,
            "scratch": rdm.scratch_threshold,
            "used_by_method": uses_kl,
        },
        "kl_context": rdm.kl_context,
        "seed": opts.seed,
        "episode_key": "fold_in(PRNGKey(seed), 0)",
        "episode_length": opts.episode_length,
        "epsilon": opts.epsilon,
        "push": episode.push,
        "totals": {
            **{k: v for k, v in record.items() if k not in ("setting", "seed", "episode")},
            "kl_probe_forwards": episode.rec.probe_forwards,  # not in diffusion_steps (a probe)
            "calibration_forwards": calibration_forwards,
        },
        "around_push": episode.around,
        "calibration": cal_meta,
        "flags": {
            **dataclasses.asdict(opts),
            "checkpoint": provenance.repo_path(opts.checkpoint),
            "out": provenance.repo_path(out),
        },
        "argv": provenance.repo_argv(argv),
        "files": {
            k: provenance.repo_path(p) for k, p in paths.items() if opts.video or k in FILES[:2]
        },
        "timing_s": timing_s,
        "wall_time_note": "totals.wall_time_s = timing_s.episode = compile + run (probe included)",
        "per_step": per_step_lists(episode.log, episode.kl_probe),
    }
