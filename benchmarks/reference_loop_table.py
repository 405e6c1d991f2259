"""Tabulates a `scripts/reference_loop_side_by_side.sh` folder: summary.json, TABLE.md, meta.json.

Reads the rounds' `ours_b{1,64}_r<r>.json` (bench_runners.py) and the reference loop's
(reference_loop.py): `reference_b{1,64}_r<r>.json`, one process, and, where the folder has
them, `reference_split_b{1,64}_r<r>_p<k>.json`, the same episodes split over processes that
ran at the same time (one per core; merged: decisions summed, wall the slowest part's). It
reports, per reference run, batch and runner, decisions/s (one decision per env step),
forwards per decision and ms per forward, with the ratio ours / reference per round and its
median and range over the rounds:

  python benchmarks/reference_loop_table.py --out=results/benchmarks/cpu/<date>-reference-loop \
      --command="scripts/reference_loop_side_by_side.sh <out>"
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import statistics

from rdm_jax import provenance

# The reference runs a folder may hold: file prefix -> how the table names it.
REFERENCE_SIDES = {"reference": "one process", "reference_split": "processes at once"}


def _load(out: str, side: str, batch: int) -> dict[int, dict]:
    """{round: the JSON of `side` ("ours" or a `REFERENCE_SIDES` key) at `batch`} of folder
    `out`. A round run as parts (`..._r<r>_p<k>.json`) comes merged (`merge_parts`); a
    round's variants (`..._r<r>_<name>.json`: ours with bf16 operands `_bf16`, narrow ticks
    `_mr8`, both `_bf16_mr8`) add their rows to its JSON's."""
    found, parts, variants = {}, {}, {}
    for path in sorted(glob.glob(os.path.join(out, f"{side}_b{batch}_r*.json"))):
        m = re.search(r"_r(\d+)(?:_p(\d+)|_([a-z0-9]+(?:_[a-z0-9]+)*))?\.json$", path)
        with open(path) as f:
            data = json.load(f)
        r = int(m.group(1))
        if m.group(2) is not None:
            parts.setdefault(r, {})[int(m.group(2))] = data
        elif m.group(3) is not None:
            variants.setdefault(r, []).append(data)
        else:
            found[r] = data
    for r, ps in parts.items():
        found[r] = merge_parts([ps[k] for k in sorted(ps)])
    for r, vs in variants.items():
        if r in found:
            found[r] = dict(
                found[r], rows=found[r]["rows"] + [row for v in vs for row in v["rows"]]
            )
    return found


def _label(row: dict) -> str:
    """A bench_runners.py row's runner, with its matmul operands where not float32 and its
    narrowest network call (`min_rows`) where set."""
    label = row["runner"]
    if row.get("matmul_dtype") not in (None, "float32"):
        label += f", {row['matmul_dtype']}"
    if row.get("min_rows"):
        label += f", min rows {row['min_rows']}"
    return label


def merge_parts(parts: list[dict]) -> dict:
    """One reference_loop.py JSON from P of them that ran at the same time on other cores
    (the same setting, disjoint seeds): row i of the result is the parts' rows i together,
    with decisions, forwards, CPU time and decision counts summed and the wall time the
    slowest part's, so decisions/s is what the P processes did as one run.

    Raises:
      ValueError: no parts, or parts with different numbers of rows or settings.
    """
    if not parts:
        raise ValueError("merge_parts needs at least one part; got none.")
    lengths = sorted({len(p["rows"]) for p in parts})
    if len(lengths) != 1:
        raise ValueError(f"Parts have {lengths} rows; expected the same number in each.")
    if any(p["setting"] != parts[0]["setting"] for p in parts):
        raise ValueError("Parts ran different settings; expected one setting.")
    rows = []
    for group in zip(*(p["rows"] for p in parts), strict=True):
        wall = max(r["wall_s"] for r in group)
        cpu = sum(r["cpu_s"] for r in group)
        n = sum(r["decisions"] for r in group)
        calls = sum(r["forwards"] for r in group)
        counts = {
            k: sum(r["decision_counts"][k] for r in group) for k in group[0]["decision_counts"]
        }
        episodes = sum(r["episodes"] for r in group)
        rows.append(
            dict(
                group[0],
                episodes=episodes,
                wall_s=wall,
                cpu_s=cpu,
                cpu_over_wall=cpu / wall,
                env_steps=n,
                env_steps_per_s=n / wall,
                decisions=n,
                decisions_per_s=n / wall,
                decision_counts=counts,
                kl_checks=sum(r["kl_checks"] for r in group),
                network_calls=calls,
                forwards=calls,
                forwards_per_decision=calls / n,
                ms_per_forward=1e3 * wall / max(calls, 1),
                episode_steps=[s for r in group for s in r["episode_steps"]],
                mean_return=sum(r["mean_return"] * r["episodes"] for r in group) / episodes,
                processes=len(group),
            )
        )
    return dict(parts[0], rows=rows, processes=len(parts))


