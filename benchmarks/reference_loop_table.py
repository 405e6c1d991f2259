"""Tabulates a `scripts/reference_loop_side_by_side.sh` folder: summary.json, TABLE.md, meta.json.

Reads the rounds' `ours_b{1,64}_r<r>.json` (bench_runners.py) and `reference_b{1,64}_r<r>.json`
(reference_loop.py) and reports, per batch and runner, decisions/s (one decision per env
step), forwards per decision and ms per forward, with the ratio ours / reference per round
and its median and range over the rounds:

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


def _load(out: str, side: str, batch: int) -> dict[int, dict]:
    """{round: the JSON of `side` ("ours" / "reference") at `batch`} of folder `out`."""
    found = {}
    for path in glob.glob(os.path.join(out, f"{side}_b{batch}_r*.json")):
        r = int(re.search(r"_r(\d+)\.json$", path).group(1))
        with open(path) as f:
            found[r] = json.load(f)
    return found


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
        runs=len(rows),
    )
    return out


def _median(rounds: list[dict], side: str, key: str) -> float:
    """Median over the rounds of `key` of `side` (a runner or "reference")."""
    return statistics.median(e[side][key] for e in rounds)


def summarize(out: str) -> dict:
    """Per batch: each round's rows and, per runner, the median ratio over the rounds."""
    batches = {}
    for batch in (1, 64):
        ours, ref = _load(out, "ours", batch), _load(out, "reference", batch)
        rounds = sorted(set(ours) & set(ref))
        per_round, ratios = [], {}
        for r in rounds:
            reference = _reference(ref[r]["rows"])
            entry = dict(round=r, reference=reference)
            for row in ours[r]["rows"]:
                mine = _ours(row)
                mine["ratio"] = mine["decisions_per_s"] / reference["decisions_per_s"]
                mine["cpu_ratio"] = mine["decisions_per_cpu_s"] / reference["decisions_per_cpu_s"]
                entry[row["runner"]] = mine
                ratios.setdefault(row["runner"], []).append(mine["ratio"])
            per_round.append(entry)
        if not rounds:
            continue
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
        batches[str(batch)] = dict(rounds=per_round, median=summary)
    return batches


def table(batches: dict) -> str:
    """Markdown: one row per (batch, runner) with the medians over the rounds."""
    lines = [
        "| batch | runner | decisions/s (median) | reference decisions/s | ours / reference "
        "(range) | per CPU-second: ours / reference, ratio | forwards / decision ours / "
        "reference | ms / forward ours / reference |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for batch, b in batches.items():
        med, rounds = b["median"], b["rounds"]
        ref_fpd = _median(rounds, "reference", "forwards_per_decision")
        ref_ms = _median(rounds, "reference", "ms_per_forward")
        for runner in (k for k in med if k != "reference"):
            fpd = _median(rounds, runner, "forwards_per_decision")
            ms = _median(rounds, runner, "ms_per_forward")
            m = med[runner]
            lines.append(
                f"| {batch} | {runner} | {m['decisions_per_s']:.0f} | "
                f"{med['reference']['decisions_per_s']:.0f} | {m['ratio_median']:.2f}× "
                f"({m['ratio_min']:.2f}–{m['ratio_max']:.2f}) | {m['decisions_per_cpu_s']:.0f} / "
                f"{med['reference']['decisions_per_cpu_s']:.0f}, {m['cpu_ratio_median']:.2f}× | "
                f"{fpd:.2f} / {ref_fpd:.2f} | "
                f"{ms:.3f} / {ref_ms:.3f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="The folder of the side-by-side runs.")
    p.add_argument("--command", default=None, help="The command that made the folder.")
    a = p.parse_args()
    batches = summarize(a.out)
    ref_any = next(iter(_load(a.out, "reference", 1).values()), None)
    ours_any = next(iter(_load(a.out, "ours", 1).values()), None)
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(batches, f, indent=1)
    with open(os.path.join(a.out, "TABLE.md"), "w") as f:
        f.write(table(batches))
    script, *args = (a.command or "").split() or [None]
    meta = provenance.provenance(None)
    meta["argv"] = dict(module=None, script=script, args=args, cwd=".")
    meta.update(
        reference_env=None if ref_any is None else ref_any["env"],
        ours_env=None if ours_any is None else ours_any["env"],
        parity_max_abs_diff=None if ref_any is None else ref_any["parity"],
        setting=None if ref_any is None else ref_any["setting"],
    )
    with open(os.path.join(a.out, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(table(batches), end="")


if __name__ == "__main__":
    main()
