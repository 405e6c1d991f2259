"""Benchmark rows -> merged rows and markdown tables (pure functions, used by harness.py).

Rows are the dicts the benchmark scripts write under "rows" in their JSON. Their kind is
read from their fields: "runner" (bench_runners.py), "train_steps_per_s"
(bench_training.py), else "config" + "batch" (bench_planner.py). Rows of one key (planner /
train: config and batch; runners: net, runner, batch, steps, physics) from several files
are merged in file order, so a later file's fields win and each file may hold a subset of
the measurements (e.g. batch-64 plans timed in a separate run). Files named `*_r<r>.json`
are rounds of the same measurement (`harness.py --rounds`): their float fields are combined
as the median over rounds, the per-round values are kept under "per_round", and the
planner table's speed-up is then the median of per-round ratios.
"""

from __future__ import annotations

import math
import re
import statistics

from planner_configs import CONFIGS, reference_config

# PyTorch reference code, torch CPU with 2 threads, this 2-core machine type, median of 5
# (stored constants). {config: {batch: {row field: value}}}; units are those of the row field.
REFERENCE_SOURCE = (
    "PyTorch reference code, torch CPU 2 threads, this 2-core machine type, median of 5"
)
REFERENCE = {
    # Diffuser hopper: H 32, N 20, dim 32, mults (1, 2, 4, 8).
    "diffuser_hopper": {
        1: {"plan_s": 0.12, "ms_per_forward": 5.3},
        64: {"plan_s": 0.72, "ms_per_forward": 33.0},
    },
    # Decision Diffuser hopper: H 100, N 200, dim 128, mults (1, 4, 8), w = 1.2.
    "dd_hopper": {1: {"plan_s": 19.1, "ms_per_forward": 55.0}},
    # RDM locomotion (the DD net at H 64): full plan N = 200, 40-step repair, and one
    # forward at batch 3 (RDM's likelihood check with |I| = 3), compared with our KL check.
    "rdm_locomotion": {1: {"plan_s": 12.4, "ms_per_forward": 30.0, "repair_s": 2.6, "kl_ms": 65.0}},
}
REFERENCE_NOTES = {("rdm_locomotion", 1, "kl_ms"): "ref.: one forward at batch 3"}

# (row field, label, compile-time field) of the planner table, in display order.
PLANNER_FIELDS = (
    ("ms_per_forward", "ms per denoiser forward", "step_compile_s"),
    ("in_plan_ms_per_forward", "ms per forward inside a plan", None),
    ("plan_s", "s per plan from scratch (N = {plan_steps})", "plan_compile_s"),
    ("repair_s", "s per {repair_steps}-step repair", "repair_compile_s"),
    ("kl_ms", "ms per likelihood check (|I| = 3)", "kl_compile_s"),
)
DASH = "—"


def row_kind(row: dict) -> str | None:
    """ "runners" | "train" | "reference" | "planner" from the row's fields; None if none fits.

    "reference" rows are planner rows of the PyTorch reference (`impl: "torch"`,
    `reference_torch.py`).
    """
    if "runner" in row:
        return "runners"
    if "train_steps_per_s" in row:
        return "train"
    if "config" in row and "batch" in row:
        return "reference" if row.get("impl") == "torch" else "planner"
    return None


def _key(kind: str, row: dict) -> tuple:
    if kind == "runners":
        return tuple(
            row.get(k)
            for k in (
                "net",
                "batch",
                "steps",
                "physics",
                "runner",
                "slots",
                "ignore_done",
                "env_slots",
                "min_rows",
            )
        )
    return (row["config"], row["batch"])


_ROUND = re.compile(r"_r(\d+)\.json$")


def _merge(into: dict, row: dict, *names: str) -> None:
    """`into` updated with `row`'s fields (they win), `names` appended to its sources."""
    sources = into.pop("sources", [])
    into.update(row)
    into["sources"] = [*sources, *names]


def _is_float(v) -> bool:
    return isinstance(v, float) and math.isfinite(v)


def combine_rounds(rounds: dict[int, dict]) -> dict:
    """One row from {round: row}: float fields the median over rounds, the rest from the
    last round; "per_round" holds {field: {round: value}} and "rounds" the round count."""
    order = sorted(rounds)
    out = {"sources": [n for r in order for n in rounds[r]["sources"]]}
    per_round: dict[str, dict[int, float]] = {}
    for r in order:
        out.update({k: v for k, v in rounds[r].items() if k != "sources"})
        for k, v in rounds[r].items():
            if _is_float(v):
                per_round.setdefault(k, {})[r] = v
    out.update({k: statistics.median(v.values()) for k, v in per_round.items()})
    out.update(per_round=per_round, rounds=len(order))
    return out


