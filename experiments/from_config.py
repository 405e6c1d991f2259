"""An experiment config, made into the library's objects: the glue the scripts share.

Turns an `ml_collections` experiment config (`experiments/configs/`) into the library's frozen
dataclasses (`ModelConfig`, `SequenceConfig`, `TrainConfig`, `ReplanConfig`,
`protocol.CalibrationPlan`) and into the objects they make: a checkpoint with its evaluation
env (`load_for_eval`), a calibration (`calibrate`). Results folders and their metadata are
`results_folder`; the command line's log filter is `quiet_logs`. Everything else lives in
`rdm_jax`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import ml_collections
from absl import logging

from rdm_jax import (
    calibration,
    evaluation,
    protocol,
    rollout,
    scheduler,
    training,
)
from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import replan as rp
from rdm_jax.data import SequenceConfig
from rdm_jax.enums import CalibrationSource, Condition, RunnerMode, parse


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


def load_for_eval(
    config: ml_collections.ConfigDict, checkpoint: str, allow_unverified: bool = False
):
    """Loads a checkpoint and builds its evaluation env.

    The env is `config.eval.env_name` if set, else the checkpoint's env; a checkpoint of
    another env than `config.env_name` is refused unless `config.eval.env_name` names the
    env explicitly (conflicting config and checkpoint). `allow_unverified` loads a
    checkpoint without its SHA256SUMS (`--allow_unverified`); otherwise such a checkpoint is
    refused (`integrity.UnverifiedError`). `config.replan.n_scratch` must equal the
    checkpoint's N (ValueError otherwise): a chain started below N from pure noise is not a
    plan from scratch.

    Returns:
      (Checkpoint, evaluation.EvalEnv).
    """
    loaded = ckpt.load_checkpoint(checkpoint, allow_unverified=allow_unverified)
    if config.eval.get("matmul_dtype"):  # A run-time choice: the weights stay as saved.
        mc = dataclasses.replace(loaded.config, matmul_dtype=config.eval.matmul_dtype)
        loaded = loaded._replace(config=mc)
    mc = loaded.config
    n_s = config.replan.n_scratch
    if n_s != mc.n_diffusion_steps:
        raise ValueError(
            f"config.replan.n_scratch={n_s} but the checkpoint at {checkpoint!r} was trained "
            f"with N={mc.n_diffusion_steps} diffusion steps; a plan from scratch must start at "
            f"step N. Set --config.replan.n_scratch={mc.n_diffusion_steps} (and scale N_f, N_p "
            "and the likelihood steps I with it), or keep N and sample fewer steps with "
            "--config.replan.sampler=ddim --config.replan.sample_steps=S."
        )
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


def calibration_plan(config: ml_collections.ConfigDict) -> protocol.CalibrationPlan:
    """`protocol.CalibrationPlan` from `config.eval`'s calibration fields.

    `config.eval.calibration_source` is "fresh" where the config has none.

    Raises:
      ValueError: an unknown calibration source (the message lists the sources).
    """
    e = config.eval
    return protocol.CalibrationPlan(
        source=parse(CalibrationSource, e.get("calibration_source", "fresh"), "calibration_source"),
        seed=e.calibration_seed,
        states=e.calibration_states,
        episodes=e.get("calibration_episodes", 8),
        interval=int(e.get("calibration_interval", 0)),
        future_quantile=e.future_quantile,
        scratch_quantile=e.scratch_quantile,
        scratch_margin=e.scratch_margin,
    )


def calibrate(
    config: ml_collections.ConfigDict, loaded, eval_env, seeds
) -> calibration.Calibration:
    """`protocol.calibrate` with `config`'s RDM settings, calibration plan and controller."""
    return protocol.calibrate(
        loaded,
        eval_env,
        replan_config(config, "rdm"),
        calibration_plan(config),
        seeds,
        controller=controller(config),
    )
