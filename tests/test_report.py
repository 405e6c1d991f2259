"""experiments/report.py: one Markdown + HTML page per results folder (toy env, no MJX).

The results folder is written as evaluate.py does it: `evaluation.evaluate` of the oracle
planner (the evaluation fixture of tests/toys.py), then `results_io.write_results`. The
point env has no D4RL reference scores (normalized score NaN), so the fixture sets each
record's normalized score by hand (50 + return + seed) before writing, to give the table a
non-trivial mean ± SE.
"""

import html
import html.parser
import os
import pathlib
import re
import urllib.parse

import pytest
from toys import EVAL_ENV as ENV
from toys import EVAL_LOADED as LOADED
from toys import EVAL_MODEL as MODEL
from toys import EVAL_SEEDS as SEEDS
from toys import EVAL_SETTINGS as SETTINGS

from experiments import report
from rdm_jax import evaluation, provenance, results_io

ROOT = provenance.REPO_ROOT
# The command the fixture's folder records (as `python -m experiments.evaluate` sets argv).
ARGV = [
    os.path.join(ROOT, "experiments", "evaluate.py"),
    f"--config={os.path.join(ROOT, 'experiments', 'configs', 'tiny.py')}",
    "--workdir=/elsewhere/wd",
]


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("report") / "eval")
    result = evaluation.evaluate(LOADED, SETTINGS, ENV, SEEDS, 2, model=MODEL, log_plans=True)
    for rec in result.records:
        rec["normalized_score"] = 50.0 + rec["return"] + rec["seed"]
    meta = {
        "env_name": "point",
        "checkpoint": "ckpt/point",
        "checkpoint_step": 7,
        "epsilon": 0.0,
        "seeds": list(SEEDS),
        "episodes_per_seed": 2,
        "mode": "map",
        "calibration": {"source": "in_use", "future_threshold": 0.05, "scratch_threshold": 50.0},
        "config": {"eval": {"methods": ["rdm", "dd", "diffuser"], "note": "<a & b>"}},
    }
    cwd = os.getcwd()
    os.chdir(ROOT)  # as the scripts are run: from the repository root
    try:
        results_io.write_results(out, result, meta, argv=ARGV)
    finally:
        os.chdir(cwd)
    return out


class _Text(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.text, self.imgs, self.tags = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.imgs.append(dict(attrs)["src"])

    def handle_data(self, data):
        self.text.append(data)


def test_report_table_plots_and_config(results_dir):
    md_path, html_path = report.build_report(results_dir)
    assert (md_path, html_path) == (
        os.path.join(results_dir, "report.md"),
        os.path.join(results_dir, "report.html"),
    )
    rows = results_io.load_results(results_dir)["summary"]
    assert len(rows) == len(SETTINGS)
    md = pathlib.Path(md_path).read_text()
    assert md.startswith("# point: ckpt/point @ step 7\n")
    assert "seeds × episodes: 2 × 2" in md and "source: in_use" in md
    # One table row per setting, with its normalized score mean ± SE.
    table_rows = [
        ln
        for ln in md.splitlines()
        if ln.startswith("| ") and "setting" not in ln and "---" not in ln
    ]
    assert len(table_rows) == len(rows)
    for line, r in zip(table_rows, rows, strict=True):
        cells = [c.strip() for c in line.strip("|").split(" | ")]
        assert cells[0] == r["setting"] and cells[1] == r["method"]
        score = f"{r['normalized_score_mean']:.1f} ± {r['normalized_score_se']:.1f}"
        assert cells[3] == score
        assert cells[6].startswith(f"{r['diffusion_steps_mean']:.0f} ± ")
        assert f"{r['diffusion_steps_per_step_mean']:.2f}" in cells[7]
    # The plots were made (plots/ was missing) and every image link names an existing file.
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert links and any(lk.endswith("budget.png") for lk in links)
    for lk in links:
        assert os.path.isfile(os.path.join(results_dir, urllib.parse.unquote(lk))), lk
    assert '"note": "<a & b>"' in md
    # The recorded command (repository-relative), git commit, versions and machine.
    meta = results_io.load_results(results_dir)["meta"]
    assert meta["argv"]["module"] == "experiments.evaluate"
    assert meta["argv"]["args"][1] == "--workdir=/elsewhere/wd"
    assert ROOT + os.sep not in pathlib.Path(results_dir, "meta.json").read_text()
    command = provenance.command_line(meta["argv"])
    assert command == (
        "python -m experiments.evaluate --config=experiments/configs/tiny.py "
        "--workdir=/elsewhere/wd"
    )
    assert command in md and "## Command" in md
    assert f"git: {meta['git']['sha'] or 'n/a'}" in md and f"jax {meta['versions']['jax']}" in md
    assert f"machine: {meta['machine']['cpu'] or 'n/a'}" in md

    page = pathlib.Path(html_path).read_text()
    parser = _Text()
    parser.feed(page)
    parser.close()
    text = "".join(parser.text)
    assert {"table", "details", "summary", "pre"} <= set(parser.tags)
    for r in rows:
        assert r["setting"] in text
        assert f"{r['normalized_score_mean']:.1f} ± {r['normalized_score_se']:.1f}" in text
        assert f"{r['return_mean']:.1f} ± " in text
    assert sorted(parser.imgs) == sorted(links)
    assert html.escape("<a & b>") in page and '"note": "<a & b>"' in text
    assert command in text


def test_report_without_plots_flag_writes_no_plots(results_dir, tmp_path):
    out = tmp_path / "copy"
    out.mkdir()
    for name in ("summary.json", "meta.json", "episodes.json"):
        (out / name).write_text(pathlib.Path(results_dir, name).read_text())
    md_path, _ = report.build_report(str(out), plots=False)
    assert not (out / "plots").exists()
    assert "## Plots" not in pathlib.Path(md_path).read_text()


def test_report_of_a_folder_without_summary_raises_with_its_path(tmp_path):
    missing = str(tmp_path / "nothing-here")
    with pytest.raises(FileNotFoundError, match=re.escape(missing)) as err:
        report.build_report(missing)
    assert "summary.json" in str(err.value)