def _ours(row: dict) -> dict:
    """decisions/s, forwards per decision and ms per forward of a bench_runners.py row."""
    n, fw = row["env_steps"], row["forwards_executed"]
    cpu = statistics.median(row["cpu_s"])
    return dict(
        wall_s=row["wall_s"],
        cpu_s=cpu,
        decisions_per_cpu_s=n / cpu,
        decisions=n,
        decisions_per_s=n / row["wall_s"],
        forwards=fw,
        forwards_needed=row["forwards_needed"],
        forwards_per_decision=fw / n,
        ms_per_forward=1e3 * row["wall_s"] / fw,
        compile_s=row["compile_s"],
        mean_return=row["mean_return"],
    )


def _reference(rows: list[dict]) -> dict:
    """The same fields of reference_loop.py's rows (the median run by decisions/s)."""
    row = sorted(rows, key=lambda r: r["decisions_per_s"])[len(rows) // 2]
    keys = ("wall_s", "decisions", "decisions_per_s", "forwards", "forwards_per_decision")
    out = {k: row[k] for k in keys}
    out.update(
        cpu_s=row["cpu_s"],
        decisions_per_cpu_s=row["decisions"] / row["cpu_s"],
        ms_per_forward=row["ms_per_forward"],
        mean_return=row["mean_return"],
        cpu_over_wall=row["cpu_over_wall"],
        decision_counts=row["decision_counts"],
        threads=row.get("threads", 1),
        processes=row.get("processes", 1),
        runs=len(rows),
    )
    return out


def _median(rounds: list[dict], side: str, key: str) -> float:
    """Median over the rounds of `key` of `side` (a runner or "reference")."""
    return statistics.median(e[side][key] for e in rounds)


def _against(ours: dict[int, dict], ref: dict[int, dict]) -> dict | None:
    """Each round's rows and, per runner, the median ratio over the rounds (None: no round
    has both sides)."""
    rounds = sorted(set(ours) & set(ref))
    per_round, ratios = [], {}
    for r in rounds:
        reference = _reference(ref[r]["rows"])
        entry = dict(round=r, reference=reference)
        for row in ours[r]["rows"]:
            mine = _ours(row)
            mine["ratio"] = mine["decisions_per_s"] / reference["decisions_per_s"]
            mine["cpu_ratio"] = mine["decisions_per_cpu_s"] / reference["decisions_per_cpu_s"]
            mine["devices"] = row.get("devices", 1)
            entry[_label(row)] = mine
            ratios.setdefault(_label(row), []).append(mine["ratio"])
        per_round.append(entry)
    if not rounds:
        return None
    ref_rate = _median(per_round, "reference", "decisions_per_s")
    summary = dict(reference=dict(decisions_per_s=ref_rate))
    summary["reference"]["decisions_per_cpu_s"] = _median(
        per_round, "reference", "decisions_per_cpu_s"
    )
    for runner, rs in ratios.items():
        summary[runner] = dict(
            decisions_per_s=_median(per_round, runner, "decisions_per_s"),
            ratio_median=statistics.median(rs),
            ratio_min=min(rs),
            ratio_max=max(rs),
            decisions_per_cpu_s=_median(per_round, runner, "decisions_per_cpu_s"),
            cpu_ratio_median=_median(per_round, runner, "cpu_ratio"),
        )
    return dict(rounds=per_round, median=summary)


def summarize(out: str) -> dict:
    """{reference side: {batch: each round's rows and, per runner, the median ratio over
    the rounds}} for the `REFERENCE_SIDES` the folder holds."""
    sides = {}
    for side in REFERENCE_SIDES:
        batches = {}
        for batch in (1, 64):
            found = _against(_load(out, "ours", batch), _load(out, side, batch))
            if found is not None:
                batches[str(batch)] = found
        if batches:
            sides[side] = batches
    return sides


def _reference_run(rounds: list[dict], side: str) -> str:
    """How the reference ran, e.g. "one process, 1 thread" or "2 processes at once, 1 thread
    each"."""
    ref = rounds[0]["reference"]
    threads = f"{ref['threads']} thread" + ("s" if ref["threads"] != 1 else "")
    if side == "reference":
        return f"one process, {threads}"
    return f"{ref['processes']} {REFERENCE_SIDES[side]}, {threads} each"


def table(sides: dict) -> str:
    """Markdown: one row per (reference run, batch, runner) with the medians over the rounds."""
    lines = [
        "| reference run | batch | runner | decisions/s (median) | reference decisions/s | "
        "ours / reference (range) | per CPU-second: ours / reference, ratio | forwards / "
        "decision ours / reference | ms / forward ours / reference |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for side, batches in sides.items():
        for batch, b in batches.items():
            med, rounds = b["median"], b["rounds"]
            ref_fpd = _median(rounds, "reference", "forwards_per_decision")
            ref_ms = _median(rounds, "reference", "ms_per_forward")
            for runner in (k for k in med if k != "reference"):
                fpd = _median(rounds, runner, "forwards_per_decision")
                ms = _median(rounds, runner, "ms_per_forward")
                m = med[runner]
                lines.append(
                    f"| {_reference_run(rounds, side)} | {batch} | {runner} | "
                    f"{m['decisions_per_s']:.0f} | "
                    f"{med['reference']['decisions_per_s']:.0f} | {m['ratio_median']:.2f}× "
                    f"({m['ratio_min']:.2f}–{m['ratio_max']:.2f}) | "
                    f"{m['decisions_per_cpu_s']:.0f} / "
                    f"{med['reference']['decisions_per_cpu_s']:.0f}, "
                    f"{m['cpu_ratio_median']:.2f}× | {fpd:.2f} / {ref_fpd:.2f} | "
                    f"{ms:.3f} / {ref_ms:.3f} |"
                )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="The folder of the side-by-side runs.")
    p.add_argument(
        "--command",
        default=None,
        help="The command that made the folder (leading VAR=value words: its environment).",
    )
    a = p.parse_args()
    sides = summarize(a.out)
    found = [_load(a.out, side, b) for side in REFERENCE_SIDES for b in (1, 64)]
    ref_any = next((v for f in found for v in f.values()), None)
    ours_any = next((v for b in (1, 64) for v in _load(a.out, "ours", b).values()), None)
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(sides, f, indent=1)
    with open(os.path.join(a.out, "TABLE.md"), "w") as f:
        f.write(table(sides))
    words = (a.command or "").split()
    lead = next((i for i, w in enumerate(words) if "=" not in w), len(words))
    env = dict(w.split("=", 1) for w in words[:lead])  # VAR=value words before the script
    script, *args = words[lead:] or [None]
    meta = provenance.provenance(None)
    meta["argv"] = dict(module=None, script=script, args=args, cwd=".", env=env)
    meta.update(
        reference_env=None if ref_any is None else ref_any["env"],
        ours_env=None if ours_any is None else ours_any["env"],
        parity_max_abs_diff=None if ref_any is None else ref_any["parity"],
        setting=None if ref_any is None else ref_any["setting"],
    )
    with open(os.path.join(a.out, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(table(sides), end="")


if __name__ == "__main__":
    main()
