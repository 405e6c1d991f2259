"""Results on disk and on screen: the files of an evaluation or sweep, and its summary table.

A results folder (`write_results`) holds

| file | content |
| --- | --- |
| episodes.json, episodes.csv | one record per episode (`records.RECORD_FIELDS`) |
| summary.json, summary.csv | per setting, mean ± SE over seeds (`records.summarize`) |
| meta.json | the caller's meta (checkpoint, env, calibration, ...), settings and timing, and |
|  | where the results came from: argv, git, versions, machine, env (`provenance`) |
| logs/<setting>.npz | the per-step `rollout.EpisodeLog` [B, T, ...] and its (seed, episode) pairs |

Files are written atomically (temporary file + rename); JSON writes NaN/inf as null.
`load_results` / `load_log` read them back (for `plotting`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from rdm_jax import evaluation, integrity, provenance, rollout
from rdm_jax import records as records_lib


def _clean(x: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: str, obj: Any) -> None:
    """Writes `obj` as indented JSON (NaN → null), atomically."""
    integrity.write_atomic(path, json.dumps(_clean(obj), indent=2, allow_nan=False) + "\n")


def write_csv(path: str, rows: Sequence[dict[str, Any]], fields: Sequence[str]) -> None:
    """Writes rows (dicts) with the given columns, atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    integrity.write_atomic(path, buf.getvalue())


RESULT_FILES = ("episodes.json", "episodes.csv", "summary.json", "summary.csv", "meta.json")


def write_results(
    out_dir: str,
    result: evaluation.EvalResult,
    meta: dict[str, Any],
    overwrite: bool = False,
    argv: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Writes episodes/summary (JSON + CSV), meta.json and logs/<setting>.npz to `out_dir`.

    meta.json holds `meta`, the settings, the timing and `provenance.provenance(argv)`:
    the command (`argv`, `sys.argv`-style; None for a library call), git commit, versions
    and machine.

    Raises:
      FileExistsError: `out_dir` already holds results and `overwrite` is False.

    Returns:
      The summary rows.
    """
    if not overwrite and any(os.path.exists(os.path.join(out_dir, f)) for f in RESULT_FILES):
        raise FileExistsError(
            f"{out_dir!r} already holds evaluation results; pass --overwrite to replace them "
            "or choose another --name."
        )
    os.makedirs(os.path.join(out_dir, "logs"), exist_ok=True)
    rows = records_lib.summarize(result.records)
    write_json(os.path.join(out_dir, "episodes.json"), result.records)
    write_csv(os.path.join(out_dir, "episodes.csv"), result.records, records_lib.RECORD_FIELDS)
    write_json(os.path.join(out_dir, "summary.json"), rows)
    write_csv(os.path.join(out_dir, "summary.csv"), rows, list(rows[0]) if rows else [])
    meta = {
        **provenance.provenance(argv),
        **meta,
        "settings": {k: dataclasses.asdict(v) for k, v in result.settings.items()},
        "timing": result.timing,
    }
    write_json(os.path.join(out_dir, "meta.json"), meta)
    for label, log in result.logs.items():
        save_log(os.path.join(out_dir, "logs", f"{label}.npz"), log, result.pairs)
    return rows


def save_log(path: str, log: rollout.EpisodeLog, pairs: np.ndarray) -> None:
    """Saves a numpy EpisodeLog [B, T, ...] and its (seed, episode) pairs as .npz."""
    arrays = {k: np.asarray(v) for k, v in log._asdict().items()}
    np.savez_compressed(path, pairs=pairs, **arrays)


def load_log(path: str) -> tuple[rollout.EpisodeLog, np.ndarray]:
    """Inverse of `save_log`: (EpisodeLog of numpy arrays, pairs [B, 2])."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"No episode log at {path!r}; run experiments/evaluate.py first.")
    with np.load(path) as z:
        log = rollout.EpisodeLog(**{k: z[k] for k in rollout.EpisodeLog._fields})
        return log, z["pairs"]


def log_paths(folder: str) -> dict[str, str]:
    """The episode logs of an evaluate / sweep folder: setting -> path of logs/<setting>.npz.

    Settings come in file-name order.

    Raises:
      FileNotFoundError: the folder holds no logs/*.npz (the message names the folder).
    """
    log_dir = os.path.join(folder, "logs")
    names = []
    if os.path.isdir(log_dir):
        names = sorted(f for f in os.listdir(log_dir) if f.endswith(".npz"))
    if not names:
        raise FileNotFoundError(
            f"No logs/*.npz in {folder!r}; expected a folder written by experiments/evaluate.py "
            "or experiments/sweep.py."
        )
    return {name[: -len(".npz")]: os.path.join(log_dir, name) for name in names}


def load_results(out_dir: str) -> dict[str, Any]:
    """Reads {"episodes", "summary", "meta"} from a results folder written by `write_results`."""
    out = {}
    for name in ("episodes", "summary", "meta"):
        path = os.path.join(out_dir, f"{name}.json")
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"{out_dir!r} holds no {name}.json; expected a folder written by "
                "experiments/evaluate.py or experiments/sweep.py."
            )
        with open(path) as f:
            out[name] = json.load(f)
    return out


def _pm(mean: float, se: float, fmt: str = "{:.1f}") -> str:
    se_text = "n/a" if not math.isfinite(se) else fmt.format(se)
    return f"{fmt.format(mean)} ± {se_text}"


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of `summarize` rows (mean ± SE over seeds).

    Manipulation rows (finite `success_mean`) show the success rate instead of the
    normalized score. "diffusion steps" counts every denoiser forward per sample (this
    project's budget); "plan" only those of plans and repairs (the paper's count) and "KL
    checks" those of likelihood checks (diffusion steps = plan + KL checks).
    """
    tasks = records_lib.has_success(rows)
    head = (
        "setting",
        "seeds×eps",
        "success" if tasks else "norm. score",
        "return",
        "diffusion steps",
        "plan",
        "KL checks",
        "executed",
        "future/scratch/past",
        "s/episode",
    )
    lines = []
    for r in rows:
        replans = "/".join(f"{r[f'replans_{k}_mean']:.1f}" for k in ("future", "scratch", "past"))
        lines.append(
            (
                r["setting"],
                f"{r['n_seeds']}×{r['n_episodes'] // max(r['n_seeds'], 1)}",
                _pm(r["success_mean"], r["success_se"], "{:.2f}")
                if tasks
                else _pm(r["normalized_score_mean"], r["normalized_score_se"]),
                _pm(r["return_mean"], r["return_se"]),
                _pm(r["diffusion_steps_mean"], r["diffusion_steps_se"], "{:.0f}"),
                f"{r['plan_forwards_mean']:.0f}",
                f"{r['kl_forwards_mean']:.0f}",
                f"{r['forwards_executed_mean']:.0f}",
                replans,
                f"{r['wall_time_s_mean']:.2f}",
            )
        )
    widths = [max(len(h), *(len(x[i]) for x in lines)) for i, h in enumerate(head)]
    fmt = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True))
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([fmt(head), sep, *(fmt(x) for x in lines)])
