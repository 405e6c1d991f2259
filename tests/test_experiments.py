"""The experiment scripts end to end on the tiny config: train → evaluate → plot (+ sweep).

The scripts run as subprocesses (`python -m experiments.<script>`, absl flags, `--config.x=y`
overrides) sharing the tests' persistent compilation cache; bad-input checks call the
scripts' functions in-process (same code path, no interpreter start-up per case).
"""

import importlib
import json
import os
import re
import shutil
import subprocess
import sys

import jax
import ml_collections
import numpy as np
import pytest

from experiments import demo as demo_script
from experiments import evaluate as evaluate_script
from experiments import from_config, results_folder
from experiments import sweep as sweep_script
from experiments import train as train_script
from experiments.configs import tiny
from rdm_jax import checkpoint as ckpt
from rdm_jax import evaluation, plotting, results_io, summaries
from rdm_jax import records as records_lib
from rdm_jax import replan as rp
from rdm_jax.data import generate, write_d4rl
from rdm_jax.envs.wrappers import InterventionWrapper, RandomIntervention

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "experiments", "configs", "tiny.py")
pytestmark = pytest.mark.slow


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


def run(module, *args, ok=True):
    proc = subprocess.run(
        [sys.executable, "-m", f"experiments.{module}", *args],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=900,
    )
    if ok and proc.returncode != 0:
        raise AssertionError(f"{module} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("data") / "maze2d-umaze-2k.hdf5")
    # Default chunking, as the demo generates it (one compiled scan for both).
    write_d4rl(path, generate.generate_dataset("maze2d-umaze", 2000, seed=0))
    return path


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory, dataset):
    workdir = str(tmp_path_factory.mktemp("wd"))
    cfg = [f"--config={TINY}", f"--workdir={workdir}"]
    train = run("train", *cfg, f"--config.dataset={dataset}")
    ev = run(
        "evaluate",
        *cfg,
        "--config.eval.episode_length=24",
        "--config.eval.calibration_source=in_use",
    )
    results = os.path.join(workdir, "eval", "eval")
    plot = run("plot", f"--results={results}")
    return workdir, results, train, ev, plot


def _json(path):
    with open(path) as f:
        return json.load(f)


