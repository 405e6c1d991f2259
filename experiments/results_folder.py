"""Results folders: where an evaluation writes, refusing to replace results, meta.json fields.

`results_dir` and `refuse_existing_results` are checked before any work;
`eval_meta` (with `push_meta` and `calibration_meta`) is what evaluate and sweep record of
the checkpoint, env, seeds and calibration in meta.json (`results_io.write_results` adds
the settings, timing and provenance).
"""

from __future__ import annotations

import os
from typing import Any

import ml_collections

from experiments import from_config
from rdm_jax import protocol, provenance, results_io

EVAL_SUBDIR = "eval"
SWEEP_SUBDIR = "sweep"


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


def calibration_meta(config: ml_collections.ConfigDict, cal) -> dict[str, Any] | None:
    """JSON-able record of a calibration (None if none ran; `protocol.calibration_meta`)."""
    return protocol.calibration_meta(from_config.calibration_plan(config), cal)


def push_meta(config: ml_collections.ConfigDict) -> dict[str, float] | None:
    """{"prob", "scale"} of the evaluation's random pushes, or None without pushes."""
    prob = float(config.eval.get("push_prob", 0.0))
    scale = float(config.eval.get("push_scale", 0.0))
    return {"prob": prob, "scale": scale} if prob or scale else None


def eval_meta(config, checkpoint: str, loaded, eval_env, seeds, cal) -> dict[str, Any]:
    """The meta.json fields shared by evaluate and sweep."""
    return {
        "checkpoint": provenance.repo_path(checkpoint),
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
