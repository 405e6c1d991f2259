"""One Markdown + HTML page per evaluate/sweep results folder.

  python -m experiments.report --results=results/hopper-medium-expert/sweep/stochastic_table

Writes `<results>/report.md` and `<results>/report.html`: a title (env, checkpoint and step,
epsilon, seeds × episodes, mode, date), the summary table (mean ± SE over seeds), the
calibration (source, thresholds), the plots of `<results>/plots/` (made first with
`plotting.plot_results` when that folder is missing and `--plots` is on), the command that
produced the run with its git commit, versions and machine (meta.json `argv`, `git`,
`versions`, `machine`: `rdm_jax.provenance`) and its config. Pure Python: the HTML is
written by hand, text escaped with `html.escape`.
"""

from __future__ import annotations

import glob
import html
import json
import math
import os
import urllib.parse
from typing import Any

from absl import app, flags, logging

from rdm_jax import integrity, provenance, records, results_io


def _num(x: Any, fmt: str) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return fmt.format(x)


def _pm(row: dict[str, Any], key: str, fmt: str = "{:.1f}") -> str:
    if f"{key}_mean" not in row:
        return "–"
    return f"{_num(row[f'{key}_mean'], fmt)} ± {_num(row.get(f'{key}_se'), fmt)}"


def table(rows: list[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """(header, cells) of the summary table; per-env-step steps only where the rows have them."""
    per_step = any("diffusion_steps_per_step_mean" in r for r in rows)
    tasks = records.has_success(rows)  # manipulation
    head = ["setting", "method", "seeds×eps"] + (["success", "success (any step)"] if tasks else [])
    head += ["norm. score", "return", "length"]
    head += ["diffusion steps / episode"] + (["diffusion steps / env step"] if per_step else [])
    head += ["plan / KL forwards", "future/scratch/past replans", "s/episode"]
    cells = []
    for r in rows:
        n_seeds = r.get("n_seeds") or 0
        eps = r.get("n_episodes", 0) // max(n_seeds, 1)
        line = [
            str(r["setting"]),
            str(r.get("method", "")),
            f"{n_seeds}×{eps}",
            *([_pm(r, "success", "{:.2f}"), _pm(r, "success_ever", "{:.2f}")] if tasks else []),
            _pm(r, "normalized_score"),
            _pm(r, "return"),
            _pm(r, "length"),
            _pm(r, "diffusion_steps", "{:.0f}"),
        ]
        if per_step:
            line.append(_pm(r, "diffusion_steps_per_step", "{:.2f}"))
        plan = _num(r.get("plan_forwards_mean"), "{:.0f}")
        kl = _num(r.get("kl_forwards_mean"), "{:.0f}")
        replans = "/".join(
            _num(r.get(f"replans_{k}_mean"), "{:.1f}") for k in ("future", "scratch", "past")
        )
        line += [f"{plan} / {kl}", replans, _num(r.get("wall_time_s_mean"), "{:.2f}")]
        cells.append(line)
    return head, cells


def _title(meta: dict[str, Any], results_dir: str) -> tuple[str, list[str]]:
    env = meta.get("env_name", "?")
    ckpt = meta.get("checkpoint", "?")
    step = meta.get("checkpoint_step")
    title = f"{env}: {ckpt}" + (f" @ step {step}" if step is not None else "")
    seeds = meta.get("seeds") or []
    facts = [
        f"results: {results_dir}",
        f"epsilon: {meta.get('epsilon', 'n/a')}",
        f"seeds × episodes: {len(seeds)} × {meta.get('episodes_per_seed', '?')}"
        + (f" (seeds {', '.join(map(str, seeds))})" if seeds else ""),
        f"mode: {meta.get('mode', 'n/a')}",
    ]
    if meta.get("disturbance", "none") != "none":  # manipulation (DisturbanceWrapper)
        facts.append(f"disturbance: {meta['disturbance']}")
    if meta.get("push"):  # random pushes (InterventionWrapper)
        facts.append(f"random pushes: p = {meta['push']['prob']}, scale {meta['push']['scale']}")
    if meta.get("episode_length") is not None:
        facts.append(f"episode length: {meta['episode_length']}")
    for key in ("date", "created", "timestamp"):
        if meta.get(key):
            facts.append(f"date: {meta[key]}")
            break
    return title, facts


def _calibration(meta: dict[str, Any]) -> list[str] | None:
    cal = meta.get("calibration")
    if not isinstance(cal, dict):
        return None
    keys = ("source", "future_threshold", "scratch_threshold", "future_quantile")
    keys += ("scratch_quantile", "scratch_margin", "seed", "episodes", "interval", "forwards")
    out = []
    for k in keys:
        if k in cal and cal[k] is not None:
            v = cal[k]
            out.append(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    if "source" not in cal:
        out.insert(0, "source: n/a")
    return out


def _command(meta: dict[str, Any]) -> str | None:
    """The recorded command as a shell line (`cd <cwd> && ` first unless the repo root)."""
    record = meta.get("argv")
    if not isinstance(record, dict):
        return None
    line = provenance.command_line(record)
    cwd = record.get("cwd", ".")
    return line if cwd in (".", "", None) else f"cd {cwd} && {line}"


def _provenance(meta: dict[str, Any]) -> list[str]:
    """Lines of the git commit, versions and machine recorded in meta.json."""
    out = []
    git = meta.get("git")
    if isinstance(git, dict):
        sha = git.get("sha") or "n/a"
        dirty = {True: " (uncommitted changes)", False: "", None: ""}[git.get("dirty")]
        out.append(f"git: {sha}{dirty}")
    versions = meta.get("versions")
    if isinstance(versions, dict):
        out.append("versions: " + ", ".join(f"{k} {v}" for k, v in versions.items() if v))
    m = meta.get("machine")
    if isinstance(m, dict):
        out.append(
            f"machine: {m.get('cpu') or 'n/a'}, {m.get('cores')} cores; jax backend "
            f"{m.get('backend')} ({m.get('device_count')} × {m.get('device_kind')})"
        )
    return out


def _config(meta: dict[str, Any]) -> str | None:
    if meta.get("config") is None:
        return None
    return json.dumps(meta["config"], indent=2, sort_keys=True, default=str)


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def build_report(results_dir: str, plots: bool = True) -> tuple[str, str]:
    """Writes `<results_dir>/report.md` and `report.html`; returns their paths.

    Args:
      results_dir: a folder written by `results_io.write_results` (summary.json, meta.json).
      plots: make `<results_dir>/plots/` with `plotting.plot_results` when it is missing.

    Raises:
      FileNotFoundError: `results_dir` holds no summary.json (or meta.json).
    """
    if not os.path.isfile(os.path.join(results_dir, "summary.json")):
        raise FileNotFoundError(
            f"{results_dir!r} holds no summary.json; expected a results folder written by "
            "experiments/evaluate.py or experiments/sweep.py."
        )
    res = results_io.load_results(results_dir)
    meta, rows = res["meta"], res["summary"]
    plot_dir = os.path.join(results_dir, "plots")
    if plots and not os.path.isdir(plot_dir):
        from rdm_jax import plotting  # Late: matplotlib only when plots are made.

        plotting.plot_results(results_dir)
    images = sorted(os.path.basename(p) for p in glob.glob(os.path.join(plot_dir, "*.png")))
    links = [("plots/" + urllib.parse.quote(name), name) for name in images]

    title, facts = _title(meta, results_dir)
    head, cells = table(rows)
    cal = _calibration(meta)
    command, origin = _command(meta), _provenance(meta)
    config = _config(meta)

    md = [f"# {title}", ""] + [f"- {f}" for f in facts] + ["", "## Summary (mean ± SE over seeds)"]
    md += ["", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    md += ["| " + " | ".join(_md_cell(c) for c in line) + " |" for line in cells]
    md += ["", "diffusion steps count every denoiser forward; plan / KL split them into plans"]
    md += ["(and repairs) and likelihood checks."]
    if cal:
        md += ["", "## Calibration", ""] + [f"- {c}" for c in cal]
    if links:
        md += ["", "## Plots", ""] + [f"![{name}]({url})\n" for url, name in links]
    if command or origin:
        md += ["", "## Command", ""]
        md += ["```sh", command, "```", ""] if command else []
        md += [f"- {line}" for line in origin]
    if config:
        md += ["", "## Config", "", "```json", config, "```"]
    md_text = "\n".join(md).rstrip() + "\n"

    e = html.escape
    h = [
        "<!DOCTYPE html>",
        '<html><head><meta charset="utf-8">',
        f"<title>{e(title)}</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
        "td:first-child,td:nth-child(2){text-align:left}img{max-width:48%;margin:4px}</style>",
        "</head><body>",
        f"<h1>{e(title)}</h1>",
        "<ul>" + "".join(f"<li>{e(f)}</li>" for f in facts) + "</ul>",
        "<h2>Summary (mean ± SE over seeds)</h2>",
        "<table>",
        "<tr>" + "".join(f"<th>{e(c)}</th>" for c in head) + "</tr>",
    ]
    h += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in line) + "</tr>" for line in cells]
    h += ["</table>"]
    if cal:
        h += ["<h2>Calibration</h2>", "<ul>" + "".join(f"<li>{e(c)}</li>" for c in cal) + "</ul>"]
    if links:
        h += ["<h2>Plots</h2>", "<div>"]
        h += [f'<img src="{e(url)}" alt="{e(name)}" title="{e(name)}">' for url, name in links]
        h += ["</div>"]
    if command or origin:
        h += ["<h2>Command</h2>"]
        h += [f"<pre><code>{e(command)}</code></pre>"] if command else []
        h += ["<ul>" + "".join(f"<li>{e(line)}</li>" for line in origin) + "</ul>"]
    if config:
        h += ["<h2>Config</h2>", "<details><summary>config (meta.json)</summary>"]
        h += [f"<pre><code>{e(config)}</code></pre>", "</details>"]
    h += ["</body></html>"]
    html_text = "\n".join(h) + "\n"

    md_path = os.path.join(results_dir, "report.md")
    html_path = os.path.join(results_dir, "report.html")
    integrity.write_atomic(md_path, md_text)
    integrity.write_atomic(html_path, html_text)
    return md_path, html_path


def define_flags() -> None:
    """The script's flags (defined only when run as a script)."""
    flags.DEFINE_string("results", None, "Folder written by evaluate.py or sweep.py.")
    flags.DEFINE_bool("plots", True, "Make <results>/plots/ first where it is missing.")
    flags.mark_flags_as_required(["results"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    for path in build_report(flags.FLAGS.results, flags.FLAGS.plots):
        logging.info("Wrote %s", path)
        print(path, flush=True)


if __name__ == "__main__":
    define_flags()
    app.run(main)
