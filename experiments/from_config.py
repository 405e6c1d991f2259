"""An experiment config, made into the library's objects: the glue the scripts share.

Turns an `ml_collections` experiment config (`experiments/configs/`) into the library's frozen
dataclasses (`ModelConfig`, `SequenceConfig`, `TrainConfig`, `ReplanConfig`) and holds the
few steps that several scripts share: loading a checkpoint with its evaluation env,
calibrating RDM thresholds, results folders and their metadata. Everything else lives in
`rdm_jax`.
"""

from __future__ import annotations

import dataclasses
import logging as py_logging
import os
from collections.abc import Sequence
from typing import Any

import jax
import ml_collections
from absl import logging

from rdm_jax import calibration, evaluation, provenance, results_io, rollout, scheduler, training
from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.data import SequenceConfig
from rdm_jax.enums import CalibrationSource, Condition, RunnerMode, parse

EVAL_SUBDIR = "eval"
SWEEP_SUBDIR = "sweep"
_CHATTY = ("/orbax/", "/mjx/_src/io.py")  # INFO logs that drown the progress lines.


class _DropChattyInfo(py_logging.Filter):
    def filter(self, record: py_logging.LogRecord) -> bool:
        chatty = any(p in record.pathname for p in _CHATTY)
        return record.levelno >= py_logging.WARNING or not chatty


def quiet_library_logs() -> None:
    """Hides INFO logs of checkpointing internals (warnings and errors still show)."""
    handler = logging.get_absl_handler()
    if not any(isinstance(f, _DropChattyInfo) for f in handler.filters):
        handler.addFilter(_DropChattyInfo())


def _dict(c: Any) -> dict[str, Any]:
    return c.to_dict() if isinstance(c, ml_collections.ConfigDict) else dict(c)


def _known(cls, d: dict[str, Any], where: str) -> dict[str, Any]:
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(
            f"config.{where} has unknown keys {unknown}; expected a subset of {sorted(fields)}."
        )
    return d


def model_config(config: ml_collections.ConfigDict, obs_dim: int, act_dim: int):
    """`ModelConfig` from `config.model` plus the env name and dims."""
    d = _known(model_lib.ModelConfig, _dict(config.model), "model")
    return model_lib.ModelConfig(env_name=config.env_name, obs_dim=obs_dim, act_dim=act_dim, **d)


def sequence_config(config: ml_collections.ConfigDict) -> SequenceConfig:
    """`SequenceConfig` from `config.data`; horizon, actions and goal come from `config.model`."""
    d = _known(SequenceConfig, _dict(config.data), "data")
    return SequenceConfig(
        horizon=config.model.horizon,
        include_actions=config.model.include_actions,
        goal_conditioned=parse(Condition, config.model.condition, "condition") is Condition.GOAL,
        **d,
    )


def train_config(config: ml_collections.ConfigDict) -> training.TrainConfig:
    """`TrainConfig` from `config.train`."""
    return training.TrainConfig(**_known(training.TrainConfig, _dict(config.train), "train"))


def controller(config: ml_collections.ConfigDict) -> str | None:
    """`config.eval.controller` for `planner.make_planner`: "" (the model's own) becomes None."""
    return config.eval.controller or None


def scheduler_options(config: ml_collections.ConfigDict) -> dict[str, int] | None:
    """`config.eval`'s `slots`, `env_slots`, `min_rows` for `evaluation.evaluate` (0 = the
    scheduler's default, dropped); None unless `config.eval.mode` is "scheduler".

    Raises:
      ValueError: a negative option, or a nonzero one with another mode (the message names
        it).
    """
    e = config.eval
    options = {k: int(e.get(k, 0)) for k in scheduler.OPTIONS}
    for k, v in options.items():
        if v < 0:
            raise ValueError(f"eval.{k} must be >= 0 (0 = the scheduler's default); got {v}.")
        if v and rollout.runner_mode(e.mode) is not RunnerMode.SCHEDULER:
            raise ValueError(f"eval.{k}={v} needs eval.mode='scheduler'; got {e.mode!r}.")
    if rollout.runner_mode(e.mode) is not RunnerMode.SCHEDULER:
        return None
    return {k: v for k, v in options.items() if v}


