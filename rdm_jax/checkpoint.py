"""Orbax checkpoints of planners: save, resume, load for planning, export for shipping.

Layout (`<workdir>/checkpoints/<step>/`, written by `orbax.checkpoint.CheckpointManager`):

* `state/` — the TrainState (params, EMA params, optimizer state, step); exported
  (shipped) checkpoints hold `params/` (the EMA parameters only) instead.
* `normalizers/` — the arrays of the fitted normalizers.
* `meta/` — JSON: format tag, package version, ModelConfig, TrainConfig, normalizer kinds
  and any extra fields (dataset name, env physics, ...).
* `SHA256SUMS` — the SHA-256 of every file of the step (`integrity`), written after the
  save and verified by `load_checkpoint` / `restore_train_state` (a damaged file is refused
  with an error naming it; a step without the file is refused too, unless the caller passes
  `allow_unverified=True`: `integrity.UnverifiedError`).

A checkpoint alone is enough to rebuild the planner (`load_checkpoint`).
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization

import rdm_jax
from rdm_jax import integrity, training
from rdm_jax import model as model_lib
from rdm_jax.data import normalizers as norm_lib

FORMAT = "rdm_jax.planner/v1"
CHECKPOINT_SUBDIR = "checkpoints"


def checkpoint_root(path: str) -> str:
    """The folder holding step folders: `path/checkpoints` if it exists, else `path`."""
    sub = os.path.join(path, CHECKPOINT_SUBDIR)
    return sub if os.path.isdir(sub) else path


def _manager(
    root: str, create: bool = False, max_to_keep: int | None = 3, keep_period: int | None = None
):
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        keep_period=keep_period or None,
        create=create,
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(os.path.abspath(root), options=options)


def _split_normalizers(normalizers: dict[str, Any]) -> tuple[dict, dict]:
    kinds, arrays = {}, {}
    for name, norm in normalizers.items():
        d = norm.to_dict()
        kinds[name] = {k: v for k, v in d.items() if not isinstance(v, np.ndarray | list)}
        arrays[name] = {k: np.asarray(v) for k, v in d.items() if isinstance(v, np.ndarray | list)}
    return kinds, arrays


def save_checkpoint(
    workdir: str,
    state: training.TrainState,
    *,
    model_config: model_lib.ModelConfig,
    train_config: training.TrainConfig,
    normalizers: dict[str, Any],
    extra: dict[str, Any] | None = None,
    max_to_keep: int | None = 3,
) -> str:
    """Saves `state` at its step under `<workdir>/checkpoints/`.

    Args:
      normalizers: name ("observations", "actions", ...) → fitted normalizer.
      extra: JSON-serializable fields stored in the meta (dataset, physics, ...).

    Returns:
      The step folder written.
    """
    root = os.path.join(workdir, CHECKPOINT_SUBDIR)
    kinds, arrays = _split_normalizers(normalizers)
    meta = {
        "format": FORMAT,
        "version": rdm_jax.__version__,
        "model_config": model_config.to_dict(),
        "train_config": train_config.to_dict(),
        "normalizers": kinds,
        "extra": extra or {},
        "kind": "train_state",
    }
    step = int(state.step)
    keep = train_config.keep_period
    with _manager(root, create=True, max_to_keep=max_to_keep, keep_period=keep) as mgr:
        mgr.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(serialization.to_state_dict(state)),
                normalizers=ocp.args.StandardSave(arrays),
                meta=ocp.args.JsonSave(meta),
            ),
            force=True,
        )
        mgr.wait_until_finished()
    step_dir = os.path.join(root, str(step))
    integrity.write_folder_sums(step_dir)
    return step_dir


def latest_step(path: str) -> int | None:
    """The newest complete step under `path` (a workdir or checkpoints folder), or None."""
    root = checkpoint_root(path)
    if not os.path.isdir(root):
        return None
    with _manager(root) as mgr:
        return mgr.latest_step()


# Planners trained and evaluated here that left the package tree to keep it small: name ->
# a commit whose tree holds rdm_jax/checkpoints/<name> (restore with `git checkout`).
IN_GIT_HISTORY = {
    "maze2d-medium": "78cd070",
    "maze2d-large": "78cd070",
    "open-box": "fafdbd0",
    "close-box": "fafdbd0",
    "close-fridge": "fafdbd0",
    "walker2d-medium-expert-nopad": "78291ca",
    "hopper-medium-expert-h64n200": "78291ca",
    "walker2d-medium-expert-h64n200": "78291ca",
    "hopper-medium-expert-nopad": "04e64db",
    "hopper-medium": "a177777",
    "walker2d-medium": "a177777",
    "walker2d-medium-replay": "a177777",
}

# Planners evaluated here whose weights the repository does not hold (trained on a GPU; their
# exports never reached a commit): name -> (dataset, the training step that was evaluated).
# All four are the locomotion CPU recipe without padded windows. Their results folders
# (results/<name>/) record what was measured; `retrain_commands` gives the commands that train a
# planner of the same recipe, which matches in distribution, not bit for bit (three of them
# trained that way ship as rdm_jax/checkpoints/<dataset>-nopad-cpu).
NOT_KEPT = {
    "hopper-medium-expert-nopad-300k": ("hopper-medium-expert", 300_000),
    "walker2d-medium-nopad": ("walker2d-medium", 100_000),
    "walker2d-medium-replay-nopad": ("walker2d-medium-replay", 932_000),
    "hopper-medium-nopad": ("hopper-medium", 200_000),
}


def retrain_commands(name: str) -> str:
    """The shell commands that train and export a planner of `NOT_KEPT[name]`'s recipe.

    Args:
      name: a key of `NOT_KEPT`, e.g. "walker2d-medium-nopad".

    Returns:
      Three commands joined by " && ": make the dataset, train to the evaluated step without
      padded windows, export float16 weights to rdm_jax/checkpoints/<name>.

    Raises:
      KeyError: `name` is not in `NOT_KEPT` (the message lists the names).
    """
    if name not in NOT_KEPT:
        raise KeyError(
            f"{name!r} is not a planner without kept weights; expected one of {sorted(NOT_KEPT)}."
        )
    dataset, step = NOT_KEPT[name]
    env = dataset.split("-")[0]
    data, wd = f"workdir/data/{dataset}.hdf5", f"workdir/wd/{name}"
    return (
        f"python experiments/make_dataset.py --dataset={dataset} --out={data} && "
        f"python -m experiments.train --config=experiments/configs/locomotion.py "
        f"--config.env_name={env} --config.dataset={data} --config.data.use_padding=False "
        f"--config.train.num_steps={step} --workdir={wd} && "
        f'python -c "from rdm_jax import checkpoint as c; '
        f"c.export_planner('{wd}', 'rdm_jax/checkpoints/{name}', step={step}, dtype='float16')\""
    )


def history_hint(path: str) -> str | None:
    """The command that restores a kept planner's folder `.../checkpoints/<name>`, or None.

    Args:
      path: a planner folder, e.g. "rdm_jax/checkpoints/maze2d-medium".

    Returns:
      "git checkout <sha> -- rdm_jax/checkpoints/<name>" for a name in `IN_GIT_HISTORY`
      under a `checkpoints/` folder; None otherwise.
    """
    name = _shipped_name(path)
    if name in IN_GIT_HISTORY:
        return f"git checkout {IN_GIT_HISTORY[name]} -- rdm_jax/checkpoints/{name}"
    return None


def _shipped_name(path: str) -> str | None:
    """`<name>` of a folder `.../checkpoints/<name>` (a shipped planner's place), else None."""
    parent, name = os.path.split(os.path.normpath(path))
    return name if os.path.basename(parent) == "checkpoints" else None


def _resolve_step(path: str, step: int | None) -> tuple[str, int]:
    if not os.path.exists(path):
        name = _shipped_name(path)
        if name in NOT_KEPT:
            raise FileNotFoundError(
                f"No checkpoint at {path!r}: the repository does not hold this planner's "
                f"weights (its results are in results/{name}/); train one of the same recipe "
                f"(not the same floats) with `{retrain_commands(name)}`."
            )
        hint = history_hint(path)
        if hint:
            raise FileNotFoundError(
                f"No checkpoint at {path!r}: the planner is kept in git history, not the "
                f"tree; restore it with `{hint}`."
            )
        raise FileNotFoundError(f"No checkpoint at {path!r}: the path does not exist.")
    root = checkpoint_root(path)
    with _manager(root) as mgr:
        steps = mgr.all_steps()
    if not steps:
        raise FileNotFoundError(
            f"{root!r} holds no checkpoint: expected numbered step folders written by "
            "rdm_jax (e.g. <workdir>/checkpoints/1000/)."
        )
    if step is None:
        step = max(steps)
    elif step not in steps:
        raise FileNotFoundError(f"No step {step} in {root!r}; available steps: {sorted(steps)}.")
    return root, int(step)


def read_meta(path: str, step: int | None = None) -> dict[str, Any]:
    """Reads and validates the meta JSON of a checkpoint (latest step by default)."""
    root, step = _resolve_step(path, step)
    step_dir = os.path.join(root, str(step))
    items = set(os.listdir(step_dir))
    if "meta" not in items:
        raise ValueError(
            f"{step_dir!r} is not an rdm_jax planner checkpoint: it has no 'meta' item "
            f"(found {sorted(items)})."
        )
    with _manager(root) as mgr:
        try:
            meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises many types for damaged folders.
            raise ValueError(f"Could not read the meta of {step_dir!r}: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(
            f"{step_dir!r} is not an rdm_jax planner checkpoint: format {got!r}, expected "
            f"{FORMAT!r}."
        )
    meta["step"] = step
    return meta


def _restore_items(
    root: str, step: int, names: tuple[str, ...], allow_unverified: bool = False
) -> dict[str, Any]:
    step_dir = os.path.join(root, str(step))
    present = set(os.listdir(step_dir))
    missing = [n for n in names if n not in present]
    if missing:
        raise ValueError(
            f"Checkpoint {step_dir!r} is truncated: items {missing} are missing "
            f"(found {sorted(present)})."
        )
    # Raises ChecksumError naming a damaged file, UnverifiedError without SHA256SUMS.
    integrity.verify_folder(step_dir, allow_unverified=allow_unverified)
    args = ocp.args.Composite(**{n: ocp.args.StandardRestore() for n in names})
    with _manager(root) as mgr:
        try:
            return mgr.restore(step, args=args)
        except Exception as e:  # orbax raises many types for damaged folders.
            raise ValueError(f"Checkpoint {step_dir!r} is damaged or truncated: {e}") from e


def _normalizers_from(meta: dict[str, Any], arrays: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for name, kind in meta["normalizers"].items():
        d = dict(kind)
        d.update({k: np.asarray(v) for k, v in arrays.get(name, {}).items()})
        out[name] = norm_lib.normalizer_from_dict(d)
    return out


def restore_train_state(
    path: str,
    template: training.TrainState,
    step: int | None = None,
    allow_unverified: bool = False,
) -> tuple[training.TrainState, dict[str, Any]]:
    """Restores a TrainState (structure from `template`) and the meta, for resuming.

    Raises:
      integrity.UnverifiedError: the step has no SHA256SUMS and not `allow_unverified`.
      integrity.ChecksumError: a file of the step is missing or damaged.
      ValueError: an exported planner, or a checkpoint of another model.
    """
    meta = read_meta(path, step)
    root, step = _resolve_step(path, meta["step"])
    if meta.get("kind") != "train_state":
        raise ValueError(
            f"Checkpoint {root}/{step} is an exported planner (parameters only); it cannot "
            "resume training. Expected a checkpoint written by save_checkpoint."
        )
    items = _restore_items(root, step, ("state",), allow_unverified)
    try:
        state = serialization.from_state_dict(template, items["state"])
    except (ValueError, KeyError) as e:
        raise ValueError(
            f"Checkpoint {root}/{step} does not match the model being trained: {e}"
        ) from e
    want = jax.tree_util.tree_flatten_with_path(template)[0]
    got = jax.tree.leaves(state)
    for (path_, a), b in zip(want, got, strict=True):
        if np.shape(a) != np.shape(b):
            raise ValueError(
                f"Checkpoint {root}/{step} does not match the model being trained: "
                f"{jax.tree_util.keystr(path_)} has shape {np.shape(b)} in the checkpoint, "
                f"expected {np.shape(a)}."
            )
    return state, meta


class Checkpoint(NamedTuple):
    """A planner restored from a checkpoint.

    Attributes:
      config: the ModelConfig.
      params: the EMA parameters (`model.PlannerParams`, float32).
      normalizers: name → normalizer.
      meta: the checkpoint's meta dict (train_config, extra, step, ...).
    """

    config: model_lib.ModelConfig
    params: model_lib.PlannerParams
    normalizers: dict[str, Any]
    meta: dict[str, Any]


def load_checkpoint(
    path: str, step: int | None = None, allow_unverified: bool = False
) -> Checkpoint:
    """Loads the EMA parameters, config and normalizers of a checkpoint for planning.

    Args:
      path: a workdir, its `checkpoints/` folder, or an exported planner folder.
      step: a specific step (default: the latest).
      allow_unverified: load a step without SHA256SUMS (with a warning) instead of
        refusing it.

    Raises:
      integrity.UnverifiedError: the step has no SHA256SUMS and not `allow_unverified`.
      integrity.ChecksumError: a file of the step is missing or damaged.
    """
    meta = read_meta(path, step)
    root, step = _resolve_step(path, meta["step"])
    weights = "state" if meta.get("kind") == "train_state" else "params"
    items = _restore_items(root, step, (weights, "normalizers"), allow_unverified)
    params = items["state"]["ema_params"] if weights == "state" else items["params"]
    # Exports may store weights as float16 (`export_planner(dtype=...)`); plan in float32.
    params = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    params = model_lib.PlannerParams.from_state_dict(params)
    config = model_lib.ModelConfig.from_dict(meta["model_config"])
    return Checkpoint(config, params, _normalizers_from(meta, items["normalizers"]), meta)


EXPORT_DTYPES = ("float32", "float16")


def export_planner(
    path: str,
    out_dir: str,
    step: int | None = None,
    dtype: str = "float32",
    allow_unverified: bool = False,
) -> str:
    """Writes a small, parameters-only copy (EMA weights + normalizers + meta) for shipping.

    Args:
      path: a workdir / checkpoint folder (`load_checkpoint`).
      out_dir: the export folder (an orbax folder holding one step).
      step: which step (default: the latest).
      dtype: storage dtype of the weights, "float32" or "float16" (half the size; weights
        are cast back to float32 by `load_checkpoint`, a relative change of at most 2^-11).
      allow_unverified: export a source step without SHA256SUMS (`load_checkpoint`).

    Returns:
      The exported step folder.

    Raises:
      ValueError: unknown dtype, or the weights do not fit float16's range.
      integrity.UnverifiedError: the source has no SHA256SUMS and not `allow_unverified`.
    """
    if dtype not in EXPORT_DTYPES:
        raise ValueError(f"Unknown export dtype {dtype!r}; expected one of {EXPORT_DTYPES}.")
    loaded = load_checkpoint(path, step, allow_unverified)
    params = loaded.params
    if dtype == "float16":
        biggest = max(float(np.max(np.abs(x))) for x in jax.tree.leaves(params))
        if biggest > float(np.finfo(np.float16).max):
            raise ValueError(f"A weight of magnitude {biggest:g} does not fit float16.")
        params = jax.tree.map(lambda x: np.asarray(x, np.float16), params)
    meta = {k: v for k, v in loaded.meta.items() if k != "step"}
    meta["kind"] = "planner"
    meta["param_dtype"] = dtype
    _, arrays = _split_normalizers(loaded.normalizers)
    with _manager(out_dir, create=True, max_to_keep=1) as mgr:
        mgr.save(
            loaded.meta["step"],
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(serialization.to_state_dict(params)),
                normalizers=ocp.args.StandardSave(arrays),
                meta=ocp.args.JsonSave(meta),
            ),
            force=True,
        )
        mgr.wait_until_finished()
    step_dir = os.path.join(out_dir, str(loaded.meta["step"]))
    integrity.write_folder_sums(step_dir)
    return step_dir


def check_workdir_config(workdir: str, model_config: model_lib.ModelConfig) -> None:
    """Raises ValueError if `workdir` holds a checkpoint of a different ModelConfig."""
    if latest_step(workdir) is None:
        return
    saved = read_meta(workdir)["model_config"]
    want = model_config.to_dict()
    diffs = {k: (saved.get(k), v) for k, v in want.items() if saved.get(k) != v}
    if diffs:
        detail = ", ".join(f"{k}: saved {a!r} vs requested {b!r}" for k, (a, b) in diffs.items())
        raise ValueError(
            f"{workdir!r} holds a checkpoint of another model config ({detail}). Use another "
            "workdir, or --overwrite to replace it."
        )
