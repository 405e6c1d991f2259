"""Where a result came from: the command, the code, the library versions and the machine.

`provenance(argv)` returns the fields every results folder records in its `meta.json`
(`results_io.write_results` adds them):

| key | content |
| --- | --- |
| argv | `{"module": "experiments.evaluate", "args": [...], "cwd": "."}`, or None when the |
|  | results were not written by a command (a library call): rerun as |
|  | `python -m <module> <args...>` from `<repository>/<cwd>` (`command_line`) |
| git | `{"sha": HEAD's commit, "dirty": bool}` of the repository (None values without git) |
| versions | python, jax, jaxlib, flax, optax, orbax-checkpoint, mujoco, mujoco-mjx, numpy, |
|  | rdm_jax (None where a package is not installed) |
| machine | cpu (`model name` of /proc/cpuinfo), cores, backend (jax's default), |
|  | device_kind and device_count of that backend |
| env | the environment variables that change compiled numerics (`NUMERIC_ENV`), None where |
|  | unset |

Paths are recorded relative to the repository: `cwd` relative to its root, and every
absolute path of `args` that lies inside it relative to `cwd` (so the command resolves its
paths as it did). Paths outside the repository (a temporary folder, a dataset elsewhere)
are recorded as given: they have no repository form.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import platform
import shlex
import subprocess
from collections.abc import Sequence
from typing import Any

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Distributions whose versions are recorded (pip names).
PACKAGES = (
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax-checkpoint",
    "mujoco",
    "mujoco-mjx",
    "numpy",
    "rdm_jax",
)
# Environment variables that change what XLA compiles, hence the numbers a run produces.
NUMERIC_ENV = ("XLA_FLAGS", "JAX_PLATFORMS", "JAX_ENABLE_X64", "JAX_DEFAULT_MATMUL_PRECISION")


def _inside(path: str, root: str) -> bool:
    return os.path.commonpath([os.path.abspath(path), root]) == root


def repo_path(path: str, start: str = REPO_ROOT) -> str:
    """`path` relative to `start` (default: the repository root) when inside the repository.

    A path outside the repository is returned as given: results record repository paths,
    never one machine's absolute paths of the repository.
    """
    full = os.path.abspath(path)
    if _inside(full, REPO_ROOT):
        return os.path.relpath(full, start)
    return path


def repo_argv(argv: Sequence[str], start: str = REPO_ROOT) -> list[str]:
    """A command line with the absolute paths inside the repository made relative to `start`.

    Both `--flag=/abs/path` and a bare `/abs/path` argument are rewritten; other arguments
    are kept as they are.
    """
    out = []
    for arg in argv:
        key, eq, value = arg.partition("=")
        if eq and os.path.isabs(value):
            arg = f"{key}={repo_path(value, start)}"
        elif os.path.isabs(arg):
            arg = repo_path(arg, start)
        out.append(arg)
    return out


def module_name(program: str) -> str:
    """The `python -m` name of a program path inside the repository, else the path as given.

    `<repo>/experiments/evaluate.py` -> "experiments.evaluate" (what `python -m
    experiments.evaluate` puts in `sys.argv[0]`).
    """
    full = os.path.abspath(program)
    if not program.endswith(".py") or not _inside(full, REPO_ROOT):
        return program
    parts = os.path.relpath(full, REPO_ROOT)[: -len(".py")].split(os.sep)
    if parts[-1] == "__main__":
        parts = parts[:-1]
    return ".".join(parts)


def command_record(argv: Sequence[str], cwd: str | None = None) -> dict[str, Any]:
    """`{"module", "args", "cwd"}` of a `sys.argv`-style list (program first).

    Raises:
      ValueError: `argv` is empty (no program).
    """
    if not argv:
        raise ValueError("argv is empty; expected sys.argv (the program, then its arguments).")
    cwd = os.getcwd() if cwd is None else cwd
    return {
        "module": module_name(argv[0]),
        "args": repo_argv(argv[1:], os.path.abspath(cwd)),
        "cwd": repo_path(cwd),
    }


def command_line(record: dict[str, Any]) -> str:
    """The shell command of a `command_record`: `python -m <module> <args...>` (quoted).

    Raises:
      ValueError: `record` is not a dict with "module" and "args".
    """
    if not isinstance(record, dict) or "module" not in record or "args" not in record:
        raise ValueError(f"argv record {record!r}; expected {{'module': ..., 'args': [...]}}.")
    module = record["module"]
    head = ["python", "-m", module] if not module.endswith(".py") else ["python", module]
    return shlex.join([*head, *record["args"]])


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(
            ["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=30
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout if proc.returncode == 0 else None


def git_state() -> dict[str, Any]:
    """`{"sha": HEAD's commit, "dirty": uncommitted changes}`; None values without git."""
    sha = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain") if sha is not None else None
    return {
        "sha": sha.strip() if sha else None,
        "dirty": None if status is None else bool(status.strip()),
    }


def versions() -> dict[str, str | None]:
    """Python's and `PACKAGES`' versions (None where a package is not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


@functools.cache
def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str | None:
    """The first `model name` of `cpuinfo`, else `platform.processor()`, else None."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip() == "model name":
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or None


def machine() -> dict[str, Any]:
    """cpu, cores, and jax's default backend with its device kind and count."""
    import jax  # Deferred: importing this module must not start a JAX backend.

    devices = jax.devices()
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind if devices else None,
        "device_count": len(devices),
    }


def provenance(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The `argv`, `git`, `versions`, `machine` and `env` fields of a results `meta.json`.

    Args:
      argv: the command, `sys.argv`-style (program first); None when no command wrote the
        results (a library call), recorded as `"argv": None`.
    """
    return {
        "argv": None if argv is None else command_record(argv),
        "git": git_state(),
        "versions": versions(),
        "machine": machine(),
        "env": {k: os.environ.get(k) for k in NUMERIC_ENV},
    }
