"""The benchmark harness: tables and speed-ups from rows, --table_only, bench_training."""

import json
import math
import os
import subprocess
import sys

import jax
import pytest

BENCH = os.path.join(os.path.dirname(__file__), "..", "benchmarks")
sys.path.insert(0, os.path.abspath(BENCH))

import bench_training  # noqa: E402
import harness  # noqa: E402
import harness_tables as ht  # noqa: E402

from rdm_jax import model as model_lib  # noqa: E402

HARNESS = os.path.join(BENCH, "harness.py")


def _planner_row(config, batch, **fields):
    return dict(config=config, batch=batch, **fields)


def _line(table: str, *starts: str) -> str:
    """The one table line that starts with `| starts[0] | starts[1] |...`."""
    prefix = "| " + " | ".join(starts) + " |"
    hits = [ln for ln in table.splitlines() if ln.startswith(prefix)]
    assert len(hits) == 1, (prefix, table)
    return hits[0]


def test_speedup_is_reference_over_ours():
    # 30 ms / 20 ms = 1.50; 12.4 s / 10 s = 1.24; a 200 ms forward vs 30 ms = 0.15.
    assert ht.speedup(30.0, 20.0) == "1.50×"
    assert ht.speedup(12.4, 10.0) == "1.24×"
    assert ht.speedup(30.0, 200.0) == "0.15×"
    assert ht.speedup(None, 20.0) == ht.DASH
    assert ht.speedup(30.0, None) == ht.DASH
    assert ht.speedup(30.0, math.nan) == ht.DASH


def test_planner_table_ratios_and_missing_values():
    # Guided: step 40 ms = 2 forwards of 20 ms. In-plan: 10 s / (200 steps × 2) = 25 ms.
    rdm = _planner_row(
        "rdm_locomotion",
        1,
        ms_per_forward=20.0,
        step_ms=40.0,
        step_compile_s=1.5,
        plan_s=10.0,
        plan_steps=200,
        repair_s=2.0,
        repair_steps=40,
    )
    table = "\n".join(ht.planner_table("rdm_locomotion", [rdm]))
    fwd = _line(table, "ms per denoiser forward", "1")
    assert fwd == "| ms per denoiser forward | 1 | 20.0 | 1.50 | 30.0 | 1.50× |"
    assert _line(table, "ms per forward inside a plan", "1").startswith(
        "| ms per forward inside a plan | 1 | 25.0 |"
    )
    # 12.4 / 10 = 1.24; 2.6 / 2 = 1.30; the plan's compile time was not measured.
    assert _line(table, "s per plan from scratch (N = 200)", "1").endswith(
        "| 10.0 | — | 12.4 | 1.24× |"
    )
    assert _line(table, "s per 40-step repair", "1").endswith("| 2.00 | — | 2.60 | 1.30× |")
    # The KL check was not measured: ours and the ratio are "—", the reference stays.
    kl = _line(table, "ms per likelihood check (|I| = 3)", "1")
    assert kl.startswith("| ms per likelihood check (|I| = 3) | 1 | — | — | 65.0")
    assert kl.endswith("| — |")

    # Diffuser batch 64 without a plan (skipped on CPU); batch 1 not measured at all.
    dif = _planner_row("diffuser_hopper", 64, ms_per_forward=66.0, step_ms=66.0)
    table = "\n".join(ht.planner_table("diffuser_hopper", [dif]))
    # 33 / 66 = 0.50; the plan's reference 0.72 s stays beside "—".
    assert _line(table, "ms per denoiser forward", "64").endswith("| 66.0 | — | 33.0 | 0.50× |")
    assert _line(table, "s per plan from scratch (N = 20)", "64").endswith("| — | — | 0.720 | — |")
    assert _line(table, "ms per denoiser forward", "1").endswith("| — | — | 5.30 | — |")
    # A whole table through build_table: both configurations get a section.
    full = ht.build_table({"planner": [rdm, dif]}, env={})
    assert "#### diffuser_hopper" in full and "#### rdm_locomotion" in full


