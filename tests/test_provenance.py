"""rdm_jax.provenance: the command, git state, versions and machine a results folder records."""

import os
import subprocess

import jax
import pytest

from rdm_jax import provenance

ROOT = provenance.REPO_ROOT
EVALUATE = os.path.join(ROOT, "experiments", "evaluate.py")
TINY = os.path.join(ROOT, "experiments", "configs", "tiny.py")


def test_repo_root_is_this_checkout():
    assert os.path.isfile(os.path.join(ROOT, "rdm_jax", "provenance.py"))


def test_command_from_the_repository_root_is_repository_relative():
    argv = [EVALUATE, f"--config={TINY}", "--workdir=/elsewhere/wd", TINY, "--name=eval"]
    record = provenance.command_record(argv, cwd=ROOT)
    assert record == {
        "module": "experiments.evaluate",
        "args": [
            "--config=experiments/configs/tiny.py",
            "--workdir=/elsewhere/wd",  # outside the repository: as given
            "experiments/configs/tiny.py",
            "--name=eval",
        ],
        "cwd": ".",
    }
    assert provenance.command_line(record) == (
        "python -m experiments.evaluate --config=experiments/configs/tiny.py "
        "--workdir=/elsewhere/wd experiments/configs/tiny.py --name=eval"
    )


def test_command_from_a_subfolder_or_outside_keeps_paths_resolvable(tmp_path):
    sub = os.path.join(ROOT, "experiments")
    record = provenance.command_record([EVALUATE, f"--config={TINY}"], cwd=sub)
    assert record["cwd"] == "experiments" and record["args"] == ["--config=configs/tiny.py"]
    outside = provenance.command_record([EVALUATE, f"--config={TINY}"], cwd=str(tmp_path))
    (arg,) = outside["args"]
    value = arg.partition("=")[2]
    assert not os.path.isabs(value)  # relative to the recorded cwd, so the command still runs
    assert os.path.normpath(os.path.join(tmp_path, value)) == TINY


def test_module_name_of_programs():
    assert provenance.module_name(EVALUATE) == "experiments.evaluate"
    main = os.path.join(ROOT, "rdm_jax", "__main__.py")
    assert provenance.module_name(main) == "rdm_jax"
    assert provenance.module_name("/usr/bin/pytest") == "/usr/bin/pytest"
    script = os.path.join(ROOT, "scripts", "plan_check.py")
    assert provenance.module_name(script) == "scripts.plan_check"


def test_command_errors_name_the_value():
    with pytest.raises(ValueError, match="argv is empty"):
        provenance.command_record([])
    with pytest.raises(ValueError, match=r"argv record \['x'\]; expected"):
        provenance.command_line(["x"])


def test_provenance_fields():
    p = provenance.provenance([EVALUATE, "--workdir=/elsewhere"])
    assert set(p) == {"argv", "git", "versions", "machine", "env"}
    assert p["argv"]["module"] == "experiments.evaluate"
    v = p["versions"]
    assert {"python", "jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx", "numpy"} <= set(v)
    assert v["jax"] == jax.__version__
    m = p["machine"]
    assert m["backend"] == jax.default_backend() and m["cores"] == os.cpu_count()
    assert m["device_kind"] == jax.devices()[0].device_kind
    assert set(p["env"]) == set(provenance.NUMERIC_ENV)
    assert provenance.provenance(None)["argv"] is None  # a library call records no command


def test_git_state_matches_git_and_is_none_safe(monkeypatch):
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        head = None
    state = provenance.git_state()
    assert state["sha"] == head
    assert state["dirty"] in ((True, False) if head else (None,))

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(provenance.subprocess, "run", no_git)
    assert provenance.git_state() == {"sha": None, "dirty": None}


def test_cpu_model_reads_model_name(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Some CPU @ 2.0GHz\n")
    assert provenance.cpu_model.__wrapped__(str(info)) == "Some CPU @ 2.0GHz"
    missing = provenance.cpu_model.__wrapped__(str(tmp_path / "none"))
    assert missing is None or isinstance(missing, str)  # platform.processor() or None
