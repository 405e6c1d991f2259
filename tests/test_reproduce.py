"""experiments/reproduce.py: rerun a results folder's recorded command and compare exactly.

The end-to-end test evaluates an untrained tiny planner (experiments/configs/tiny.py shapes,
saved in-process without its SHA256SUMS, so the run needs --allow_unverified) with
`python -m experiments.evaluate`, then reruns it with `experiments.reproduce`: the rerun
matches; after one number of the recorded summary.json is changed it reports a mismatch
naming that key.
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from experiments import from_config, reproduce
from experiments.configs import tiny
from rdm_jax import checkpoint as ckpt
from rdm_jax import integrity, results_io, training
from rdm_jax.data import normalizers as norm_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "experiments", "configs", "tiny.py")


def _env():
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    cache = jax.config.jax_compilation_cache_dir  # set by conftest.py
    if cache:
        env.update(
            JAX_COMPILATION_CACHE_DIR=cache,
            JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
            JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        )
    return env


def _run(module, *args):
    return subprocess.run(
        [sys.executable, "-m", f"experiments.{module}", *args],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=900,
    )


def _tiny_checkpoint(workdir: str) -> str:
    """An untrained planner of the tiny config's shapes for maze2d-umaze: its step folder."""
    config = tiny.get_config()
    mc = from_config.model_config(config, 4, 2)
    tc = from_config.train_config(config)
    rng = np.random.default_rng(0)
    obs = rng.uniform([0.5, 0.5, -5, -5], [3.5, 3.5, 5, 5], (64, 4)).astype(np.float32)
    act = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    kind = config.data.normalizer
    norms = {
        "observations": norm_lib.fit_normalizer(kind, obs),
        "actions": norm_lib.fit_normalizer(kind, act),
    }
    state = training.init_train_state(mc, tc)
    return ckpt.save_checkpoint(workdir, state, model_config=mc, train_config=tc, normalizers=norms)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """(results folder, step folder) of a tiny evaluation run with --allow_unverified."""
    workdir = str(tmp_path_factory.mktemp("wd"))
    step_dir = _tiny_checkpoint(workdir)
    os.remove(os.path.join(step_dir, integrity.SUMS_FILE))
    args = [
        f"--config={TINY}",
        f"--workdir={workdir}",
        "--config.eval.methods=('diffuser',)",
        "--tensorboard=False",
    ]
    refused = _run("evaluate", *args)
    assert refused.returncode != 0
    assert f"{step_dir} has no SHA256SUMS" in refused.stderr
    assert "--allow_unverified" in refused.stderr
    ran = _run("evaluate", *args, "--allow_unverified")
    assert ran.returncode == 0, ran.stderr[-4000:]
    return os.path.join(workdir, "eval", "eval"), step_dir


@pytest.mark.slow
def test_rerun_matches_then_names_the_changed_key(evaluated, capsys):
    folder, _ = evaluated
    with open(os.path.join(folder, "meta.json")) as f:
        meta = json.load(f)
    assert meta["argv"]["module"] == "experiments.evaluate"
    assert "--allow_unverified" in meta["argv"]["args"]
    assert meta["argv"]["args"][0] == "--config=experiments/configs/tiny.py"  # repo-relative
    assert meta["git"]["sha"] is None or len(meta["git"]["sha"]) == 40
    assert meta["versions"]["jax"] == jax.__version__
    assert meta["machine"]["backend"] == "cpu"

    assert reproduce.run_rerun(folder) == reproduce.EXIT_SAME
    assert f"Reproduced {folder}" in capsys.readouterr().out

    summary = results_io.load_results(folder)["summary"]
    setting = summary[0]["setting"]
    summary[0]["return_mean"] += 0.5
    results_io.write_json(os.path.join(folder, "summary.json"), summary)
    proc = _run("reproduce", folder)  # the command line, as a user runs it
    assert proc.returncode == reproduce.EXIT_DIFFERENT, proc.stderr[-4000:]
    assert "1 difference(s)" in proc.stdout
    assert f"summary.json [{setting}] return_mean: recorded " in proc.stdout


