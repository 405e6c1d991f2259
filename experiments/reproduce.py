"""Reruns the command recorded in a results folder and compares what it writes.

  python -m experiments.reproduce RESULTS_DIR [--rerun_dir=DIR]
  python -m experiments.reproduce RESULTS_DIR --mode=replay [--seeds=100] [--episodes=1] \\
      [--settings=rdm-f0.018-s0.0307,dd-s32-f8] [--rtol=0] [--allow_unverified]

`--mode=rerun` (the default) reads the command from `RESULTS_DIR/meta.json` (`argv`:
`{"module", "args", "cwd"}`, written by evaluate, sweep and demo; `rdm_jax.provenance`) and
runs `python -m <module> <args>` again from the recorded working directory, with one
change: `--workdir` (where the entry points write their results) names a temporary folder
(`--rerun_dir` keeps it), and, for evaluate and sweep, whose checkpoint defaults to the
workdir, `--checkpoint` names the recorded workdir when the command gave none. The
environment variables that change compiled numerics (`provenance.NUMERIC_ENV`) are set as
recorded. The new summary.json and, where the folder has one, episodes.csv are compared
with the recorded ones exactly (every value bit-equal after the JSON / CSV round trip),
except the wall-clock fields (`TIMING_FIELDS`), which time the machine, not the result;
each differing key is printed.

`--mode=replay` reruns some episodes in this process instead (folders written before
commands were recorded): the folder's recorded settings (thresholds as recorded, so no
calibration runs) on its checkpoint and env, for a subset of its seeds and episodes
(episode keys are fold_in(PRNGKey(seed), episode), so a subset replays the same episodes),
and compares each new record with episodes.json field by field: exactly, or within --rtol
for floats.

Exit status: 0 reproduced; 1 a difference; 2 the folder has no meta.json, or (rerun) its
meta.json records no command; 3 (rerun) the rerun command itself failed.
"""

from __future__ import annotations

import csv
import glob
import json
import math
import os
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from typing import Any

from absl import app, flags

from rdm_jax import provenance
from rdm_jax.enums import Condition

# The flag every results-writing entry point writes under (`<workdir>/eval/<name>/`, ...).
OUTPUT_FLAG = "workdir"
# Entry points whose --checkpoint defaults to --workdir: pinned when the workdir moves.
CHECKPOINT_DEFAULTS_TO_WORKDIR = ("experiments.evaluate", "experiments.sweep")
# Fields that time the machine (not compared): per episode and their summary.
TIMING_FIELDS = ("wall_time_s", "wall_time_s_mean", "wall_time_s_se")
MAX_PRINTED = 50  # differences printed before "... and N more"

EXIT_SAME, EXIT_DIFFERENT, EXIT_NOT_RECORDED, EXIT_RERUN_FAILED = 0, 1, 2, 3
MODES = ("rerun", "replay")


class NotRecordedError(ValueError):
    """A results folder without meta.json, or whose meta.json records no command."""


class RerunError(RuntimeError):
    """The recorded command failed when run again, or wrote no results folder."""


def read_meta(results_dir: str) -> dict[str, Any]:
    """`results_dir/meta.json`.

    Raises:
      NotRecordedError: there is no readable meta.json (the message names the folder).
    """
    path = os.path.join(results_dir, "meta.json")
    if not os.path.isfile(path):
        raise NotRecordedError(
            f"{results_dir} holds no meta.json; expected a results folder written by "
            "experiments.evaluate, experiments.sweep or experiments.demo."
        )
    try:
        with open(path) as f:
            return json.load(f)
    except ValueError as e:
        raise NotRecordedError(f"{path} is not valid JSON: {e}") from e


def recorded_command(meta: dict[str, Any], results_dir: str) -> dict[str, Any]:
    """The `argv` record of a folder's meta: {"module", "args", "cwd"}.

    Raises:
      NotRecordedError: meta.json has no (valid) `argv`; the message names the folder.
    """
    record = meta.get("argv")
    ok = (
        isinstance(record, dict)
        and isinstance(record.get("module"), str)
        and isinstance(record.get("args"), list)
        and all(isinstance(a, str) for a in record["args"])
    )
    if not ok:
        raise NotRecordedError(
            f"{results_dir}/meta.json records no command to rerun (argv is {record!r}; "
            "expected {'module': 'experiments.evaluate', 'args': [...], 'cwd': '.'}, written "
            "by the entry points since their command is recorded). An older folder can be "
            "replayed episode by episode with --mode=replay."
        )
    return record