def load_rows(files: list[tuple[str, dict]]) -> dict[str, list[dict]]:
    """Merged rows by kind from [(file name, loaded JSON)] in file order (later wins).

    Files named `*_r<r>.json` are round r of an interleaved run: rows of one key and round
    merge as above, then the rounds combine by `combine_rounds` and win over rows of the
    same key from files without a round.

    Returns:
      {"planner": [...], "train": [...], "runners": [...], "reference": [...]}, each sorted
      by its key; every merged row lists its files under "sources".
    """
    kinds = ("planner", "train", "runners", "reference")
    merged: dict[str, dict[tuple, dict]] = {k: {} for k in kinds}
    by_round: dict[str, dict[tuple, dict[int, dict]]] = {k: {} for k in kinds}
    for name, data in files:
        match = _ROUND.search(name)
        for row in data.get("rows", []):
            kind = row_kind(row)
            if kind is None:
                continue
            if kind == "runners" and "thresholds" in data:
                row = {"thresholds": data["thresholds"], **row}
            key = _key(kind, row)
            if match:
                rounds = by_round[kind].setdefault(key, {})
                _merge(rounds.setdefault(int(match.group(1)), {}), row, name)
            else:
                _merge(merged[kind].setdefault(key, {}), row, name)
    for kind, keyed in by_round.items():
        for key, rounds in keyed.items():
            combined = combine_rounds(rounds)
            names = combined.pop("sources")
            _merge(merged[kind].setdefault(key, {}), combined, *names)
    return {
        kind: [rows[k] for k in sorted(rows, key=lambda k: tuple(map(str, k)))]
        for kind, rows in merged.items()
    }


def fmt(x, digits: int = 3) -> str:
    """`x` to about `digits` significant digits; None / NaN / missing -> "—"."""
    if x is None or isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        return DASH
    if isinstance(x, int) or abs(x) >= 10 ** (digits - 1):
        return f"{x:,.0f}"
    return f"{x:#.{digits}g}".rstrip(".")


def speedup(reference, ours) -> str:
    """reference / ours as "1.23×" (a time ratio: > 1 means we are faster), else "—"."""
    if fmt(reference) == DASH or fmt(ours) == DASH or ours <= 0:
        return DASH
    return f"{reference / ours:.2f}×"


def paired_speedup(reference: dict, ours: dict, field: str) -> str | None:
    """Median over rounds of reference / ours for `field` in rounds both rows timed, as
    "1.23× (1.10–1.31, 3 rounds)"; None unless both have per-round values there."""
    theirs = reference.get("per_round", {}).get(field, {})
    mine = ours.get("per_round", {}).get(field, {})
    common = sorted(set(theirs) & set(mine), key=str)
    ratios = [theirs[r] / mine[r] for r in common if mine[r] > 0]
    if len(ratios) < 2:
        return None
    lo, hi = min(ratios), max(ratios)
    return f"{statistics.median(ratios):.2f}× ({lo:.2f}–{hi:.2f}, {len(ratios)} rounds)"


def _in_plan_ms(row: dict):
    """ms per denoiser forward inside a full plan: plan_s / (N × forwards per step)."""
    if not all(k in row for k in ("plan_s", "plan_steps", "step_ms", "ms_per_forward")):
        return None
    passes = round(row["step_ms"] / row["ms_per_forward"])
    return 1e3 * row["plan_s"] / (row["plan_steps"] * passes)


def measured_reference(rows: list[dict]) -> dict:
    """{config: {batch: row}} of measured reference rows (`load_rows(...)["reference"]`)."""
    out: dict = {}
    for r in rows:
        out.setdefault(r["config"], {})[r["batch"]] = r
    return out