def test_measured_reference_rows_replace_the_recorded_ones():
    ours = _planner_row(
        "rdm_locomotion", 1, ms_per_forward=20.0, step_ms=40.0, plan_s=10.0, plan_steps=200
    )
    # The torch planner, timed alongside: forward 25 ms, a guided step 50 ms (two calls),
    # plan 15 s -> in-plan 15 s / (200 × 2) = 37.5 ms per forward.
    torch_row = dict(
        config="rdm_locomotion",
        batch=1,
        impl="torch",
        torch="9.1",
        threads=2,
        ms_per_forward=25.0,
        step_ms=50.0,
        plan_s=15.0,
        plan_steps=200,
        kl_ms=80.0,
    )
    rows = ht.load_rows([("p.json", {"rows": [ours]}), ("r.json", {"rows": [torch_row]})])
    assert len(rows["planner"]) == 1 and len(rows["reference"]) == 1
    table = ht.build_table(rows, env={})
    # 25 / 20 = 1.25 (not the recorded 30 ms); 15 / 10 = 1.50; in-plan 37.5 / 25 = 1.50.
    assert _line(table, "ms per denoiser forward", "1").endswith("| 25.0 | 1.25× |")
    assert _line(table, "s per plan from scratch (N = 200)", "1").endswith("| 15.0 | 1.50× |")
    assert _line(table, "ms per forward inside a plan", "1").endswith("| 37.5 | 1.50× |")
    # The measured KL row carries no "one forward at batch 3" note. A measured batch
    # replaces the recorded one whole: the recorded 2.6 s repair is gone with it.
    assert _line(table, "ms per likelihood check (|I| = 3)", "1").endswith("| 80.0 | — |")
    assert "s per 40-step repair" not in table
    assert "reference_torch.py" in table and "torch 9.1, 2 threads" in table
    # Without measured rows the recorded source is named.
    assert ht.REFERENCE_SOURCE in ht.build_table({"planner": [ours]}, env={})


def test_bf16_variants_are_compared_with_their_base_configs_reference():
    import planner_configs

    assert planner_configs.reference_config("rdm_locomotion_bf16") == "rdm_locomotion"
    assert planner_configs.reference_config("rdm_locomotion") == "rdm_locomotion"
    spec = planner_configs.CONFIGS["dd_hopper_bf16"]
    assert spec["model"] == {
        **planner_configs.CONFIGS["dd_hopper"]["model"],
        "matmul_dtype": "bfloat16",
    }
    model_lib.ModelConfig(**spec["model"])  # a valid config
    mine = _planner_row("rdm_locomotion_bf16", 64, plan_s=100.0, plan_steps=200)
    torch_row = dict(config="rdm_locomotion", batch=64, impl="torch", plan_s=230.0)
    rows = ht.load_rows([("p.json", {"rows": [mine]}), ("r.json", {"rows": [torch_row]})])
    table = ht.build_table(rows, env={})
    assert "#### rdm_locomotion_bf16" in table
    assert _line(table, "s per plan from scratch (N = 200)", "64").endswith("| 230 | 2.30× |")


def test_merge_later_file_wins_and_sources_listed():
    a = {"rows": [_planner_row("dd_hopper", 64, ms_per_forward=100.0, kl_ms=900.0)]}
    b = {"rows": [_planner_row("dd_hopper", 64, ms_per_forward=90.0, plan_s=50.0)]}
    rows = ht.load_rows([("a.json", a), ("b.json", b)])
    (row,) = rows["planner"]
    assert row["ms_per_forward"] == 90.0 and row["kl_ms"] == 900.0 and row["plan_s"] == 50.0
    assert row["sources"] == ["a.json", "b.json"]
    assert rows["train"] == [] and rows["runners"] == []