def test_train_evaluate_plot_end_to_end(pipeline):
    workdir, results, train, ev, plot = pipeline
    c = tiny.get_config()
    # train: checkpoints at save_every and at the end; progress lines with steps/s and ETA.
    assert ckpt.latest_step(workdir) == c.train.num_steps
    assert "steps/s, ETA" in train.stderr
    history = _json(os.path.join(workdir, "train_history.json"))
    assert [h["step"] for h in history] == [20, 40, 60]
    # TensorBoard: the logged scalars are the history's (simple_value is a float32).
    tb = summaries.read_summaries(os.path.join(workdir, summaries.TENSORBOARD_SUBDIR)).scalars
    assert tb["train/loss"] == {h["step"]: float(np.float32(h["loss"])) for h in history}
    assert tb["train/loss_diffusion"] == {
        h["step"]: float(np.float32(h["diffusion_loss"])) for h in history
    }
    assert "train/loss_inverse" not in tb  # the maze planner has no inverse-dynamics model
    assert {"train/grad_norm", "train/ema_decay", "train/learning_rate"} <= set(tb)
    # evaluate: per-episode records, JSON and CSV, for methods × seeds × episodes.
    n = len(c.eval.methods) * len(c.eval.seeds) * c.eval.episodes_per_seed
    episodes = _json(os.path.join(results, "episodes.json"))
    assert len(episodes) == n and all(tuple(r) == records_lib.RECORD_FIELDS for r in episodes)
    with open(os.path.join(results, "episodes.csv")) as f:
        lines = f.read().splitlines()
    assert lines[0].split(",") == list(records_lib.RECORD_FIELDS) and len(lines) == n + 1
    assert {r["method"] for r in episodes} == set(c.eval.methods)
    assert {r["seed"] for r in episodes} == set(c.eval.seeds)
    for r in episodes:
        assert r["length"] == 24 and r["finite"]
        assert isinstance(r["normalized_score"], float)  # maze2d-umaze has D4RL references
        assert r["keeps"] + r["replans_future"] + r["replans_scratch"] + r["replans_past"] == 24
    # Open-loop Diffuser, H = 8, T = 24: plans from scratch at t = 0, 7, 14, 21 (the plan is
    # exhausted at index H-1 = 7), N_s = 8 forwards each: 4 × 8 = 32 diffusion steps.
    diffuser = [r for r in episodes if r["method"] == "diffuser"]
    assert {(r["diffusion_steps"], r["replans_scratch"]) for r in diffuser} == {(32, 4)}
    summary = _json(os.path.join(results, "summary.json"))
    assert [r["method"] for r in summary] == list(c.eval.methods)
    for r in summary:
        assert r["n_seeds"] == 2 and r["return_se"] is not None
        assert {"normalized_score_mean", "diffusion_steps_mean", "wall_time_s_mean"} <= set(r)
    assert "norm. score" in ev.stdout and "diffuser-s0" in ev.stdout  # the printed table
    # TensorBoard: per setting the summary means at step 0; the KL histogram of RDM's log.
    tb = summaries.read_summaries(os.path.join(results, summaries.TENSORBOARD_SUBDIR))
    for r in summary:
        for m in summaries.EVAL_METRICS:
            want = float(np.float32(r[f"{m}_mean"]))
            assert tb.scalars[f"eval/{r['setting']}/{m}"] == {0: want}
    rdm_setting = next(r["setting"] for r in summary if r["method"] == "rdm")
    rdm_log, _ = results_io.load_log(os.path.join(results, "logs", f"{rdm_setting}.npz"))
    assert tb.histograms[f"eval/{rdm_setting}/kl"][0].num == summaries.finite_kl(rdm_log).size > 0
    assert "evaluate: 4/4 episodes" in ev.stderr  # progress
    meta = _json(os.path.join(results, "meta.json"))
    assert meta["push"] is None  # no random pushes unless eval.push_prob / push_scale say so
    cal = meta["calibration"]
    # In-use calibration (the maze config's): the KL of every checked step of the open-loop
    # calibration episodes, H = 8, T = 24: 20 checks each (none at the scratch plans of
    # t = 0, 7, 14, 21).
    assert cal["source"] == "in_use" and cal["interval"] == c.eval.calibration_interval == 0
    assert len(cal["kl"]) == c.eval.calibration_episodes * 20
    # Forwards: per episode 4 scratch plans (N_s = 8) + 20 checks (|I| = 3) = 92.
    assert cal["forwards"] == c.eval.calibration_episodes * (4 * 8 + 20 * 3)
    charged = meta["calibration_forwards"]  # once per setting, for the calibrated ones
    assert charged == {k: cal["forwards"] if k.startswith("rdm") else 0 for k in charged}
    rdm = next(v for k, v in meta["settings"].items() if k.startswith("rdm"))
    assert rdm["future_threshold"] == cal["future_threshold"]
    assert rdm["scratch_threshold"] == cal["scratch_threshold"]
    # plot: the PNGs exist and are non-empty.
    pngs = sorted(os.listdir(os.path.join(results, "plots")))
    rdm_label = next(k for k in meta["settings"] if k.startswith("rdm"))
    want = ["budget.png", "budget_per_step.png", "budget_plan.png", f"kl_{rdm_label}.png"]
    want.append("maze_diffuser-s0.png")
    assert pngs == sorted([*want, f"maze_{rdm_label}.png"])
    for p in pngs:
        assert os.path.getsize(os.path.join(results, "plots", p)) > 5000
    assert len([x for x in plot.stdout.split() if x.endswith(".png")]) == 6


