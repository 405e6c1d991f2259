"""Trains a planner on a D4RL-layout dataset and writes orbax checkpoints to the workdir.

  python -m experiments.train --config=experiments/configs/maze2d.py \
      --config.dataset=data/maze2d-umaze.hdf5 --workdir=workdir/maze2d-umaze

Resumes from the latest checkpoint in `--workdir` (exactly: batches and noise depend only on
the step). A workdir holding a checkpoint of another model, dataset, windowing or optimizer
config is refused unless `--overwrite`, which deletes `<workdir>/checkpoints/` and starts over
(results under `<workdir>/eval/` are left alone). Raising `--config.train.num_steps` and
resuming continues a finished run. A checkpoint without its SHA256SUMS (resumed, `--init_from`
or exported) is refused unless `--allow_unverified`; a dataset that differs from its card
(`<file>.card.json`: size, SHA-256) is refused by name before it is opened. One run per
workdir: a second run into a workdir that another process is training into is refused
(`WorkdirBusyError`, naming the holder's pid).

TensorBoard summaries (`train/loss`, its parts, `grad_norm`, `learning_rate`, `ema_decay`,
`steps_per_s` at every log point) go to `<workdir>/tensorboard/` unless `--tensorboard=False`;
a resumed run's file hides what an earlier one logged past the resumed step.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import from_config, quiet_logs
from rdm_jax import checkpoint as ckpt
from rdm_jax import envs, summaries, training
from rdm_jax import model as model_lib
from rdm_jax.data import load_d4rl, make_sequence_dataset, maze_segments
from rdm_jax.enums import Segmentation

# TrainConfig fields that may change between a run and its resumption.
_RESUMABLE = ("num_steps", "log_every", "save_every", "steps_per_call", "keep_period")
# The file a training run holds an exclusive lock on, in its workdir.
LOCK_FILE = ".train.lock"


class WorkdirBusyError(RuntimeError):
    """Another process is training into the same workdir."""


@contextlib.contextmanager
def workdir_lock(workdir: str) -> Iterator[None]:
    """Holds an exclusive `flock` on `<workdir>/.train.lock` (the folder is made if missing).

    The kernel drops the lock when the holder exits, however it exits, so a crashed run
    leaves no stale lock; the file keeps the last holder's pid for the message.

    Raises:
      WorkdirBusyError: another process (or another open of the file) holds the lock.
    """
    os.makedirs(workdir, exist_ok=True)
    path = os.path.join(workdir, LOCK_FILE)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise WorkdirBusyError(
                f"{workdir!r} is in use by another training run (pid {holder}, lock {path}); "
                "expected one run per workdir: wait for it, or use another --workdir."
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _check_resumable(workdir: str, mc, tc, extra: dict[str, Any]) -> None:
    """Raises ValueError if the workdir's checkpoint was made with another config."""
    ckpt.check_workdir_config(workdir, mc)
    meta = ckpt.read_meta(workdir)
    saved_tc = {k: v for k, v in meta["train_config"].items() if k not in _RESUMABLE}
    want_tc = {k: v for k, v in tc.to_dict().items() if k not in _RESUMABLE}
    diffs = {k: (saved_tc.get(k), v) for k, v in want_tc.items() if saved_tc.get(k) != v}
    saved_extra = meta.get("extra", {})
    for k in ("dataset", "sequence_config"):
        if saved_extra.get(k) != extra[k]:
            diffs[k] = (saved_extra.get(k), extra[k])
    if diffs:
        detail = "; ".join(f"{k}: saved {a!r} vs requested {b!r}" for k, (a, b) in diffs.items())
        raise ValueError(
            f"{workdir!r} holds a checkpoint of another config ({detail}). Use another "
            "--workdir, or --overwrite to replace it."
        )