def test_runner_tables_speedup_and_memory_growth():
    base = dict(net="ckpt", physics="gym", forwards_needed=100, forwards_executed=150)
    runners = [
        dict(base, runner="vmap", batch=64, steps=100, wall_s=10.0, peak_rss_mb=900.0),
        dict(base, runner="scheduler", batch=64, steps=100, wall_s=4.0, peak_rss_mb=950.0),
        dict(base, runner="map", batch=1, steps=250, wall_s=5.0, peak_rss_mb=300.0),
        dict(base, runner="map", batch=1, steps=1000, wall_s=20.0, peak_rss_mb=350.0),
    ]
    rows = ht.load_rows([("r.json", {"rows": runners, "thresholds": [0.1, 0.2]})])
    table = ht.build_table(rows, env={})
    # vmap 10 s / scheduler 4 s = 2.50; vmap against itself 1.00.
    assert _line(table, "scheduler").split(" | ")[4] == "2.50×"
    assert _line(table, "vmap").split(" | ")[4] == "1.00×"
    assert "150 / 100" in _line(table, "scheduler")
    # Peak RSS 350 - 300 = 50 MB over T = 250 -> 1000.
    assert "(growth 50.0 MB)" in table
    assert "### Runners: ckpt, batch 64, T = 100" in table
    # A train row without compile time shows "—".
    rows["train"] = [dict(config="x", batch=8, train_steps_per_s=2.0, train_step_ms=500.0)]
    assert "| x | 8 | 2.00 | 500 | — | — |" in ht.build_table(rows, env={})
    # Run records (a failed one included) are listed with their exit code and load.
    run = dict(json="a.json", piece="planner", wall_s=12.0, rc=1, loadavg_before=[1, 0.5, 0.25])
    assert "| a.json | planner | 12.0 | 1 | 1.00, 0.50, 0.25 |" in ht.build_table(rows, {}, [run])