def test_train_resumes_and_refuses_other_configs(pipeline, tmp_path):
    workdir = str(tmp_path / "wd")
    shutil.copytree(pipeline[0], workdir)
    cfg = tiny.get_config()
    cfg.dataset = ckpt.read_meta(workdir)["extra"]["dataset"]
    assert int(train_script.train(cfg, workdir).step) == 60  # already done: no-op
    cfg.train.num_steps = 70
    tb_dir = os.path.join(workdir, summaries.TENSORBOARD_SUBDIR)
    tb_files = os.listdir(tb_dir)
    # resumed from 60, without TensorBoard: no new event file
    assert int(train_script.train(cfg, workdir, tensorboard=False).step) == 70
    assert ckpt.latest_step(workdir) == 70
    assert os.listdir(tb_dir) == tb_files
    for key, value, msg in (
        ("model.dim", 16, "dim: saved 8 vs requested 16"),
        ("train.learning_rate", 0.5, "learning_rate: saved 0.001"),
        ("data.normalizer", "gaussian", "sequence_config: saved"),
    ):
        other = cfg.copy_and_resolve_references()
        section, field = key.split(".")
        other[section][field] = value
        with pytest.raises(ValueError, match=msg):
            train_script.train(other, workdir)
        assert ckpt.latest_step(workdir) == 70  # nothing overwritten
    cfg.train.num_steps = 20
    state = train_script.train(cfg, workdir, overwrite=True)  # starts over
    assert int(state.step) == 20 and ckpt.latest_step(workdir) == 20
    # Its event file (purge step 0) hides the first run's steps 20, 40 and 60.
    loss = summaries.read_summaries(tb_dir).scalars["train/loss"]
    assert len(os.listdir(tb_dir)) == 2 and list(loss) == [20]
    assert loss[20] == float(
        np.float32(_json(os.path.join(workdir, "train_history.json"))[0]["loss"])
    )


def test_train_refuses_a_workdir_another_run_holds(pipeline, tmp_path):
    workdir = str(tmp_path / "wd")
    shutil.copytree(pipeline[0], workdir)
    cfg = tiny.get_config()
    cfg.dataset = ckpt.read_meta(workdir)["extra"]["dataset"]
    with train_script.workdir_lock(workdir):  # another run's lock (flock: per open file)
        with pytest.raises(train_script.WorkdirBusyError, match=f"pid {os.getpid()}"):
            train_script.train(cfg, workdir)
        busy = pytest.raises(train_script.WorkdirBusyError, match="another training run")
        with busy, train_script.workdir_lock(workdir):
            pass
    assert ckpt.latest_step(workdir) == 60  # nothing written while refused
    assert int(train_script.train(cfg, workdir).step) == 60  # released: runs (a no-op here)
    with train_script.workdir_lock(workdir):  # and train released it again
        pass


def test_train_warm_starts_from_an_export(pipeline, tmp_path):
    workdir = pipeline[0]
    export = str(tmp_path / "export")
    ckpt.export_planner(workdir, export, dtype="float16")
    cfg = tiny.get_config()
    cfg.dataset = ckpt.read_meta(workdir)["extra"]["dataset"]
    cfg.train.num_steps = 60  # = the export's step: nothing to train, the warm state returns
    state = train_script.train(cfg, str(tmp_path / "wd"), init_from=export)
    exported = ckpt.load_checkpoint(export).params
    assert int(state.step) == 60
    for tree in (state.params, state.ema_params):
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(exported), strict=True):
            np.testing.assert_array_equal(np.asarray(a), b)
    cfg.train.num_steps = 70  # continues: 10 more steps from the exported weights
    state = train_script.train(cfg, str(tmp_path / "wd2"), init_from=export)
    assert int(state.step) == 70 and ckpt.latest_step(str(tmp_path / "wd2")) == 70
    other = cfg.copy_and_resolve_references()
    other.model.dim = 16
    with pytest.raises(ValueError, match=r"init_from=.*expected"):
        train_script.train(other, str(tmp_path / "wd3"), init_from=export)


