"""Evaluates a checkpoint: methods × seeds × episodes → JSON/CSV results and a summary table.

  python -m experiments.evaluate --config=experiments/configs/maze2d.py \
      --workdir=workdir/maze2d-umaze [--checkpoint=PATH] [--name=eval] [--overwrite] \
      [--allow_unverified]

Writes `<workdir>/eval/<name>/`: episodes.{json,csv} (one row per episode), summary.{json,csv}
(mean ± SE over seeds per method), meta.json (checkpoint, settings, calibration, timing, and
the command, git commit, versions and machine: `rdm_jax.provenance`) and
logs/<setting>.npz (per-step logs for `experiments/plot.py`) and, unless `--tensorboard=False`,
tensorboard/ (per setting score, return, diffusion steps and replans, a KL histogram;
`rdm_jax.summaries`). RDM/RPDM thresholds are
calibrated first when `config.eval.calibrate` (on `calibration_seed`, which must not be an
evaluation seed). Existing results are never replaced without `--overwrite`. A checkpoint
without its SHA256SUMS is refused unless `--allow_unverified`. `python -m
experiments.reproduce <results>` reruns the recorded command and compares.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence

import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import from_config
from rdm_jax import evaluation, results_io, summaries


def run_evaluation(
    config: ml_collections.ConfigDict,
    workdir: str,
    checkpoint: str = "",
    name: str = "eval",
    overwrite: bool = False,
    tensorboard: bool = True,
    argv: Sequence[str] | None = None,
    allow_unverified: bool = False,
):
    """Calibrates (optionally), evaluates `config.eval.methods`, writes and prints results.

    `tensorboard` also writes `<results>/tensorboard/` (`summaries.write_eval_summaries`).
    `argv` is the command recorded in meta.json (`sys.argv`-style; None: called from
    Python). `allow_unverified` loads a checkpoint without SHA256SUMS.

    Returns:
      (EvalResult, summary rows, results folder).
    """
    e = config.eval
    out_dir = from_config.results_dir(workdir, from_config.EVAL_SUBDIR, name)
    from_config.refuse_existing_results(out_dir, overwrite)
    if not e.methods:
        raise ValueError("config.eval.methods is empty; expected e.g. ('rdm', 'dd', 'diffuser').")
    settings = [from_config.replan_config(config, m) for m in e.methods]  # validates names
    loaded, eval_env = from_config.load_for_eval(config, checkpoint or workdir, allow_unverified)
    cal = None
    if e.calibrate and any(s.uses_likelihood for s in settings):
        cal = from_config.calibrate(config, loaded, eval_env, e.seeds)
        settings = [
            dataclasses.replace(
                s, future_threshold=cal.future_threshold, scratch_threshold=cal.scratch_threshold
            )
            if s.uses_likelihood
            else s
            for s in settings
        ]
    return write_evaluation(
        config,
        checkpoint or workdir,
        loaded,
        eval_env,
        settings,
        e.seeds,
        e.episodes_per_seed,
        cal,
        out_dir,
        log_plans=e.log_plans,
        first_episode=e.get("first_episode", 0),
        overwrite=overwrite,
        tensorboard=tensorboard,
        argv=argv,
    )


def write_evaluation(
    config: ml_collections.ConfigDict,
    checkpoint: str,
    loaded,
    eval_env,
    settings: Sequence,
    seeds: Sequence[int],
    episodes_per_seed: int,
    cal,
    out_dir: str,
    *,
    log_plans: bool,
    first_episode: int = 0,
    extra_meta: dict | None = None,
    overwrite: bool = False,
    tensorboard: bool = True,
    argv: Sequence[str] | None = None,
):
    """Runs `settings` × seeds × episodes, writes `out_dir` and prints the summary table.

    The shared tail of `run_evaluation` (one setting per method) and `sweep.run_sweep` (a
    grid of settings): `evaluation.evaluate` with `config.eval`'s runner options, then
    meta.json (`from_config.eval_meta` plus `extra_meta` and the calibration's forwards),
    the episode and summary files, and TensorBoard summaries when `tensorboard`.

    Returns:
      (EvalResult, summary rows, out_dir).
    """
    e = config.eval
    result = evaluation.evaluate(
        loaded,
        settings,
        eval_env,
        seeds,
        episodes_per_seed,
        mode=e.mode,
        batch_size=e.batch_size,
        log_plans=log_plans,
        plan_episodes=e.plan_episodes,
        controller=from_config.controller(config),
        scheduler_options=from_config.scheduler_options(config),
        first_episode=first_episode,
    )
    meta = from_config.eval_meta(config, checkpoint, loaded, eval_env, seeds, cal)
    meta.update(extra_meta or {})
    meta["calibration_forwards"] = from_config.calibration_forwards(result.settings, cal)
    rows = results_io.write_results(out_dir, result, meta, overwrite=overwrite, argv=argv)
    if tensorboard:
        summaries.write_eval_summaries(out_dir, rows, result.logs)
    table = results_io.format_table(rows)
    logging.info("Results written to %s", out_dir)
    print(table, flush=True)
    return result, rows, out_dir


def define_flags(name: str = "eval", subdir: str = "eval") -> None:
    """The flags of evaluate.py and sweep.py (defined only when run as a script)."""
    config_flags.DEFINE_config_file("config", None, "Experiment config file.")
    flags.DEFINE_string("workdir", None, f"Training workdir; results go to <workdir>/{subdir}.")
    flags.DEFINE_string(
        "checkpoint",
        "",
        "Checkpoint (workdir, checkpoints/ folder or exported planner); default: --workdir.",
    )
    flags.DEFINE_string("name", name, f"Results folder name under <workdir>/{subdir}/.")
    flags.DEFINE_bool("overwrite", False, "Replace existing results of --name.")
    flags.DEFINE_bool(
        "tensorboard", True, "Also write TensorBoard summaries to <results>/tensorboard/."
    )
    define_allow_unverified()
    flags.mark_flags_as_required(["config", "workdir"])


def define_allow_unverified() -> None:
    """`--allow_unverified`: load a checkpoint that has no SHA256SUMS (refused otherwise)."""
    flags.DEFINE_bool(
        "allow_unverified",
        False,
        "Load a checkpoint without SHA256SUMS (its bytes cannot be verified); refused otherwise.",
    )


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    from_config.quiet_library_logs()
    f = flags.FLAGS
    run_evaluation(
        f.config,
        f.workdir,
        f.checkpoint,
        f.name,
        f.overwrite,
        f.tensorboard,
        argv=sys.argv,
        allow_unverified=f.allow_unverified,
    )


if __name__ == "__main__":
    define_flags()
    app.run(main)