def planner_table(
    config: str, rows: list[dict], reference: dict = REFERENCE, measured: dict | None = None
) -> list[str]:
    """Markdown lines: one line per (batch, measurement) with ours, ref. and speed-up.

    Args:
      rows: planner rows of `config` (one per batch).
      reference: {config: {batch: {field: value}}}, the recorded reference numbers.
      measured: {config: {batch: row}} of reference rows timed alongside ours
        (`measured_reference`); where a batch has one, it replaces `reference` there.
    """
    base = reference_config(config)  # bf16 variants: the float32 reference of their base
    ref = dict(reference.get(base, {}))
    ref.update((measured or {}).get(base, {}))
    by_batch = {r["batch"]: r for r in rows}
    lines = [
        f"#### {config}",
        "",
        "| measurement | batch | ours | compile s | reference | speed-up (ref. / ours) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for b in sorted(set(by_batch) | set(ref)):
        row, rref = by_batch.get(b, {}), ref.get(b, {})
        values = {**row, "in_plan_ms_per_forward": _in_plan_ms(row)}
        if rref.get("impl") == "torch":
            rref = {**rref, "in_plan_ms_per_forward": _in_plan_ms(rref)}
        for field, label, compile_field in PLANNER_FIELDS:
            ours, theirs = values.get(field), rref.get(field)
            if ours is None and theirs is None:
                continue
            spec = CONFIGS.get(config, {})
            label = label.format(
                plan_steps=row.get("plan_steps", spec.get("model", {}).get("n_diffusion_steps")),
                repair_steps=row.get("repair_steps", spec.get("repair_steps")),
            )
            note = None if rref.get("impl") else REFERENCE_NOTES.get((base, b, field))
            ref_text = fmt(theirs) + (f" ({note})" if note else "")
            ratio = paired_speedup(rref, row, field) or speedup(theirs, ours)
            lines.append(
                f"| {label} | {b} | {fmt(ours)} | {fmt(row.get(compile_field))} | "
                f"{ref_text} | {ratio} |"
            )
    return [*lines, ""]


def train_table(rows: list[dict]) -> list[str]:
    """Markdown lines of training throughput, one line per (config, batch)."""
    lines = [
        "| config | batch | train steps/s | ms per step | compile s | params |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['batch']} | {fmt(r.get('train_steps_per_s'))} | "
            f"{fmt(r.get('train_step_ms'))} | {fmt(r.get('train_compile_s'))} | "
            f"{fmt(r.get('params'))} |"
        )
    return [*lines, ""]


def _executed(r: dict) -> str:
    if "forwards_executed" not in r or "forwards_needed" not in r:
        return DASH
    return f"{r['forwards_executed']:,} / {r['forwards_needed']:,}"


def closed_loop_table(rows: list[dict]) -> list[str]:
    """Markdown lines of batch-1 episodes: decisions (env steps) per second, planning included."""
    lines = [
        "| net | runner | T | env steps | wall s | decisions/s (env steps/s) "
        "| forwards executed / needed | peak RSS MB | GPU peak MB |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r.get('net')} | {r['runner']} | {r.get('steps')} | {fmt(r.get('env_steps'))} | "
            f"{fmt(r.get('wall_s'))} | {fmt(r.get('env_steps_per_s'))} | {_executed(r)} | "
            f"{fmt(r.get('peak_rss_mb'))} | {fmt(r.get('gpu_peak_mb'))} |"
        )
    return [*lines, ""]


def memory_lines(rows: list[dict]) -> list[str]:
    """Peak-memory growth between the shortest and longest batch-1 map episode of a net."""
    lines = []
    for net in sorted({str(r.get("net")) for r in rows}):
        runs = [r for r in rows if str(r.get("net")) == net and r["runner"] == "map"]
        if any(r.get("ignore_done") for r in runs):  # full-length episodes when measured
            runs = [r for r in runs if r.get("ignore_done")]
        runs.sort(key=lambda r: r.get("steps", 0))
        if len(runs) < 2 or fmt(runs[0].get("peak_rss_mb")) == DASH:
            continue
        a, b = runs[0], runs[-1]
        text = (
            f"- {net}: peak RSS {fmt(a['peak_rss_mb'])} MB at T = {a['steps']} "
            f"({a.get('env_steps')} env steps), {fmt(b.get('peak_rss_mb'))} MB at "
            f"T = {b['steps']} ({b.get('env_steps')} env steps) (growth "
            f"{fmt(b.get('peak_rss_mb', math.nan) - a['peak_rss_mb'])} MB)"
        )
        if fmt(a.get("gpu_peak_mb")) != DASH and fmt(b.get("gpu_peak_mb")) != DASH:
            text += f"; GPU peak {fmt(a['gpu_peak_mb'])} -> {fmt(b['gpu_peak_mb'])} MB"
        lines.append(text + ".")
    return [*lines, ""] if lines else []


def runners_table(rows: list[dict]) -> list[str]:
    """Markdown lines for one (net, batch, steps) group: the runners side by side."""
    vmap = next((r for r in rows if r["runner"] == "vmap"), {})
    lines = [
        "| runner | wall s | decisions/s (env steps/s) | forwards executed / needed "
        "| speed-up vs vmap | peak RSS MB | GPU peak MB |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        labels = (("slots", "S"), ("env_slots", "P"), ("min_rows", "min rows"))
        opts = [f"{label} = {r[k]}" for k, label in labels if r.get(k)]
        name = r["runner"] + (f" ({', '.join(opts)})" if opts else "")
        lines.append(
            f"| {name} | {fmt(r.get('wall_s'))} | {fmt(r.get('env_steps_per_s'))} | "
            f"{_executed(r)} | {speedup(vmap.get('wall_s'), r.get('wall_s'))} | "
            f"{fmt(r.get('peak_rss_mb'))} | {fmt(r.get('gpu_peak_mb'))} |"
        )
    return [*lines, ""]


def env_lines(env: dict, measured: list[dict] = ()) -> list[str]:
    """Hardware and versions, one bullet line each; `measured`: reference rows timed here."""
    v = env.get("versions", {})
    versions = ", ".join(f"{k} {v[k]}" for k in v) or f"jax {env.get('jax', DASH)}"
    load = ", ".join(f"{x:.2f}" for x in env.get("loadavg", [])) or DASH
    cpu = env.get("cpu_model", DASH)
    if env.get("cpu_family") is not None:
        features = ", ".join(env.get("cpu_features", [])) or "none of AVX2 / AVX-512 / AMX"
        cpu += f" (family {env['cpu_family']}, model {env.get('cpu_model_number')}; {features})"
    return [
        f"- Date: {env.get('date', DASH)}. Backend {env.get('backend', DASH)}, device "
        f"{env.get('device', DASH)} ({env.get('device_kind', DASH)}).",
        f"- CPU: {cpu}, {env.get('cpu_count', DASH)} cores; load "
        f"average at start (1, 5, 15 min) {load}.",
        f"- Versions: {versions}; Python {env.get('python', DASH)}.",
        f"- Reference: {_reference_source(measured)}. Speed-up = reference time / our time.",
        "",
    ]


def _reference_source(measured: list[dict]) -> str:
    """Where the reference column comes from: measured torch rows, else the recorded ones."""
    if not measured:
        return REFERENCE_SOURCE
    versions = sorted(
        {f"torch {r.get('torch', DASH)}, {r.get('threads', DASH)} threads" for r in measured}
    )
    return (
        "`benchmarks/reference_torch.py` (the same planner in PyTorch, one call per guidance "
        f"pass), timed on this machine alongside ours ({'; '.join(versions)}); rows it did "
        f"not time: {REFERENCE_SOURCE}"
    )


def runs_table(runs: list[dict]) -> list[str]:
    """Markdown lines of the benchmark subprocesses: wall time, exit code, load average."""
    lines = ["| JSON | piece | wall s | exit code | load average before (1, 5, 15 min) |"]
    lines.append("| --- | --- | --- | --- | --- |")
    for r in runs:
        load = ", ".join(f"{x:.2f}" for x in r.get("loadavg_before", [])) or DASH
        lines.append(
            f"| {r.get('json')} | {r.get('piece')} | {fmt(r.get('wall_s'))} | "
            f"{r.get('rc', DASH)} | {load} |"
        )
    return [*lines, ""]


def build_table(rows: dict[str, list[dict]], env: dict, runs: list[dict] = ()) -> str:
    """The TABLE.md text for merged `rows` (from `load_rows`), `env` and the run records."""
    reference = rows.get("reference", [])
    lines = ["# Benchmarks", "", *env_lines(env, reference)]
    planner = rows.get("planner", [])
    if planner:
        lines += ["### Planner (median after warm-up; compile is AOT, apart)", ""]
        measured = measured_reference(reference)
        for config in dict.fromkeys(r["config"] for r in planner):
            mine = [r for r in planner if r["config"] == config]
            lines += planner_table(config, mine, measured=measured)
    if rows.get("train"):
        lines += [
            "### Training (full step: loss, grad, Adam, EMA)",
            "",
            *train_table(rows["train"]),
        ]
    runners = rows.get("runners", [])
    single = [r for r in runners if r.get("batch") == 1]
    if single:
        lines += ["### Closed loop, one episode (batch 1)", "", *closed_loop_table(single)]
        lines += memory_lines(single)
    groups = {}
    for r in runners:
        if r.get("batch") != 1:
            groups.setdefault((str(r.get("net")), r.get("batch"), r.get("steps")), []).append(r)
    for (net, b, t), group in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        lines += [f"### Runners: {net}, batch {b}, T = {t}", "", *runners_table(group)]
    if runs:
        lines += ["### Runs (each piece is its own process)", "", *runs_table(list(runs))]
    return "\n".join(lines).rstrip() + "\n"