def test_bad_input_fails_clearly_before_any_work(pipeline, tmp_path, dataset):
    workdir, results = pipeline[:2]
    cfg = tiny.get_config()
    cfg.eval.episode_length = 24
    before = os.path.getmtime(os.path.join(results, "episodes.json"))
    with pytest.raises(FileExistsError, match="already holds results"):
        evaluate_script.run_evaluation(cfg, workdir)
    assert os.path.getmtime(os.path.join(results, "episodes.json")) == before
    bad = cfg.copy_and_resolve_references()
    bad.eval.methods = ("rdm", "rdx")
    with pytest.raises(ValueError, match="Unknown replanning method 'rdx'"):
        evaluate_script.run_evaluation(bad, workdir, name="x")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate_script.run_evaluation(cfg, str(tmp_path / "missing"))
    bad = cfg.copy_and_resolve_references()
    bad.eval.calibration_seed = cfg.eval.seeds[0]
    with pytest.raises(ValueError, match="also an evaluation seed"):
        evaluate_script.run_evaluation(bad, workdir, name="x")
    bad = cfg.copy_and_resolve_references()
    bad.env_name = "hopper"
    with pytest.raises(ValueError, match="plans for env 'maze2d-umaze'"):
        evaluate_script.run_evaluation(bad, workdir, name="x")
    with pytest.raises(ValueError, match="--name"):
        evaluate_script.run_evaluation(cfg, workdir, name="../x")
    assert not os.path.exists(os.path.join(workdir, "eval", "x", "episodes.json"))
    bad = cfg.copy_and_resolve_references()
    bad.env_name = "maze3d"
    bad.dataset = dataset
    with pytest.raises(ValueError, match="Unknown environment 'maze3d'"):
        train_script.train(bad, str(tmp_path / "t"))
    with pytest.raises(ValueError, match=r"config\.dataset is empty"):
        train_script.train(cfg, str(tmp_path / "t"))
    cfg.dataset = str(tmp_path / "none.hdf5")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        train_script.train(cfg, str(tmp_path / "t"))
    proc = run("plot", f"--results={tmp_path}", ok=False)
    assert proc.returncode != 0 and "holds no episodes.json" in proc.stderr


def test_sweep_writes_a_budget_grid(pipeline):
    workdir = pipeline[0]
    cfg = tiny.get_config()
    cfg.eval.episode_length = 24
    # The evaluation's RDM point (same calibration, plans logged): its compiled executable
    # is shared through the persistent cache. The grid itself is tested in test_evaluation.
    cfg.sweep.rdm_quantiles = ((0.9, 0.99),)
    cfg.sweep.dd_intervals = ()
    cfg.sweep.log_plans = True
    _, rows, out = sweep_script.run_sweep(cfg, workdir, tensorboard=False)
    assert out == os.path.join(workdir, "sweep", "sweep")
    assert not os.path.exists(os.path.join(out, summaries.TENSORBOARD_SUBDIR))
    meta = _json(os.path.join(out, "meta.json"))
    (label,) = meta["settings"]
    assert [r["setting"] for r in rows] == [label] and label.startswith("rdm")
    assert meta["settings"][label]["future_threshold"] == meta["calibration"]["future_threshold"]
    assert len(_json(os.path.join(out, "episodes.json"))) == len(cfg.sweep.seeds)
    paths = plotting.plot_results(out)
    assert os.path.getsize(os.path.join(out, "plots", "budget.png")) > 5000
    assert len(paths) == 5  # budget (all forwards, per step, plan forwards), kl, maze