def _find_flag(args: Sequence[str], name: str) -> tuple[int, int, str] | None:
    """(index, count of args it spans, value) of the last `--name=v` / `--name v`, or None."""
    found = None
    i = 0
    while i < len(args):
        arg = args[i]
        for dash in ("--", "-"):
            head = f"{dash}{name}"
            if arg.startswith(head + "="):
                found = (i, 1, arg[len(head) + 1 :])
            elif arg == head and i + 1 < len(args):
                found = (i, 2, args[i + 1])
                i += 1
        i += 1
    return found


def rerun_args(record: dict[str, Any], out_workdir: str) -> list[str]:
    """The recorded args with `--workdir` set to `out_workdir` (and --checkpoint pinned).

    A command without `--workdir` (the demo's default) gets `--workdir=<out_workdir>`
    appended. For `CHECKPOINT_DEFAULTS_TO_WORKDIR` commands without a non-empty
    `--checkpoint`, `--checkpoint=<recorded workdir>` is appended, so the rerun loads the
    checkpoint the recorded run loaded.
    """
    args = list(record["args"])
    found = _find_flag(args, OUTPUT_FLAG)
    old_workdir = None
    if found is None:
        args.append(f"--{OUTPUT_FLAG}={out_workdir}")
    else:
        i, span, old_workdir = found
        args[i : i + span] = [f"--{OUTPUT_FLAG}={out_workdir}"]
    if record["module"] in CHECKPOINT_DEFAULTS_TO_WORKDIR and old_workdir:
        checkpoint = _find_flag(args, "checkpoint")
        if checkpoint is None or not checkpoint[2]:
            args.append(f"--checkpoint={old_workdir}")
    return args


def run_directory(record: dict[str, Any]) -> str:
    """The folder the command ran in: `<repository>/<cwd>` (or `cwd` if absolute).

    Raises:
      NotRecordedError: that folder does not exist here.
    """
    cwd = record.get("cwd") or "."
    path = cwd if os.path.isabs(cwd) else os.path.join(provenance.REPO_ROOT, cwd)
    if not os.path.isdir(path):
        raise NotRecordedError(
            f"The recorded working directory {cwd!r} does not exist here ({path}); expected "
            "a folder of this repository."
        )
    return os.path.normpath(path)


def rerun_env(meta: dict[str, Any]) -> dict[str, str]:
    """This process's environment with `provenance.NUMERIC_ENV` set as meta.json records."""
    env = dict(os.environ)
    recorded = meta.get("env")
    if isinstance(recorded, dict):
        for key in provenance.NUMERIC_ENV:
            if key not in recorded:
                continue
            if recorded[key] is None:
                env.pop(key, None)
            else:
                env[key] = str(recorded[key])
    return env


def _new_results_dir(results_dir: str, old_workdir: str | None, cwd: str, out: str) -> str:
    """The rerun's results folder under `out`: the recorded one's place in its workdir."""
    if old_workdir:
        old = os.path.abspath(os.path.join(cwd, old_workdir))
        full = os.path.abspath(results_dir)
        if os.path.commonpath([full, old]) == old:
            candidate = os.path.join(out, os.path.relpath(full, old))
            if os.path.isfile(os.path.join(candidate, "summary.json")):
                return candidate
    found = sorted(glob.glob(os.path.join(out, "**", "summary.json"), recursive=True))
    if len(found) != 1:
        raise RerunError(
            f"The rerun wrote {len(found)} summary.json files under {out} "
            f"({[os.path.relpath(p, out) for p in found]}); expected exactly one."
        )
    return os.path.dirname(found[0])