def test_table_only_end_to_end(tmp_path):
    env = dict(backend="cpu", device="cpu:0", cpu_model="Test CPU", versions={"jax": "9.9"})
    files = {
        "env.json": env,
        "planner_rdm_locomotion_b1.json": {
            "rows": [_planner_row("rdm_locomotion", 1, ms_per_forward=15.0, step_ms=30.0)]
        },
        "train_rdm_locomotion.json": {
            "rows": [dict(config="rdm_locomotion", batch=64, train_steps_per_s=0.5)]
        },
    }
    for name, data in files.items():
        (tmp_path / name).write_text(json.dumps(data))
    out = subprocess.run(
        [sys.executable, HARNESS, "--table_only", f"--out={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    table = (tmp_path / "TABLE.md").read_text()
    # 30 ms reference / 15 ms = 2.00.
    assert "| ms per denoiser forward | 1 | 15.0 | — | 30.0 | 2.00× |" in table
    assert "| rdm_locomotion | 64 | 0.500 |" in table
    assert "Test CPU" in table and "jax 9.9" in table
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["env"]["cpu_model"] == "Test CPU"
    assert len(summary["rows"]["planner"]) == 1 and len(summary["rows"]["train"]) == 1


def test_bad_pieces_names_the_value():
    with pytest.raises(ValueError, match="bogus"):
        harness.parse_choices(["planner", "bogus"], harness.PIECES, "pieces")
    with pytest.raises(ValueError, match="0"):
        harness.parse_batches(["1", "0"])
    out = subprocess.run(
        [sys.executable, HARNESS, "--pieces=planner,bogus", "--table_only", "--out=/nonexistent"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0 and "bogus" in out.stdout + out.stderr


def test_plan_commands_dedupes_and_passes_flags():
    jobs = harness.plan_commands(
        ["planner", "closed_loop", "memory"],
        ["diffuser_hopper"],
        [1, 64],
        repeats=3,
        measure=["forward", "plan"],
        skip_plan_above=1,
        train_steps=5,
        checkpoint="ckpt",
        closed_loop_steps=1000,
        memory_steps=[250, 1000],
        runner_batch=64,
        runner_steps=100,
    )
    names = [name for _, name, _ in jobs]
    # Memory episodes run full length (--ignore_done), so they are not the closed-loop run.
    assert names == [
        "planner_diffuser_hopper_b1_fp.json",
        "planner_diffuser_hopper_b64_fp.json",
        "runners_map_b1_T1000.json",
        "runners_map_b1_T250_full.json",
        "runners_map_b1_T1000_full.json",
    ]
    assert "--ignore_done" in jobs[3][2] and "--ignore_done" not in jobs[2][2]
    argv = jobs[1][2]
    assert "--batch=64" in argv and "--skip_plan_above=1" in argv and "--repeats=3" in argv
    assert "--measure=forward" in argv and "--measure=plan" in argv
    assert "--checkpoint=ckpt" in jobs[2][2] and "--runners=map" in jobs[2][2]
    assert all(argv[0] == sys.executable for _, _, argv in jobs)
    # The reference piece runs reference_torch.py with the torch interpreter.
    (job,) = harness.plan_commands(
        ["reference"],
        ["dd_hopper"],
        [64],
        repeats=2,
        measure=["forward", "kl", "repair"],
        skip_plan_above=1,
        train_steps=5,
        checkpoint="",
        closed_loop_steps=10,
        memory_steps=[10],
        runner_batch=4,
        runner_steps=5,
        torch_python="/opt/torch/bin/python",
    )
    piece, name, argv = job
    assert (piece, name) == ("reference", "reference_dd_hopper_b64_fkr.json")
    assert argv[0] == "/opt/torch/bin/python" and argv[1].endswith("reference_torch.py")
    assert "--batch=64" in argv and "--repeats=2" in argv and "--measure=kl" in argv


def test_bench_training_tiny():
    mc = model_lib.ModelConfig(
        env_name="toy",
        obs_dim=2,
        act_dim=2,
        horizon=8,
        n_diffusion_steps=10,
        dim=8,
        dim_mults=(1, 2),
        condition="returns",
        inv_hidden_dim=16,
    )
    row = bench_training.benchmark_training(mc, batch=4, steps=4, chunks=2, name="tiny")
    assert row["config"] == "tiny" and row["batch"] == 4 and row["steps"] == 4
    assert len(row["chunk_steps_per_s"]) == 2
    assert math.isfinite(row["train_steps_per_s"]) and row["train_steps_per_s"] > 0
    assert row["train_step_ms"] == pytest.approx(1e3 / row["train_steps_per_s"])
    assert row["train_compile_s"] > 0 and math.isfinite(row["loss"])
    # Parameter count, independently: denoiser + inverse dynamics of a fresh init.
    params = jax.eval_shape(lambda k: model_lib.init_params(mc, k), jax.random.PRNGKey(0))
    assert row["params"] == sum(a.size for a in jax.tree.leaves(params))
    with pytest.raises(ValueError, match="steps=1, chunks=2"):
        bench_training.benchmark_training(mc, batch=4, steps=1, chunks=2)
    with pytest.raises(ValueError, match="nope"):
        bench_training.run("nope")


def test_interleave_rounds_pairs_ours_with_the_reference_per_round():
    planner = ("planner", "planner_dd_hopper_b1.json", ["py", "bench_planner.py"])
    reference = ("reference", "reference_dd_hopper_b1.json", ["torch", "reference_torch.py"])
    other = ("planner", "planner_rdm_locomotion_b1.json", ["py", "bench_planner.py"])
    train = ("train", "train_dd_hopper.json", ["py", "bench_training.py"])
    jobs = harness.interleave_rounds([planner, other, reference, train], 2)
    names = [name for _, name, _ in jobs]
    # Per round: each configuration's planner then its reference; other pieces once, last.
    assert names == [
        "planner_dd_hopper_b1_r0.json",
        "reference_dd_hopper_b1_r0.json",
        "planner_rdm_locomotion_b1_r0.json",
        "planner_dd_hopper_b1_r1.json",
        "reference_dd_hopper_b1_r1.json",
        "planner_rdm_locomotion_b1_r1.json",
        "train_dd_hopper.json",
    ]
    assert jobs[1][2] == reference[2]
    assert harness.interleave_rounds([planner, train], 1) == [planner, train]
    with pytest.raises(ValueError, match="rounds 0"):
        harness.interleave_rounds([planner], 0)


def test_rounds_combine_as_medians_and_the_speedup_as_paired_ratios():
    # Ours 10, 20, 12 s; the reference 15, 26, 30 s: per-round ratios 1.5, 1.3, 2.5.
    files = [
        (
            "planner_rdm_locomotion_b1.json",
            {"rows": [_planner_row("rdm_locomotion", 1, plan_s=99.0, plan_steps=200, kl_ms=50.0)]},
        )
    ]
    for r, (ours, theirs) in enumerate([(10.0, 15.0), (20.0, 26.0), (12.0, 30.0)]):
        mine = _planner_row("rdm_locomotion", 1, plan_s=ours, plan_steps=200)
        torch_row = dict(config="rdm_locomotion", batch=1, impl="torch", plan_s=theirs)
        files += [
            (f"planner_rdm_locomotion_b1_r{r}.json", {"rows": [mine]}),
            (f"reference_rdm_locomotion_b1_r{r}.json", {"rows": [torch_row]}),
        ]
    rows = ht.load_rows(files)
    (row,), (ref,) = rows["planner"], rows["reference"]
    # Medians over rounds win over the file without a round; its other fields stay.
    assert row["plan_s"] == 12.0 and ref["plan_s"] == 26.0 and row["kl_ms"] == 50.0
    assert row["rounds"] == 3 and row["per_round"]["plan_s"] == {0: 10.0, 1: 20.0, 2: 12.0}
    assert row["plan_steps"] == 200 and row["sources"][0] == "planner_rdm_locomotion_b1.json"
    assert len(row["sources"]) == 4
    table = ht.build_table(rows, env={})
    # The median of the paired ratios (1.5), not 26 / 12 = 2.17 from the medians.
    plan = _line(table, "s per plan from scratch (N = 200)", "1")
    assert plan.endswith("| 12.0 | — | 26.0 | 1.50× (1.30–2.50, 3 rounds) |")
    # Without per-round values on both sides, the ratio of the medians.
    assert ht.paired_speedup(ref, {"plan_s": 12.0}, "plan_s") is None


def test_parse_cpuinfo_names_family_model_and_fast_path_flags():
    text = (
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
        "model name\t: AMD EPYC\nflags\t\t: fpu sse2 avx2 fma vaes\n\n"
        "processor\t: 1\ncpu family\t: 26\nmodel name\t: Other\nflags\t\t: avx512f\n"
    )
    info = harness.parse_cpuinfo(text)
    # The first processor only; Zen 3 and Zen 5 share the name, so the numbers tell them apart.
    assert info == dict(
        cpu_model="AMD EPYC", cpu_family=25, cpu_model_number=1, cpu_features=["avx2", "fma"]
    )
    assert harness.parse_cpuinfo("")["cpu_model"] == "unknown"
    env = dict(info, backend="cpu", cpu_count=2)
    line = next(x for x in ht.env_lines(env) if x.startswith("- CPU:"))
    assert line.startswith("- CPU: AMD EPYC (family 25, model 1; avx2, fma), 2 cores")


def _reference_json(decisions, wall, forwards, ret, episodes, threads=1, setting="s"):
    """A reference_loop.py JSON with one row (decisions over `wall` s, `forwards` calls)."""
    counts = dict(keep=decisions - 2, future=1, scratch=1)
    row = dict(
        impl="torch_reference_loop",
        episodes=episodes,
        steps=decisions // episodes,
        wall_s=wall,
        cpu_s=wall,
        cpu_over_wall=1.0,
        env_steps=decisions,
        env_steps_per_s=decisions / wall,
        decisions=decisions,
        decisions_per_s=decisions / wall,
        decision_counts=counts,
        kl_checks=decisions - 1,
        network_calls=forwards,
        forwards=forwards,
        forwards_per_decision=forwards / decisions,
        ms_per_forward=1e3 * wall / forwards,
        episode_steps=[decisions // episodes] * episodes,
        mean_return=ret,
        threads=threads,
    )
    return dict(env=dict(threads=threads), setting=setting, parity={}, rows=[row])


def _ours_json(decisions, wall, runner="scheduler", devices=1, matmul_dtype=None, min_rows=None):
    """A bench_runners.py JSON with one row of `runner` (decisions over `wall` s)."""
    row = dict(
        runner=runner,
        matmul_dtype=matmul_dtype,
        min_rows=min_rows,
        env_steps=decisions,
        wall_s=wall,
        cpu_s=[wall],
        forwards_executed=6 * decisions,
        forwards_needed=5 * decisions,
        compile_s=1.0,
        mean_return=1.0,
        devices=devices,
    )
    return dict(env={}, rows=[row])


def test_reference_loop_table_merges_processes_run_at_once(tmp_path):
    import reference_loop_table as rlt

    # Two processes at once: 3,200 decisions each in 20 s and 25 s -> 6,400 in 25 s (256/s);
    # one process of 6,400 in 40 s (160/s); ours 6,400 in 1.6 s (4,000/s): 15.6x and 25x.
    parts = [
        _reference_json(3200, 20.0, 16000, 500.0, 16),
        _reference_json(3200, 25.0, 17000, 530.0, 16),
    ]
    for p, part in enumerate(parts):
        (tmp_path / f"reference_split_b64_r1_p{p}.json").write_text(json.dumps(part))
    one = _reference_json(6400, 40.0, 33000, 515.0, 32, threads=2)
    (tmp_path / "reference_b64_r1.json").write_text(json.dumps(one))
    (tmp_path / "ours_b64_r1.json").write_text(json.dumps(_ours_json(6400, 1.6, devices=2)))
    bf16 = _ours_json(6400, 1.28, matmul_dtype="bfloat16")  # a variant: its rows join round 1
    (tmp_path / "ours_b64_r1_bf16.json").write_text(json.dumps(bf16))
    narrow = _ours_json(6400, 1.5, min_rows=8)  # narrow ticks, alone and with bf16
    (tmp_path / "ours_b64_r1_mr8.json").write_text(json.dumps(narrow))
    both = _ours_json(6400, 1.024, matmul_dtype="bfloat16", min_rows=8)
    (tmp_path / "ours_b64_r1_bf16_mr8.json").write_text(json.dumps(both))
    merged = rlt.merge_parts(parts)["rows"][0]
    assert merged["decisions"] == 6400 and merged["wall_s"] == 25.0
    assert merged["decisions_per_s"] == 256.0 and merged["forwards"] == 33000
    assert merged["mean_return"] == 515.0 and merged["processes"] == 2
    assert merged["decision_counts"] == dict(keep=6396, future=2, scratch=2)
    sides = rlt.summarize(str(tmp_path))
    split = sides["reference_split"]["64"]["median"]
    assert split["scheduler"]["ratio_median"] == pytest.approx(4000 / 256)
    single = sides["reference"]["64"]["median"]
    assert single["scheduler"]["ratio_median"] == pytest.approx(4000 / 160)
    table = rlt.table(sides)
    assert "| 2 processes at once, 1 thread each | 64 | scheduler | 4000 | 256 | 15.62×" in table
    assert "| one process, 2 threads | 64 | scheduler | 4000 | 160 | 25.00×" in table
    assert "| one process, 2 threads | 64 | scheduler, bfloat16 | 5000 | 160 | 31.25×" in table
    assert "| one process, 2 threads | 64 | scheduler, min rows 8 | 4267 | 160 | 26.67×" in table
    row = "| one process, 2 threads | 64 | scheduler, bfloat16, min rows 8 | 6250 | 160 | 39.06×"
    assert row in table


def test_reference_loop_table_rejects_parts_that_do_not_match():
    import reference_loop_table as rlt

    a = _reference_json(100, 1.0, 500, 1.0, 1)
    with pytest.raises(ValueError, match="at least one part"):
        rlt.merge_parts([])
    with pytest.raises(ValueError, match="different settings"):
        rlt.merge_parts([a, _reference_json(100, 1.0, 500, 1.0, 1, setting="other")])
    two_rows = dict(a, rows=a["rows"] * 2)
    with pytest.raises(ValueError, match=r"\[1, 2\] rows"):
        rlt.merge_parts([a, two_rows])