def train(
    config: ml_collections.ConfigDict,
    workdir: str,
    overwrite: bool = False,
    max_wall_s: float | None = None,
    init_from: str | None = None,
    tensorboard: bool = True,
    allow_unverified: bool = False,
) -> training.TrainState:
    """Dataset → normalizers and windows → train (resuming) → checkpoints in `workdir`.

    One run per workdir: the run holds `workdir_lock(workdir)` from its first look at the
    workdir to its last write; invalid input is refused before the workdir is made.

    `max_wall_s` stops training (and saves) at the first log point past that many seconds;
    rerunning the same command resumes exactly. `init_from` (an exported planner or a
    workdir of the same model config) warm-starts an empty workdir: params = EMA = its
    weights, the step count continues from its step, and Adam starts fresh (exports carry
    no optimizer state), so this is a continuation, not an exact resume. `tensorboard`
    writes summaries to `<workdir>/tensorboard/` (`rdm_jax.summaries`). `allow_unverified`
    resumes from / warm-starts with a checkpoint that has no SHA256SUMS (refused otherwise).

    Raises:
      ValueError: no dataset configured, unknown env, or a workdir of another config.
      WorkdirBusyError: another process is training into `workdir`.
      FileNotFoundError: the dataset file does not exist.
      data.DatasetMismatchError: the dataset file differs from its card (size or SHA-256).
      ValueError: `init_from` holds a different model config.
      integrity.UnverifiedError: the checkpoint resumed or warm-started from has no
        SHA256SUMS and not `allow_unverified`.
    """
    if not config.dataset:
        raise ValueError(
            "config.dataset is empty; expected a D4RL-layout HDF5 file, e.g. "
            "--config.dataset=data/maze2d-umaze.hdf5 (experiments/make_dataset.py writes one)."
        )
    env = envs.make(config.env_name)  # ValueError if unknown.
    data = load_d4rl(config.dataset, obs_dim=env.observation_size, act_dim=env.action_size)
    seq = from_config.sequence_config(config)
    if seq.segmentation == Segmentation.EVAL_GOAL:
        data = maze_segments.segment_at_eval_goal(data, config.env_name)
    mc = from_config.model_config(config, data.obs_dim, data.act_dim)
    tc = from_config.train_config(config)
    extra = {
        "dataset": os.path.abspath(config.dataset),
        "dataset_transitions": data.num_transitions,
        "dataset_metadata": {k: v for k, v in data.metadata.items()},
        "sequence_config": seq.to_dict(),  # JSON form: compared with the saved one
    }
    with workdir_lock(workdir):  # Nothing above touches the workdir.
        if ckpt.latest_step(workdir) is not None:
            if overwrite:
                root = os.path.join(workdir, ckpt.CHECKPOINT_SUBDIR)
                logging.warning("--overwrite: deleting %s and training from scratch.", root)
                shutil.rmtree(root)
            else:
                extra_cmp = {k: extra[k] for k in ("dataset", "sequence_config")}
                _check_resumable(workdir, mc, tc, extra_cmp)
        dataset = make_sequence_dataset(data, seq)
        logging.info(
            "Dataset %s: %d transitions, %d windows of H=%d.",
            config.dataset,
            data.num_transitions,
            dataset.num_windows,
            seq.horizon,
        )
        planner = model_lib.build_model(mc)
        step_fn = training.make_train_step(planner, tc)
        state = training.init_train_state(mc, tc)
        if ckpt.latest_step(workdir) is not None:
            state, meta = ckpt.restore_train_state(
                workdir, state, allow_unverified=allow_unverified
            )
            logging.info("Resuming from step %d of %s.", meta["step"], workdir)
        elif init_from:
            state = _warm_start(state, init_from, mc, allow_unverified)
        if int(state.step) >= tc.num_steps:
            logging.info(
                "Already trained to step %d >= num_steps=%d.", int(state.step), tc.num_steps
            )
            return state
        normalizers = {"observations": dataset.obs_normalizer, "actions": dataset.act_normalizer}

        def save(s):
            path = ckpt.save_checkpoint(
                workdir, s, model_config=mc, train_config=tc, normalizers=normalizers, extra=extra
            )
            logging.info("Saved %s", path)

        with open(os.path.join(workdir, "config.json"), "w") as f:
            f.write(config.to_json_best_effort(indent=2) + "\n")
        writer = summary_fn = None
        if tensorboard:
            logdir = os.path.join(workdir, summaries.TENSORBOARD_SUBDIR)
            writer = summaries.make_writer(logdir, purge_step=int(state.step))
            summary_fn = summaries.make_train_summary_fn(writer, tc, mc.use_inverse_dynamics)
        try:
            state, history = training.run_training(
                step_fn,
                state,
                dataset,
                tc.num_steps,
                log_every=tc.log_every,
                save_every=tc.save_every,
                save_fn=save,
                max_wall_s=max_wall_s,
                steps_per_call=tc.steps_per_call,
                summary_fn=summary_fn,
            )
        finally:
            if writer is not None:
                writer.close()
        _append_history(os.path.join(workdir, "train_history.json"), history)
        return state