def test_demo_trains_when_nothing_is_shipped_and_uses_a_shipped_checkpoint(
    pipeline, tmp_path, monkeypatch
):
    cfg = tiny.get_config()
    cfg.eval.episode_length = 24  # the evaluation's shapes: compiled code is shared
    cfg.eval.methods = ("rdm",)  # one method is enough to check the wiring
    workdir = str(tmp_path / "demo")
    assert demo_script.shipped_checkpoint(cfg.demo.checkpoint_name) is None
    rows, paths, _ = demo_script.run_demo(cfg, workdir)
    assert ckpt.latest_step(workdir) == cfg.train.num_steps  # it trained
    assert [r["method"] for r in rows] == list(cfg.eval.methods)
    assert all(os.path.getsize(p) > 5000 for p in paths) and len(paths) == 5  # 3 budgets, kl, maze
    assert os.path.isfile(os.path.join(workdir, "data", "maze2d-umaze-n2000-s0.hdf5"))
    # A shipped checkpoint is used as is: no data, no training; evaluation gets its path
    # (run_evaluation itself is tested above, so it is recorded here, not run again).
    calls = []
    monkeypatch.setattr(demo_script, "shipped_checkpoint", lambda name: "/shipped/planner")
    nothing = evaluation.EvalResult([], {}, {}, {}, np.array([[100, 0]]))
    monkeypatch.setattr(
        evaluate_script,
        "run_evaluation",
        lambda *args, **kw: calls.append((args, kw)) or (nothing, [], "/out"),
    )
    monkeypatch.setattr(plotting, "plot_results", lambda out, **kw: calls.append(kw) or [out])
    other = str(tmp_path / "demo2")
    cfg.demo.shipped_replan = ml_collections.ConfigDict({"n_future": 3})
    assert demo_script.run_demo(cfg, other)[:2] == ([], ["/out"])
    assert calls[0][0][1:3] == (other, "/shipped/planner")
    assert calls[0][0][0].replan.n_future == 3  # the shipped model's replanning settings
    assert calls[1]["episode"] == 0 and "docs/results.md" in calls[1]["note"]  # no logs: row 0
    assert not os.path.exists(other)  # nothing generated, trained or written


@pytest.mark.parametrize("name", ["base", "maze2d", "locomotion", "manipulation", "tiny", "demo"])
def test_configs_build_every_method_and_document_every_field(name):
    mod = importlib.import_module(f"experiments.configs.{name}")
    c = mod.get_config()
    dims = (11, 3) if c.env_name == "hopper" else (4, 2)
    mc = from_config.model_config(c, *dims)
    from_config.sequence_config(c)
    from_config.train_config(c)
    for m in rp.METHODS:
        from_config.replan_config(c, m).validate_for(mc.n_diffusion_steps, mc.horizon)
    # A comment on every field: on the assignment's line or on the line right above it.
    with open(mod.__file__) as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        if re.match(r"^\s+c\.[\w.]+ = ", line):
            assert "#" in line or lines[i - 1].strip().startswith("#"), (name, line)


def test_random_pushes_come_from_eval_config(pipeline):
    workdir = pipeline[0]
    c = tiny.get_config()
    c.eval.push_prob, c.eval.push_scale = 0.2, 1.5
    _, eval_env = from_config.load_for_eval(c, workdir)
    assert isinstance(eval_env.env, InterventionWrapper)
    assert eval_env.env.random == RandomIntervention(0.2, "push", 1.5)
    assert results_folder.push_meta(c) == {"prob": 0.2, "scale": 1.5}
    c.eval.push_scale = 0.0
    with pytest.raises(ValueError, match=r"push_prob=0\.2, push_scale=0\.0"):
        from_config.load_for_eval(c, workdir)


def test_load_for_eval_refuses_a_scratch_chain_shorter_than_the_planners(pipeline):
    """A planner trained with N steps, evaluated with N_s != N, is refused by name."""
    workdir = pipeline[0]
    c = tiny.get_config()
    from_config.load_for_eval(c, workdir)  # N_s = N = 8: loads
    c.replan.n_scratch = 4
    with pytest.raises(ValueError, match=r"n_scratch=4 but .* N=8 .*n_scratch=8"):
        from_config.load_for_eval(c, workdir)


def test_scheduler_options_come_from_eval_and_need_scheduler_mode():
    c = tiny.get_config()
    assert from_config.scheduler_options(c) is None  # mode "map"
    c.eval.mode = "scheduler"
    assert from_config.scheduler_options(c) == {}  # zeros: the scheduler's defaults
    c.eval.env_slots, c.eval.min_rows = 8, 4
    assert from_config.scheduler_options(c) == {"env_slots": 8, "min_rows": 4}
    c.eval.slots = -1
    with pytest.raises(ValueError, match=r"eval.slots must be >= 0 .*got -1"):
        from_config.scheduler_options(c)
    c.eval.slots, c.eval.mode = 0, "vmap"
    with pytest.raises(ValueError, match=r"eval.env_slots=8 needs eval.mode='scheduler'"):
        from_config.scheduler_options(c)