@pytest.mark.slow
def test_replay_reads_episodes_csv_where_episodes_json_is_not_kept(evaluated, tmp_path):
    import shutil

    folder, _ = evaluated
    copy = str(tmp_path / "csv_only")
    shutil.copytree(folder, copy)
    os.remove(os.path.join(copy, "episodes.json"))  # git-ignored: absent in a fresh clone
    lines = reproduce.replay(copy, episodes=1, allow_unverified=True)
    assert lines and all(x.endswith(": same") for x in lines), lines
    # A changed recorded return is named, field and values.
    path = os.path.join(copy, "episodes.csv")
    with open(path) as f:
        text = f.read().splitlines()
    header = text[0].split(",")
    row = text[1].split(",")
    col = header.index("return")
    row[col] = repr(float(row[col]) + 1.0)
    with open(path, "w") as f:
        f.write("\n".join([text[0], ",".join(row), *text[2:]]) + "\n")
    lines = reproduce.replay(copy, episodes=1, allow_unverified=True)
    assert any("return " in x and not x.endswith(": same") for x in lines), lines
    os.remove(path)
    with pytest.raises(FileNotFoundError, match=r"holds neither episodes\.json nor episodes\.csv"):
        reproduce.replay(copy, episodes=1, allow_unverified=True)


def test_folder_without_a_recorded_command_exits_2_naming_it(tmp_path, capsys):
    folder = tmp_path / "old"
    folder.mkdir()
    assert reproduce.run_rerun(str(folder)) == reproduce.EXIT_NOT_RECORDED
    assert f"{folder} holds no meta.json" in capsys.readouterr().err
    (folder / "meta.json").write_text(json.dumps({"env_name": "point", "argv": None}))
    assert reproduce.run_rerun(str(folder)) == reproduce.EXIT_NOT_RECORDED
    err = capsys.readouterr().err
    assert f"{folder}/meta.json records no command to rerun" in err and "--mode=replay" in err


def test_rerun_args_move_the_workdir_and_pin_the_checkpoint():
    record = {"module": "experiments.evaluate", "args": ["--config=c.py", "--workdir=wd"]}
    assert reproduce.rerun_args(record, "/tmp/new") == [
        "--config=c.py",
        "--workdir=/tmp/new",
        "--checkpoint=wd",  # the checkpoint defaulted to the recorded workdir
    ]
    record["args"] = ["--workdir", "wd", "--checkpoint=ck", "--name=n"]
    assert reproduce.rerun_args(record, "/tmp/new") == [
        "--workdir=/tmp/new",
        "--checkpoint=ck",
        "--name=n",
    ]
    demo = {"module": "experiments.demo", "args": ["--config=d.py"]}  # default workdir
    assert reproduce.rerun_args(demo, "/tmp/new") == ["--config=d.py", "--workdir=/tmp/new"]


def test_comparison_is_exact_and_names_keys(tmp_path):
    assert reproduce.same_value([1.0, {"a": None}], [1.0, {"a": None}])
    assert not reproduce.same_value(0.0, -0.0)  # bit-equal, not just ==
    assert not reproduce.same_value(1, 1.0)
    rows = [{"setting": "rdm", "return_mean": 1.5, "wall_time_s_mean": 0.1, "n_seeds": 2}]
    other = [{"setting": "rdm", "return_mean": 1.5000000000000002, "wall_time_s_mean": 9.0}]
    assert reproduce.compare_summaries(rows, [dict(rows[0], wall_time_s_mean=5.0)]) == []
    assert reproduce.compare_summaries(rows, other) == [
        "summary.json [rdm] return_mean: recorded 1.5, rerun 1.5000000000000002",
        "summary.json [rdm] n_seeds: only in the recorded row",
    ]
    assert reproduce.compare_summaries(rows, []) == [
        "summary.json: setting 'rdm' recorded, not in the rerun"
    ]
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    a.write_text("setting,seed,episode,return,wall_time_s\nrdm,1,0,2.5,0.1\n")
    b.write_text("setting,seed,episode,return,wall_time_s\nrdm,1,0,2.25,0.3\n")
    assert reproduce.compare_episodes_csv(str(a), str(a)) == []
    assert reproduce.compare_episodes_csv(str(a), str(b)) == [
        "episodes.csv [rdm, seed 1, episode 0] return: recorded 2.5, rerun 2.25"
    ]