def replan_config(config: ml_collections.ConfigDict, method: str, **overrides) -> rp.ReplanConfig:
    """`ReplanConfig` of `method`: `config.replan`, then `config.methods[method]`, then overrides.

    Raises:
      ValueError: unknown method (the message lists `replan.METHODS`).
    """
    if method not in rp.METHODS:
        raise ValueError(f"Unknown replanning method {method!r}; expected one of {rp.METHODS}.")
    d = _known(rp.ReplanConfig, _dict(config.replan), "replan")
    methods = _dict(config.methods) if "methods" in config else {}
    d.update(_known(rp.ReplanConfig, dict(methods.get(method, {})), f"methods.{method}"))
    d.update(overrides)
    d["method"] = method
    return rp.ReplanConfig(**d)


def results_dir(workdir: str, subdir: str, name: str) -> str:
    """`<workdir>/<subdir>/<name>`; `name` must be a plain folder name."""
    if not name or os.sep in name or name in (".", ".."):
        raise ValueError(f"--name={name!r}; expected a plain folder name such as 'eval'.")
    return os.path.join(workdir, subdir, name)


def refuse_existing_results(out_dir: str, overwrite: bool) -> None:
    """Raises FileExistsError before any work if `out_dir` holds results and not `overwrite`."""
    if overwrite:
        return
    if any(os.path.exists(os.path.join(out_dir, f)) for f in results_io.RESULT_FILES):
        raise FileExistsError(
            f"{out_dir!r} already holds results; pass --overwrite to replace them or choose "
            "another --name."
        )


def load_for_eval(
    config: ml_collections.ConfigDict, checkpoint: str, allow_unverified: bool = False
):
    """Loads a checkpoint and builds its evaluation env.

    The env is `config.eval.env_name` if set, else the checkpoint's env; a checkpoint of
    another env than `config.env_name` is refused unless `config.eval.env_name` names the
    env explicitly (conflicting config and checkpoint). `allow_unverified` loads a
    checkpoint without its SHA256SUMS (`--allow_unverified`); otherwise such a checkpoint is
    refused (`integrity.UnverifiedError`).

    Returns:
      (Checkpoint, evaluation.EvalEnv).
    """
    loaded = ckpt.load_checkpoint(checkpoint, allow_unverified=allow_unverified)
    if config.eval.get("matmul_dtype"):  # A run-time choice: the weights stay as saved.
        mc = dataclasses.replace(loaded.config, matmul_dtype=config.eval.matmul_dtype)
        loaded = loaded._replace(config=mc)
    mc = loaded.config
    env_name = config.eval.env_name or mc.env_name
    if not config.eval.env_name and config.env_name and config.env_name != mc.env_name:
        raise ValueError(
            f"The checkpoint at {checkpoint!r} plans for env {mc.env_name!r} but the config "
            f"says env_name={config.env_name!r}; use the matching config, or set "
            "--config.eval.env_name to evaluate it on another env on purpose."
        )
    eval_env = evaluation.make_eval_env(
        env_name,
        epsilon=config.eval.epsilon,
        disturbance=config.eval.get("disturbance", "none"),
        push_prob=config.eval.get("push_prob", 0.0),
        push_scale=config.eval.get("push_scale", 0.0),
        episode_length=config.eval.episode_length or None,
        goal_conditioned=Condition(mc.condition) is Condition.GOAL,
        **_dict(config.get("env_kwargs", {})),
    )
    logging.info(
        "Loaded %s (step %d, env %s, H=%d, N=%d); evaluating on %s for %d steps.",
        checkpoint,
        loaded.meta["step"],
        mc.env_name,
        mc.horizon,
        mc.n_diffusion_steps,
        env_name,
        eval_env.episode_length,
    )
    return loaded, eval_env


CALIBRATION_SOURCES = tuple(m.value for m in CalibrationSource)