def _warm_start(
    state: training.TrainState,
    init_from: str,
    mc: model_lib.ModelConfig,
    allow_unverified: bool = False,
) -> training.TrainState:
    """`state` with params = EMA = the weights of `init_from` and its step (fresh Adam)."""
    loaded = ckpt.load_checkpoint(init_from, allow_unverified=allow_unverified)
    if loaded.config != mc:
        raise ValueError(
            f"--init_from={init_from} has model config {loaded.config}; expected {mc}."
        )
    params = jax.tree.map(jnp.asarray, loaded.params)
    logging.info("Warm start from step %d of %s (fresh Adam).", loaded.meta["step"], init_from)
    return state.replace(
        step=jnp.asarray(loaded.meta["step"], jnp.int32),
        params=params,
        ema_params=jax.tree.map(jnp.copy, params),
    )


def _append_history(path: str, history: list[dict[str, float]]) -> None:
    """Appends this run's logged metrics to `path`, replacing rows from a re-trained range."""
    old = []
    if os.path.isfile(path):
        with open(path) as f:
            old = json.load(f)
    first = min((h["step"] for h in history), default=None)
    kept = [h for h in old if first is None or h["step"] < first]
    with open(path, "w") as f:
        json.dump(kept + history, f, indent=1)


def define_flags() -> None:
    """The script's flags (defined only when run as a script, so `train` stays importable)."""
    config_flags.DEFINE_config_file("config", None, "Experiment config file.")
    flags.DEFINE_string("workdir", None, "Folder for checkpoints and results.")
    flags.DEFINE_bool(
        "overwrite", False, "Delete the workdir's checkpoints (of any config) and start over."
    )
    flags.DEFINE_float(
        "max_wall_s", None, "Stop (and save) after this many seconds; rerun to resume."
    )
    flags.DEFINE_string(
        "export_dir", None, "After training, write a parameters-only planner export here."
    )
    flags.DEFINE_enum(
        "export_dtype", "float16", list(ckpt.EXPORT_DTYPES), "Weight dtype of the export."
    )
    flags.DEFINE_string(
        "init_from",
        None,
        "Warm-start an empty workdir from this export / workdir (same model; fresh Adam).",
    )
    flags.DEFINE_bool("tensorboard", True, "Write TensorBoard summaries to <workdir>/tensorboard/.")
    flags.DEFINE_bool(
        "allow_unverified",
        False,
        "Resume from / warm-start with / export a checkpoint without SHA256SUMS (its bytes "
        "cannot be verified); refused otherwise.",
    )
    flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    quiet_logs.quiet_library_logs()
    f = flags.FLAGS
    unverified = f.allow_unverified
    train(f.config, f.workdir, f.overwrite, f.max_wall_s, f.init_from, f.tensorboard, unverified)
    if f.export_dir:
        path = ckpt.export_planner(
            f.workdir, f.export_dir, dtype=f.export_dtype, allow_unverified=unverified
        )
        logging.info("Exported the planner to %s", path)


if __name__ == "__main__":
    define_flags()
    app.run(main)
