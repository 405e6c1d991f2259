"""Re-runs some episodes of a results folder with today's code and compares their records.

Issue 19's behaviour check: a refactor must leave `results/` reproducible. This re-runs the
folder's recorded settings (thresholds as recorded, so no calibration runs) on its
checkpoint and env, for a subset of its seeds and episodes (episode keys are
fold_in(PRNGKey(seed), episode), so a subset replays the same episodes), and compares each
new record with the recorded one field by field: exactly, or within --rtol for floats.

  python scripts/reproduce_results.py --results=results/hopper-medium-expert/eval/table \
      --seeds=100 --episodes=1 [--settings=rdm-f0.018-s0.0307,dd-s32-f8]

Prints one line per record (`same` or the fields that differ) and exits 1 on a difference.
"""

from __future__ import annotations

import json
import math
import os
import sys

from absl import app, flags

from rdm_jax import checkpoint as ckpt
from rdm_jax import envs, evaluation
from rdm_jax import records as records_lib
from rdm_jax import replan as rp

_RESULTS = flags.DEFINE_string("results", None, "An evaluate / sweep results folder.")
_SEEDS = flags.DEFINE_list("seeds", [], "Seeds to replay (default: the folder's first seed).")
_EPISODES = flags.DEFINE_integer("episodes", 1, "Episodes per seed to replay (from 0).")
_SETTINGS = flags.DEFINE_list("settings", [], "Setting labels to replay (default: all).")
_RTOL = flags.DEFINE_float("rtol", 0.0, "Relative tolerance of float fields (0: exact).")
# Fields compared: every record field but the labels and the wall time (machine and load).
_LABELS = ("setting", "method", "seed", "episode", "wall_time_s")
FIELDS = tuple(f for f in records_lib.RECORD_FIELDS if f not in _LABELS)


def _controller(meta: dict) -> str | None:
    """The controller the folder ran with ("auto" in older configs: PD for the mazes)."""
    name = meta.get("config", {}).get("eval", {}).get("controller", "")
    if name in ("", "auto"):
        maze = envs.env_name_from_dataset(meta["env_name"]) in envs.MAZE_ENVS
        return "pd" if maze else None
    return name


def _missing(v) -> bool:
    """NaN, or None (the results JSON writes NaN as null)."""
    return v is None or (isinstance(v, float) and math.isnan(v))


def _differs(old, new, rtol: float) -> bool:
    if _missing(old) or _missing(new):
        return not (_missing(old) and _missing(new))
    if isinstance(old, float) and isinstance(new, float):
        return not math.isclose(old, new, rel_tol=rtol, abs_tol=0.0) if rtol else old != new
    return old != new


def main(argv):
    del argv
    folder = _RESULTS.value
    with open(os.path.join(folder, "meta.json")) as f:
        meta = json.load(f)
    with open(os.path.join(folder, "episodes.json")) as f:
        recorded = json.load(f)
    labels = _SETTINGS.value or list(meta["settings"])
    unknown = sorted(set(labels) - set(meta["settings"]))
    if unknown:
        raise ValueError(f"Settings {unknown} are not in {folder}; expected of {meta['settings']}.")
    settings = [rp.ReplanConfig(**meta["settings"][k]) for k in labels]
    seeds = [int(s) for s in _SEEDS.value] or meta["seeds"][:1]
    cfg = meta.get("config", {})
    loaded = ckpt.load_checkpoint(meta["checkpoint"])
    eval_env = evaluation.make_eval_env(
        meta["env_name"],
        epsilon=meta["epsilon"],
        episode_length=meta["episode_length"],
        disturbance=cfg.get("eval", {}).get("disturbance") or "none",
        goal_conditioned=loaded.config.condition == "goal",
        **cfg.get("env_kwargs", {}),
    )
    result = evaluation.evaluate(
        loaded,
        settings,
        eval_env,
        seeds,
        _EPISODES.value,
        mode=meta["mode"],
        controller=_controller(meta),
    )
    by_key = {(r["setting"], r["seed"], r["episode"]): r for r in recorded}
    bad = 0
    for new in result.records:
        key = (new["setting"], new["seed"], new["episode"])
        old = by_key.get(key)
        if old is None:
            print(f"{key}: not recorded in {folder}")
            bad += 1
            continue
        diff = [
            f"{k} {old[k]!r} -> {new[k]!r}"
            for k in FIELDS
            if k in old and k in new and _differs(old[k], new[k], _RTOL.value)
        ]
        bad += bool(diff)
        print(f"{key}: {'same' if not diff else '; '.join(diff)}", flush=True)
    print(f"{len(result.records) - bad} of {len(result.records)} records reproduced.")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    flags.mark_flag_as_required("results")
    app.run(main)