def rerun(results_dir: str, rerun_dir: str, meta: dict[str, Any] | None = None) -> str:
    """Runs the command recorded in `results_dir` with its results under `rerun_dir`.

    Returns:
      The rerun's results folder (holding its summary.json).

    Raises:
      NotRecordedError: no meta.json, no recorded command, or its cwd is missing here.
      RerunError: the command exited non-zero (its stderr's tail is in the message) or
        wrote no single results folder.
    """
    meta = read_meta(results_dir) if meta is None else meta
    record = recorded_command(meta, results_dir)
    cwd = run_directory(record)
    out = os.path.abspath(rerun_dir)
    os.makedirs(out, exist_ok=True)
    args = rerun_args(record, out)
    module = record["module"]
    head = [sys.executable, module] if module.endswith(".py") else [sys.executable, "-m", module]
    print(f"Rerunning (in {cwd}): {shlex.join(['python', *head[1:], *args])}", flush=True)
    proc = subprocess.run(
        [*head, *args], cwd=cwd, env=rerun_env(meta), capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise RerunError(
            f"The rerun of {results_dir}'s command exited with status {proc.returncode}; "
            f"its stderr ends with:\n{proc.stderr[-4000:]}"
        )
    found = _find_flag(record["args"], OUTPUT_FLAG)
    return _new_results_dir(results_dir, found[2] if found else None, cwd, out)


def same_value(a: Any, b: Any) -> bool:
    """Exact equality of JSON values: same types, floats bit-equal (0.0 ≠ -0.0)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, list):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    return a == b


def compare_summaries(recorded: list[dict], new: list[dict]) -> list[str]:
    """Differences between two summary.json row lists (matched by setting), timing aside."""
    if not isinstance(recorded, list) or not isinstance(new, list):
        return [f"summary.json: recorded a {type(recorded).__name__}, rerun a {type(new).__name__}"]
    old_by = {r.get("setting"): r for r in recorded}
    new_by = {r.get("setting"): r for r in new}
    diffs = [
        f"summary.json: setting {s!r} recorded, not in the rerun" for s in old_by if s not in new_by
    ]
    diffs += [
        f"summary.json: setting {s!r} in the rerun, not recorded" for s in new_by if s not in old_by
    ]
    shared = [s for s in old_by if s in new_by]
    if not diffs and list(old_by) != list(new_by):
        diffs.append(f"summary.json: settings in order {list(new_by)}, recorded {list(old_by)}")
    for s in shared:
        a, b = old_by[s], new_by[s]
        for key in [*a, *(k for k in b if k not in a)]:
            if key in TIMING_FIELDS:
                continue
            if key not in a or key not in b:
                where = "the rerun" if key in b else "the recorded row"
                diffs.append(f"summary.json [{s}] {key}: only in {where}")
            elif not same_value(a[key], b[key]):
                diffs.append(f"summary.json [{s}] {key}: recorded {a[key]!r}, rerun {b[key]!r}")
    return diffs


def _read_csv(path: str) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


def compare_episodes_csv(recorded_path: str, new_path: str) -> list[str]:
    """Differences between two episodes.csv files, row by (setting, seed, episode), as text.

    The CSV writes floats with `repr`, so equal text is bit-equal floats. Timing aside.
    """
    if not os.path.isfile(new_path):
        return [f"episodes.csv: recorded, but the rerun wrote none ({new_path})"]
    old_fields, old_rows = _read_csv(recorded_path)
    new_fields, new_rows = _read_csv(new_path)
    if old_fields != new_fields:
        return [f"episodes.csv: columns {new_fields}, recorded {old_fields}"]
    key = lambda r: (r.get("setting"), r.get("seed"), r.get("episode"))
    old_by, new_by = {key(r): r for r in old_rows}, {key(r): r for r in new_rows}
    diffs = [f"episodes.csv: row {k} recorded, not in the rerun" for k in old_by if k not in new_by]
    diffs += [
        f"episodes.csv: row {k} in the rerun, not recorded" for k in new_by if k not in old_by
    ]
    for k in old_by:
        if k not in new_by:
            continue
        for field in old_fields:
            a, b = old_by[k][field], new_by[k][field]
            if field not in TIMING_FIELDS and a != b:
                setting, seed, episode = k
                diffs.append(
                    f"episodes.csv [{setting}, seed {seed}, episode {episode}] {field}: "
                    f"recorded {a}, rerun {b}"
                )
    return diffs


def compare_results(recorded_dir: str, new_dir: str) -> list[str]:
    """Differences of summary.json (and episodes.csv where recorded) between two folders."""
    with open(os.path.join(recorded_dir, "summary.json")) as f:
        old = json.load(f)
    with open(os.path.join(new_dir, "summary.json")) as f:
        new = json.load(f)
    diffs = compare_summaries(old, new)
    old_csv = os.path.join(recorded_dir, "episodes.csv")
    if os.path.isfile(old_csv):
        diffs += compare_episodes_csv(old_csv, os.path.join(new_dir, "episodes.csv"))
    return diffs


def reproduce(results_dir: str, rerun_dir: str | None = None) -> list[str]:
    """Reruns a folder's recorded command (`rerun`) and compares (`compare_results`).

    Args:
      results_dir: a results folder whose meta.json records its command.
      rerun_dir: where the rerun writes (kept); default a temporary folder, removed after.

    Returns:
      The differences, one line each; empty when reproduced.

    Raises:
      NotRecordedError, RerunError: as `rerun`.
    """
    meta = read_meta(results_dir)
    recorded_command(meta, results_dir)  # Refuse before making any folder.
    if not os.path.isfile(os.path.join(results_dir, "summary.json")):
        raise NotRecordedError(f"{results_dir} holds no summary.json to compare with.")
    tmp = None
    if rerun_dir is None:
        tmp = rerun_dir = tempfile.mkdtemp(prefix="rdm_jax_reproduce_")
    try:
        new_dir = rerun(results_dir, rerun_dir, meta)
        return compare_results(results_dir, new_dir)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------- replay (in process)

# Fields replay compares: every record field but the labels and the wall time.
_LABELS = ("setting", "method", "seed", "episode", "wall_time_s")


def _controller(meta: dict) -> str | None:
    """The controller the folder ran with ("auto" in older configs: PD for the mazes)."""
    from rdm_jax import tasks

    name = meta.get("config", {}).get("eval", {}).get("controller", "")
    if name in ("", "auto"):
        task = tasks.find(meta["env_name"])
        return "pd" if task is not None and task.controller_required else None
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


def _recorded_episodes(results_dir: str) -> tuple[list[dict[str, Any]], bool]:
    """(records, whether they are CSV strings): episodes.json, else episodes.csv.

    episodes.json is git-ignored (results keep summaries only), so a fresh clone has only
    episodes.csv; its fields are the writer's `str` of each value (floats round-trip).

    Raises:
      FileNotFoundError: neither file exists (naming both).
    """
    path = os.path.join(results_dir, "episodes.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f), False
    path = os.path.join(results_dir, "episodes.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"{results_dir} holds neither episodes.json nor episodes.csv; expected a folder "
            "written by experiments/evaluate.py or experiments/sweep.py."
        )
    with open(path, newline="") as f:
        return list(csv.DictReader(f)), True


def _differs_csv(old: str, new, rtol: float) -> bool:
    """`_differs` for a recorded CSV string against a new value (written the same way)."""
    text = "" if new is None else str(new)
    if text == old:
        return False
    if rtol:
        try:
            return _differs(float(old), float(new), rtol)
        except (TypeError, ValueError):
            return True
    return True


def replay(
    results_dir: str,
    seeds: Sequence[int] = (),
    episodes: int = 1,
    settings: Sequence[str] = (),
    rtol: float = 0.0,
    allow_unverified: bool = False,
) -> list[str]:
    """Replays some episodes of a folder's recorded settings and compares their records.

    Args:
      seeds: seeds to replay (default: the folder's first seed).
      episodes: episodes per seed, from 0.
      settings: setting labels (default: all the folder's).
      rtol: relative tolerance of float fields (0: exact).
      allow_unverified: load a checkpoint without SHA256SUMS.

    Returns:
      One line per replayed record: "<key>: same" or the fields that differ; the count of
      differing records is the number of lines not ending in ": same".

    Raises:
      NotRecordedError: no meta.json. ValueError: a setting not in the folder.
    """
    from rdm_jax import checkpoint as ckpt
    from rdm_jax import evaluation
    from rdm_jax import records as records_lib
    from rdm_jax import replan as rp

    meta = read_meta(results_dir)
    recorded, from_csv = _recorded_episodes(results_dir)
    labels = list(settings) or list(meta["settings"])
    unknown = sorted(set(labels) - set(meta["settings"]))
    if unknown:
        raise ValueError(
            f"Settings {unknown} are not in {results_dir}; expected of {list(meta['settings'])}."
        )
    configs = [rp.ReplanConfig(**meta["settings"][k]) for k in labels]
    seeds = [int(s) for s in seeds] or meta["seeds"][:1]
    cfg = meta.get("config", {})
    loaded = ckpt.load_checkpoint(meta["checkpoint"], allow_unverified=allow_unverified)
    eval_env = evaluation.make_eval_env(
        meta["env_name"],
        epsilon=meta["epsilon"],
        episode_length=meta["episode_length"],
        disturbance=cfg.get("eval", {}).get("disturbance") or "none",
        goal_conditioned=loaded.config.condition is Condition.GOAL,
        **cfg.get("env_kwargs", {}),
    )
    result = evaluation.evaluate(
        loaded, configs, eval_env, seeds, episodes, mode=meta["mode"], controller=_controller(meta)
    )
    fields = [f for f in records_lib.RECORD_FIELDS if f not in _LABELS]
    by_key = {(r["setting"], int(r["seed"]), int(r["episode"])): r for r in recorded}
    lines = []
    for new in result.records:
        key = (new["setting"], int(new["seed"]), int(new["episode"]))
        old = by_key.get(key)
        if old is None:
            lines.append(f"{key}: not recorded in {results_dir}")
            continue
        differs = _differs_csv if from_csv else _differs
        diff = [
            f"{k} {old[k]!r} -> {new[k]!r}"
            for k in fields
            if k in old and k in new and differs(old[k], new[k], rtol)
        ]
        lines.append(f"{key}: {'same' if not diff else '; '.join(diff)}")
    return lines


# ---------------------------------------------------------------- command line


def define_flags() -> None:
    """The flags of `python -m experiments.reproduce` (defined only when run as a script)."""
    flags.DEFINE_enum("mode", "rerun", list(MODES), "rerun the recorded command, or replay.")
    flags.DEFINE_string("rerun_dir", None, "rerun: write (and keep) the rerun here.")
    flags.DEFINE_list("seeds", [], "replay: seeds (default: the folder's first seed).")
    flags.DEFINE_integer("episodes", 1, "replay: episodes per seed to replay (from 0).")
    flags.DEFINE_list("settings", [], "replay: setting labels (default: all).")
    flags.DEFINE_float("rtol", 0.0, "replay: relative tolerance of float fields (0: exact).")
    flags.DEFINE_bool("allow_unverified", False, "replay: load a checkpoint without SHA256SUMS.")


def run_rerun(results_dir: str, rerun_dir: str | None = None) -> int:
    """`reproduce` with its report printed; returns the exit status (`EXIT_*`)."""
    try:
        diffs = reproduce(results_dir, rerun_dir)
    except NotRecordedError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NOT_RECORDED
    except RerunError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_RERUN_FAILED
    if not diffs:
        print(
            f"Reproduced {results_dir}: summary.json and episodes.csv are bit-equal "
            f"(timing fields {', '.join(TIMING_FIELDS)} aside)."
        )
        return EXIT_SAME
    print(f"{results_dir} is not reproduced: {len(diffs)} difference(s).")
    for line in diffs[:MAX_PRINTED]:
        print(f"  {line}")
    if len(diffs) > MAX_PRINTED:
        print(f"  ... and {len(diffs) - MAX_PRINTED} more")
    return EXIT_DIFFERENT


def run_replay(results_dir: str) -> int:
    """`replay` with the flags' seeds / episodes / settings / rtol; returns the exit status."""
    f = flags.FLAGS
    try:
        lines = replay(results_dir, f.seeds, f.episodes, f.settings, f.rtol, f.allow_unverified)
    except NotRecordedError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NOT_RECORDED
    bad = sum(not line.endswith(": same") for line in lines)
    for line in lines:
        print(line, flush=True)
    print(f"{len(lines) - bad} of {len(lines)} records reproduced.")
    return EXIT_DIFFERENT if bad else EXIT_SAME


def main(argv):
    if len(argv) != 2:
        raise app.UsageError(
            f"Expected one RESULTS_DIR argument; got {argv[1:]} "
            "(python -m experiments.reproduce RESULTS_DIR)."
        )
    results_dir = argv[1]
    if flags.FLAGS.mode == "replay":
        sys.exit(run_replay(results_dir))
    sys.exit(run_rerun(results_dir, flags.FLAGS.rerun_dir))


if __name__ == "__main__":
    define_flags()
    app.run(main)
