"""One locomotion episode with a push mid-episode: per-step KL and decisions, a plot, a GIF.

  python scripts/intervention_episode.py --checkpoint=rdm_jax/checkpoints/hopper-medium-expert \
      [--method=rdm|dd] [--push_step=300] [--push=-1.5] [--seed=101] [--out=DIR]

The measured runs and their numbers: results/<dataset>/intervention/README.md.

Loads a shipped locomotion planner, calibrates the RDM thresholds as `experiments/evaluate.py`
does (`from_config.calibrate`, on the unpushed env; default: KL of the plans in use in 2
episodes that plan from scratch every 8 steps), then runs ONE episode (key
fold_in(PRNGKey(seed), 0), as `evaluate` keys episode 0 of a seed) in which
`envs.wrappers.InterventionWrapper` adds the push payload to qvel after the physics of env
step `push_step`: observation `push_step` is the first pushed state the planner sees.

`--push` is one number (added to the root's forward velocity qvel[0], m/s; negative pushes
backwards) or nv numbers (the whole qvel payload; hopper nv = 6, walker2d nv = 9).

The episode runs with `calibration.record_in_use_kl`: the method's own planner, plus a probe
that records the KL of the plan in use in the RDM config's likelihood context at every step
(it does not change the episode). `kl` is what the replanning rule saw (NaN where it did
not check, and always for methods that ignore the likelihood); `kl_probe` is the probe's,
for every method (for RDM it equals `kl` wherever the rule checked).

Writes to `--out` (default results/<dataset>/intervention/<method>/):
  episode.json  per-step KL, decision, reward, alive; the push; totals; flags; timing;
  kl_curve.png  KL over time with the thresholds, replans by kind, the push as a line;
  episode.gif   the episode, every --video_every-th step, pushed frames framed in red.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")  # Before mujoco's first import (render.py).
# `python scripts/intervention_episode.py` from anywhere: the repository root holds
# `experiments` (the editable install maps `rdm_jax` only).
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import dataclasses
import math
import time
import types
from collections.abc import Sequence
from typing import Any

import ml_collections
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import from_config
from rdm_jax import calibration, envs, evaluation, plotting, results_io, rollout
from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import records as records_lib
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.envs import locomotion, render
from rdm_jax.envs.wrappers import Intervention, InterventionWrapper

DEFAULT_CONFIG = os.path.join(from_config.REPO_ROOT, "experiments", "configs", "locomotion.py")
DEFAULT_CHECKPOINT = os.path.join(
    from_config.REPO_ROOT, "rdm_jax", "checkpoints", "hopper-medium-expert"
)
DECISION_NAMES = {int(d): d.name.lower() for d in rp.Decision}  # keep/future/scratch/past
FILES = ("episode.json", "kl_curve.png", "episode.gif")


@dataclasses.dataclass(frozen=True)
class EpisodeOptions:
    """What to run and where to write it (the script's flags, typed).

    Attributes:
      checkpoint: planner checkpoint (a shipped export or a workdir).
      out: output folder ("" = results/<dataset>/intervention/<method>).
      method: replanning method (`replan.METHODS`; e.g. "rdm", or "dd" for contrast).
      push_step: env step whose physics is followed by the push (1 <= push_step < T).
      push: one float (qvel[0] += push, m/s) or nv floats (qvel += push).
      epsilon: random-action probability of the episode (and of the calibration episodes).
      seed: episode seed (key fold_in(PRNGKey(seed), 0)); must differ from the
        calibration seed. 101: the shipped hopper's unpushed RDM episode lives 1000 steps.
      episode_length: T, env steps.
      calibrate: calibrate the RDM thresholds (else config.replan's thresholds).
      calibration_source: "in_use" or "fresh" (`from_config.calibrate`).
      calibration_interval: in-use calibration: scratch every k steps (0: open loop).
      calibration_episodes: in-use calibration: episodes.
      window: steps before / after the push whose decisions `around_push` counts.
      video: write episode.gif.
      video_every: render every k-th step.
      video_width, video_height: GIF size in pixels.
      overwrite: replace the files of an earlier run in `out`.
    """

    checkpoint: str = DEFAULT_CHECKPOINT
    out: str = ""
    method: str = "rdm"
    push_step: int = 300
    push: tuple[float, ...] = (-1.5,)
    epsilon: float = 0.0
    seed: int = 101
    episode_length: int = 1000
    calibrate: bool = True
    calibration_source: str = "in_use"
    calibration_interval: int = 8
    calibration_episodes: int = 2
    window: int = 30
    video: bool = True
    video_every: int = 4
    video_width: int = 160
    video_height: int = 120
    overwrite: bool = False

    def validate(self) -> None:
        """Raises ValueError naming the first bad option and what was expected."""
        if self.episode_length < 2:
            raise ValueError(f"episode_length={self.episode_length}; expected >= 2.")
        if not 1 <= self.push_step < self.episode_length:
            raise ValueError(
                f"push_step={self.push_step}; expected 1 <= push_step < episode_length="
                f"{self.episode_length} (the push follows env step push_step)."
            )
        if not self.push or not all(math.isfinite(p) for p in self.push):
            raise ValueError(f"push={list(self.push)}; expected one or nv finite floats.")
        if self.method not in rp.METHODS:
            raise ValueError(f"method={self.method!r}; expected one of {rp.METHODS}.")
        if self.calibration_source not in from_config.CALIBRATION_SOURCES:
            raise ValueError(
                f"calibration_source={self.calibration_source!r}; expected one of "
                f"{from_config.CALIBRATION_SOURCES}."
            )
        for name in ("calibration_interval", "window"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)}; expected >= 0.")
        for name in ("calibration_episodes", "video_every", "video_width", "video_height"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}; expected >= 1.")


def push_payload(push: Sequence[float], nv: int) -> tuple[float, ...]:
    """The qvel payload [nv] of `--push`: one value goes to qvel[0] (root forward velocity).

    Raises:
      ValueError: neither 1 nor nv values.
    """
    push = tuple(float(p) for p in push)
    if len(push) == 1:
        return (push[0],) + (0.0,) * (nv - 1)
    if len(push) != nv:
        raise ValueError(
            f"push has {len(push)} values {list(push)}; expected 1 (root forward velocity) "
            f"or nv={nv} (the whole qvel)."
        )
    return push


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


def _window(
    decision: np.ndarray, alive: np.ndarray, kls: dict[str, np.ndarray], lo: int, hi: int
) -> dict[str, Any]:
    """Decisions of each kind and KL statistics over the alive steps [lo, hi)."""
    d, a = decision[lo:hi], alive[lo:hi]
    out: dict[str, Any] = {"steps": int(a.sum())}
    out.update({name: int(((d == k) & a).sum()) for k, name in DECISION_NAMES.items()})
    for name, kl in kls.items():
        v = kl[lo:hi][a & np.isfinite(kl[lo:hi])]
        out[name] = {
            "n": int(v.size),
            "mean": float(v.mean()) if v.size else math.nan,
            "max": float(v.max()) if v.size else math.nan,
        }
    return out


def around_push(log, kl_probe: np.ndarray, push_step: int, window: int) -> dict[str, Any]:
    """Decision counts and KL (rule's and probe's) in `window` steps before / from the push.

    "before" = steps [push_step − window, push_step), "after" = [push_step, push_step +
    window): the decision at step push_step is the first to see the pushed state.

    Args:
      log: one episode's numpy EpisodeLog [T, ...]; kl_probe: [T].
    """
    decision, alive = np.asarray(log.decision), np.asarray(log.alive, bool)
    kls = {"kl": np.asarray(log.kl, np.float64), "kl_probe": np.asarray(kl_probe, np.float64)}
    lo, hi = max(0, push_step - window), push_step + window
    return {
        "window": window,
        "before": _window(decision, alive, kls, lo, push_step),
        "after": _window(decision, alive, kls, push_step, hi),
    }


def push_record(log, push_step: int, payload: Sequence[float], obs_dim: int) -> dict[str, Any]:
    """The push as it happened: step, payload, whether it fired, observed qvel around it."""
    alive = np.asarray(log.alive, bool)
    vel = slice(obs_dim - len(payload), None)  # observed (clipped) qvel
    return {
        "step": push_step,
        "kind": "push",
        "payload": list(payload),
        # The push follows the physics of env step push_step, taken at log row push_step − 1.
        "fired": bool(alive[push_step - 1]),
        "observed_at": push_step,  # log row whose observation is the first pushed state
        "seen_by_planner": bool(alive[push_step]),
        "obs_qvel_before": log.obs[push_step - 1, vel].tolist(),
        "obs_qvel_at": log.obs[push_step, vel].tolist(),
    }


def per_step_lists(log, kl_probe: np.ndarray) -> dict[str, list]:
    """The JSON's per-step columns, each [T]."""
    return {
        "kl": np.asarray(log.kl).tolist(),
        "kl_probe": np.asarray(kl_probe).tolist(),
        "decision": [DECISION_NAMES[int(d)] for d in log.decision],
        "reward": np.asarray(log.reward).tolist(),
        "alive": np.asarray(log.alive, bool).tolist(),
        "done": np.asarray(log.done).tolist(),
        "forwards": np.asarray(log.forwards).tolist(),
        "distance": np.asarray(log.distance).tolist(),
    }


def default_out(meta: dict[str, Any], env_name: str, method: str) -> str:
    """results/<dataset>/intervention/<method> (dataset from the checkpoint's meta)."""
    dataset = meta.get("extra", {}).get("dataset_metadata", {}).get("dataset") or env_name
    return os.path.join(from_config.REPO_ROOT, "results", dataset, "intervention", method)


def episode_config(config: ml_collections.ConfigDict, env_name: str, opts: EpisodeOptions):
    """A copy of `config` with the env, ε, T and calibration settings of `opts`."""
    c = config.copy_and_resolve_references()
    c.env_name = env_name
    c.eval.env_name = ""
    c.eval.epsilon = opts.epsilon
    c.eval.episode_length = opts.episode_length
    c.eval.calibrate = opts.calibrate
    c.eval.calibration_source = opts.calibration_source
    c.eval.calibration_interval = opts.calibration_interval
    c.eval.calibration_episodes = opts.calibration_episodes
    return c


def calibrated(config, loaded, eval_env, method: str, seed: int):
    """(the method's ReplanConfig, RDM's ReplanConfig, Calibration | None).

    With `config.eval.calibrate`, RDM's thresholds come from `from_config.calibrate` (on
    the unpushed env, seeds disjoint from `seed`) and replace those of a method that uses
    the likelihood; for other methods they are only drawn for reference.
    """
    setting = from_config.replan_config(config, method)
    rdm = from_config.replan_config(config, "rdm")
    if not config.eval.calibrate:
        settings_lib.check_disjoint_seeds((seed,), config.eval.calibration_seed)
        return setting, rdm, None
    cal = from_config.calibrate(config, loaded, eval_env, (seed,))
    thresholds = dict(
        future_threshold=cal.future_threshold, scratch_threshold=cal.scratch_threshold
    )
    rdm = dataclasses.replace(rdm, **thresholds)
    if setting.uses_likelihood:
        setting = dataclasses.replace(setting, **thresholds)
    return setting, rdm, cal


def _payload_text(payload: Sequence[float]) -> str:
    nonzero = [(i, p) for i, p in enumerate(payload) if p != 0.0]
    if len(nonzero) == 1:
        i, p = nonzero[0]
        return f"{p:g} at qvel[{i}]"
    return "[" + ", ".join(f"{p:g}" for p in payload) + "]"


def run_intervention(
    config: ml_collections.ConfigDict, opts: EpisodeOptions, argv: Sequence[str] = ()
) -> tuple[dict[str, Any], rollout.EpisodeLog]:
    """Calibrates, runs the pushed episode, writes episode.json, kl_curve.png, episode.gif.

    Args:
      config: an experiment config (`experiments/configs/locomotion.py`); its env, ε, T and
        calibration settings are replaced by `opts`'.
      opts: see `EpisodeOptions`.
      argv: the command line, recorded (repository-relative) in the JSON.

    Returns:
      (the episode.json content (per-step lists [T]), the numpy EpisodeLog [T, ...]).

    Raises:
      ValueError: bad options (naming the value), a non-locomotion checkpoint, or a seed
        equal to the calibration seed. FileExistsError: `out` holds results and not
        `overwrite`.
    """
    opts.validate()
    clock = [("start", time.perf_counter())]
    meta = ckpt.read_meta(opts.checkpoint)
    env_name = meta["model_config"]["env_name"]
    if env_name not in envs.LOCOMOTION_ENVS:
        raise ValueError(
            f"The checkpoint at {opts.checkpoint!r} plans for {env_name!r}; expected a "
            f"locomotion planner {envs.LOCOMOTION_ENVS}."
        )
    out = opts.out or default_out(meta, env_name, opts.method)
    paths = {f: os.path.join(out, f) for f in FILES}
    if not opts.overwrite and any(os.path.exists(p) for p in paths.values()):
        raise FileExistsError(f"{out!r} already holds results; pass --overwrite to replace them.")
    config = episode_config(config, env_name, opts)
    loaded, eval_env = from_config.load_for_eval(config, opts.checkpoint)
    payload = push_payload(opts.push, int(eval_env.env.sys.nv))
    clock.append(("load", time.perf_counter()))
    setting, rdm, cal = calibrated(config, loaded, eval_env, opts.method, opts.seed)
    clock.append(("calibration", time.perf_counter()))

    schedule = (Intervention(opts.push_step, "push", payload),)
    pushed = eval_env._replace(env=InterventionWrapper(eval_env.env, schedule=schedule))
    keys, pairs = evaluation.episode_keys((opts.seed,), 1)
    model = model_lib.build_model(loaded.config)
    rec = calibration.record_in_use_kl(
        loaded, setting, pushed, keys, contexts=(rdm.kl_context,), model=model
    )
    clock.append(("episode", time.perf_counter()))  # compile + run, probe included
    planner = planner_lib.make_planner(model, loaded.normalizers, setting)
    wall = np.array([clock[-1][1] - clock[-2][1]])
    label = settings_lib.setting_label(setting)
    record = records_lib.episode_records(rec.log, planner, "map", env_name, label, pairs, wall)[0]
    log = rollout.EpisodeLog(*(np.asarray(v)[0] for v in rec.log))  # one episode, [T, ...]
    kl_probe = rec.kl[0, :, 0]  # [T]
    push = push_record(log, opts.push_step, payload, loaded.config.obs_dim)
    around = around_push(log, kl_probe, opts.push_step, opts.window)

    os.makedirs(out, exist_ok=True)
    uses_kl = setting.uses_likelihood
    name = f"{env_name} {opts.method}"
    plotting.plot_kl_curve(
        paths["kl_curve.png"],
        np.asarray(log.kl) if uses_kl else kl_probe,
        np.asarray(log.decision),
        np.asarray(log.alive, bool),
        future_threshold=rdm.future_threshold,
        scratch_threshold=rdm.scratch_threshold,
        title=f"{name}: seed {opts.seed}, push at step {opts.push_step}"
        + ("" if uses_kl else f" (KL of a probe; {opts.method} does not use it)"),
        markers=[(opts.push_step, f"push: qvel += {_payload_text(payload)}")],
    )
    clock.append(("plot", time.perf_counter()))
    if opts.video:
        fps = min(50.0, 1.0 / (float(eval_env.env.dt) * opts.video_every))
        render.write_video(episode_frames(eval_env.env, log, opts), paths["episode.gif"], fps)
    clock.append(("video", time.perf_counter()))

    cal_meta = from_config.calibration_meta(config, cal)
    if cal_meta is not None:
        cal_meta["n_kl"] = len(cal_meta.pop("kl"))
    timing = {k: t - clock[i][1] for i, (k, t) in enumerate(clock[1:])}
    result = {
        "env_name": env_name,
        "checkpoint": from_config.repo_path(opts.checkpoint),
        "checkpoint_step": loaded.meta["step"],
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
        "push": push,
        "totals": {
            **{k: v for k, v in record.items() if k not in ("setting", "seed", "episode")},
            "kl_probe_forwards": rec.probe_forwards,  # not in diffusion_steps (a probe)
            "calibration_forwards": cal.forwards if cal is not None and uses_kl else 0,
        },
        "around_push": around,
        "calibration": cal_meta,
        "flags": {
            **dataclasses.asdict(opts),
            "checkpoint": from_config.repo_path(opts.checkpoint),
            "out": from_config.repo_path(out),
        },
        "argv": from_config.repo_argv(argv),
        "files": {
            k: from_config.repo_path(p) for k, p in paths.items() if opts.video or k in FILES[:2]
        },
        "timing_s": {**timing, "total": clock[-1][1] - clock[0][1]},
        "wall_time_note": "totals.wall_time_s = timing_s.episode = compile + run (probe included)",
        "per_step": per_step_lists(log, kl_probe),
    }
    results_io.write_json(paths["episode.json"], result)
    logging.info(
        "%s: return %.1f (score %.1f), %d steps, push at %d %s; before / after: %s / %s. Wrote %s.",
        name,
        record["return"],
        record["normalized_score"],
        record["length"],
        opts.push_step,
        "fired" if push["fired"] else "never fired (the episode ended before)",
        around["before"],
        around["after"],
        out,
    )
    return result, log


def define_flags() -> None:
    """The script's flags (defined only when run as a script)."""
    d = EpisodeOptions()
    config_flags.DEFINE_config_file("config", DEFAULT_CONFIG, "Experiment config file.")
    flags.DEFINE_string("checkpoint", d.checkpoint, "Locomotion planner checkpoint.")
    flags.DEFINE_string("out", d.out, "Output folder (default results/<dataset>/intervention/<m>).")
    flags.DEFINE_string("method", d.method, f"Replanning method, one of {rp.METHODS}.")
    flags.DEFINE_integer("push_step", d.push_step, "The push follows this env step's physics.")
    flags.DEFINE_list(
        "push", [str(p) for p in d.push], "One float (qvel[0] += push) or nv floats (qvel +=)."
    )
    flags.DEFINE_float("epsilon", d.epsilon, "Random-action probability.")
    flags.DEFINE_integer("seed", d.seed, "Episode seed (key fold_in(PRNGKey(seed), 0)).")
    flags.DEFINE_integer("episode_length", d.episode_length, "T, env steps.")
    flags.DEFINE_bool("calibrate", d.calibrate, "Calibrate the RDM thresholds.")
    flags.DEFINE_string(
        "calibration_source", d.calibration_source, "'in_use' or 'fresh' (from_config.calibrate)."
    )
    flags.DEFINE_integer(
        "calibration_interval", d.calibration_interval, "In-use: scratch every k steps."
    )
    flags.DEFINE_integer("calibration_episodes", d.calibration_episodes, "In-use: episodes.")
    flags.DEFINE_integer("window", d.window, "Steps before / after the push counted.")
    flags.DEFINE_bool("video", d.video, "Write episode.gif.")
    flags.DEFINE_integer("video_every", d.video_every, "Render every k-th step.")
    flags.DEFINE_integer("video_width", d.video_width, "GIF width (pixels).")
    flags.DEFINE_integer("video_height", d.video_height, "GIF height (pixels).")
    flags.DEFINE_bool("overwrite", d.overwrite, "Replace an earlier run's files in --out.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    from_config.quiet_library_logs()
    f = flags.FLAGS
    names = [fld.name for fld in dataclasses.fields(EpisodeOptions)]
    values = {n: f[n].value for n in names}
    try:
        values["push"] = tuple(float(p) for p in values["push"])
    except ValueError as e:
        raise ValueError(f"--push={','.join(values['push'])}; expected floats: {e}") from e
    run_intervention(f.config, EpisodeOptions(**values), argv=sys.argv)


if __name__ == "__main__":
    define_flags()
    app.run(main)