def calibrate(
    config: ml_collections.ConfigDict, loaded, eval_env, seeds
) -> calibration.Calibration:
    """RDM thresholds from `config.eval`'s calibration settings (keys disjoint from `seeds`).

    `config.eval.calibration_source` (default "fresh" where the config has none):
    "fresh" = KL of fresh plans from `calibration_states` env resets; "in_use" = KL of the
    plans in use at every step of `calibration_episodes` episodes in the evaluation env
    (its ε included), in the RDM config's `kl_context`, that replan from scratch every
    `calibration_interval` steps (0: open loop, so plan ages up to H − 1).
    """
    e = config.eval
    settings_lib.check_disjoint_seeds(seeds, e.calibration_seed)
    source = parse(CalibrationSource, e.get("calibration_source", "fresh"), "calibration_source")
    quantiles = dict(
        future_quantile=e.future_quantile,
        scratch_quantile=e.scratch_quantile,
        scratch_margin=e.scratch_margin,
    )
    if source is CalibrationSource.IN_USE:
        keys, _ = evaluation.episode_keys((e.calibration_seed,), e.get("calibration_episodes", 8))
        base = replan_config(config, "rdm")
        interval = int(e.get("calibration_interval", 0))
        episodes = dataclasses.replace(base, method="diffuser", scratch_interval=interval)
        cal = calibration.calibrate_in_use(
            loaded,
            base,
            eval_env,
            keys,
            episodes=episodes,
            controller=controller(config),
            **quantiles,
        )
    else:
        start_key, plan_key = jax.random.split(jax.random.PRNGKey(e.calibration_seed))
        obs, goals = calibration.calibration_starts(eval_env, start_key, e.calibration_states)
        cal = calibration.calibrate_thresholds(
            loaded,
            replan_config(config, "rdm"),
            obs,
            plan_key,
            goals,
            controller=controller(config),
            **quantiles,
        )
    logging.info(
        "Calibrated RDM thresholds from %d %s KL values (seed %d, %d forwards): future %.4g "
        "(q%.3g), scratch %.4g (q%.3g × %.3g).",
        len(cal.kl),
        cal.source,
        e.calibration_seed,
        cal.forwards,
        cal.future_threshold,
        e.future_quantile,
        cal.scratch_threshold,
        e.scratch_quantile,
        e.scratch_margin,
    )
    return cal


def calibration_meta(config: ml_collections.ConfigDict, cal) -> dict[str, Any] | None:
    """JSON-able record of a calibration (None if none ran)."""
    if cal is None:
        return None
    e = config.eval
    return {
        "source": cal.source,
        "forwards": cal.forwards,  # per-sample denoiser forwards, spent once
        "seed": e.calibration_seed,
        "states": e.calibration_states if cal.source == CalibrationSource.FRESH else None,
        "episodes": e.get("calibration_episodes")
        if cal.source == CalibrationSource.IN_USE
        else None,
        "interval": e.get("calibration_interval", 0)
        if cal.source == CalibrationSource.IN_USE
        else None,
        "future_quantile": e.future_quantile,
        "scratch_quantile": e.scratch_quantile,
        "scratch_margin": e.scratch_margin,
        "future_threshold": cal.future_threshold,
        "scratch_threshold": cal.scratch_threshold,
        "kl": [float(v) for v in cal.kl],
    }


def calibration_forwards(settings: dict[str, rp.ReplanConfig], cal) -> dict[str, int]:
    """Per setting label: the calibration forwards its thresholds cost (0 if none used).

    Recorded once per setting in meta.json (not per episode): a calibrated setting is
    charged the whole calibration once, however many episodes it then runs.
    """
    used = cal is not None
    return {k: cal.forwards if used and c.uses_likelihood else 0 for k, c in settings.items()}


REPO_ROOT = provenance.REPO_ROOT


def repo_path(path: str) -> str:
    """`path` relative to the repository root when it lies inside it, else as given.

    Results files record repository-relative paths, never one machine's absolute paths
    (`provenance.repo_path`).
    """
    return provenance.repo_path(path)


def repo_argv(argv: Sequence[str]) -> list[str]:
    """A command line with the paths inside the repository made repository-relative."""
    return provenance.repo_argv(argv)


def push_meta(config: ml_collections.ConfigDict) -> dict[str, float] | None:
    """{"prob", "scale"} of the evaluation's random pushes, or None without pushes."""
    prob = float(config.eval.get("push_prob", 0.0))
    scale = float(config.eval.get("push_scale", 0.0))
    return {"prob": prob, "scale": scale} if prob or scale else None


def eval_meta(config, checkpoint: str, loaded, eval_env, seeds, cal) -> dict[str, Any]:
    """The meta.json fields shared by evaluate and sweep."""
    return {
        "checkpoint": repo_path(checkpoint),
        "checkpoint_step": loaded.meta["step"],
        "model_config": loaded.config.to_dict(),
        "env_name": eval_env.name,
        "episode_length": eval_env.episode_length,
        "epsilon": config.eval.epsilon,
        "disturbance": config.eval.get("disturbance", "none"),
        "push": push_meta(config),
        "seeds": list(seeds),
        "episodes_per_seed": config.eval.episodes_per_seed,
        "first_episode": config.eval.get("first_episode", 0),
        "mode": config.eval.mode,
        "calibration": calibration_meta(config, cal),
        "config": config.to_dict(),
        "wall_time_note": "wall_time_s = time of the batched call / its episodes (no compile)",
    }
