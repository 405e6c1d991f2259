"""Locomotion physics alone on the CPU: MJX vs native vs native_batched (a script, not a test).

For each env × backend × batch B: a jitted `lax.scan` of ticks, each tick one step of B envs
(brax's training wrappers: vmap, 1000-step episodes, auto-reset) under uniform random
actions in [-1, 1]; no planner. Compile time (AOT `lower().compile()`) is reported apart;
the timed runs are warm (one untimed warm-up run first) and start from the same state with
the same key, and the median of `--repeats` runs gives ms per tick and env-steps/s. The
backends' timed runs alternate (so load from other processes falls on all of them alike);
each row records the median process-CPU / wall ratio of its runs (pinned to one core, < 1
means the process waited: other processes on that core, or hand-offs between threads).

Backends (`envs.make(..., backend=...)`): "mjx" (MuJoCo XLA), "native" (MuJoCo's C library
through one host callback per tick, its batch stepped in a Python loop over threads) and
"native_batched" (the same states bit for bit; the batch stepped in one `mujoco.batch` call).

  taskset -c 1 python benchmarks/bench_physics.py                      # hopper, B 1..256
  taskset -c 1 python benchmarks/bench_physics.py --envs=hopper,walker2d --repeats=7

Writes `--out` (default results/benchmarks/physics/<YYYY-MM>-<cpu short name>/summary.json)
with argv, git SHA, CPU model, versions and one row per measurement.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time

import jax
import mujoco
import numpy as np
from absl import app, flags
from brax.envs.wrappers import training as brax_wrappers

from rdm_jax import envs

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_ENVS = flags.DEFINE_list("envs", ["hopper"], "Locomotion envs (hopper, walker2d).")
_BACKENDS = flags.DEFINE_list("backends", list(envs.BACKENDS), "Physics backends to time.")
_BATCHES = flags.DEFINE_list("batches", ["1", "8", "64", "256"], "Batch sizes B.")
_TICKS = flags.DEFINE_integer("ticks", 100, "Ticks per timed run (native backends).")
_MJX_TICKS = flags.DEFINE_integer("mjx_ticks", 10, "Ticks per timed run (mjx: ~100x slower).")
_REPEATS = flags.DEFINE_integer("repeats", 5, "Timed runs (median reported).")
_PHYSICS = flags.DEFINE_string("physics", "gym", "XML options (locomotion.PHYSICS key).")
_THREADS = flags.DEFINE_integer(
    "threads", None, "Native stepping threads (default: the cores this process may run on)."
)
_SEED = flags.DEFINE_integer("seed", 0, "Reset and action key.")
_OUT = flags.DEFINE_string("out", None, "summary.json path (default: see the module doc).")


def cpu_info() -> dict:
    """CPU model, vendor family / model numbers and a short name from /proc/cpuinfo."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break  # the first processor is enough
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    model = fields.get("model name", platform.processor() or platform.machine())
    family, number = int(fields.get("cpu family", -1)), int(fields.get("model", -1))
    short = re.sub(r"\((r|tm)\)|\bprocessor\b|\bcpu\b|\d+-core|@.*", " ", model.lower())
    short = "-".join(re.findall(r"[a-z0-9]+", short)) or "cpu"
    zen = _amd_zen(family, number) if fields.get("vendor_id") == "AuthenticAMD" else None
    if zen and zen not in short:
        short += f"-{zen}"
    return dict(model_name=model, family=family, model=number, short_name=short)


def _amd_zen(family: int, model: int) -> str | None:
    """AMD core generation from the cpuinfo family / model numbers (None if unknown)."""
    if family == 26:
        return "zen5"
    if family == 25:
        zen4 = 0x10 <= model <= 0x1F or 0x60 <= model <= 0x7F or 0xA0 <= model <= 0xAF
        return "zen4" if zen4 else "zen3"
    if family == 23:
        return "zen2" if model >= 0x30 else "zen"
    return None


def git_state() -> dict:
    """HEAD's SHA and the files this benchmark runs (rdm_jax/envs, itself) that differ from it."""
    run = lambda *a: subprocess.run(a, cwd=REPO, capture_output=True, text=True).stdout
    sha = run("git", "rev-parse", "HEAD").strip() or "unknown"
    changed = run(
        "git", "status", "--porcelain", "-uno", "--", "rdm_jax/envs", "benchmarks/bench_physics.py"
    )
    return dict(git_sha=sha, changed_since_sha=[line[3:] for line in changed.splitlines()])


def make_env(name: str, backend: str, threads: int):
    """The raw env of `backend` (native ones get `threads` stepping threads)."""
    kwargs = {} if backend == envs.PhysicsBackend.MJX else dict(num_threads=threads)
    return envs.make(name, backend, physics=_PHYSICS.value, **kwargs)


def prepare(env, batch: int, ticks: int, seed: int):
    """(compiled run, its arguments, compile seconds) for `ticks` ticks of B envs."""
    wrapped = brax_wrappers.wrap(env, episode_length=1000, action_repeat=1)
    key_reset, key_act = jax.random.split(jax.random.PRNGKey(seed))
    state = jax.jit(wrapped.reset)(jax.random.split(key_reset, batch))
    act = env.action_size

    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (batch, act), minval=-1.0, maxval=1.0)
            s = wrapped.step(s, a)
            return s, s.reward.sum()

        state, rewards = jax.lax.scan(body, state, jax.random.split(key, ticks))
        return state, rewards.sum()

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(state, key_act).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(state, key_act))  # warm-up
    return compiled, (state, key_act), compile_s


def timed(compiled, args) -> tuple[float, float, object]:
    """(wall seconds, process CPU seconds, output) of one run."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(compiled(*args))
    return time.perf_counter() - w0, time.process_time() - c0, out


def bench_batch(built: dict, batch: int, ticks: dict, repeats: int, seed: int) -> list[dict]:
    """One row per backend of `built` ({backend: env}) at batch B.

    All backends are compiled first; then the timed runs alternate between them (run r of
    each backend in turn), so load from other processes on a shared CPU falls on all alike.
    """
    prepared = {b: prepare(env, batch, ticks[b], seed) for b, env in built.items()}
    runs: dict = {b: [] for b in built}
    for _ in range(repeats):
        for b, (compiled, args, _) in prepared.items():
            runs[b].append(timed(compiled, args))
    rows = []
    for b, (_, _, compile_s) in prepared.items():
        walls = [w for w, _, _ in runs[b]]
        wall = statistics.median(walls)
        out = runs[b][-1][2]
        rows.append(
            dict(
                backend=b.value,
                batch=batch,
                ticks=ticks[b],
                compile_s=compile_s,
                ms_per_tick=1e3 * wall / ticks[b],
                env_steps_per_s=batch * ticks[b] / wall,
                runs_s=walls,
                # < 1: the process waited (other processes on the core, thread hand-offs).
                cpu_over_wall=statistics.median(c / w for w, c, _ in runs[b]),
                reward_sum=float(out[1]),
                episodes_done=float(np.asarray(out[0].info["truncation"]).sum()),
            )
        )
    return rows


def default_out() -> str:
    month = datetime.date.today().strftime("%Y-%m")
    return os.path.join(
        REPO, "results", "benchmarks", "physics", f"{month}-{cpu_info()['short_name']}",
        "summary.json",
    )  # fmt: skip


def main(argv):
    del argv  # Unused.
    cores = len(os.sched_getaffinity(0))
    threads = _THREADS.value or cores
    backends = [envs.parse_backend(b) for b in _BACKENDS.value]
    batches = [int(b) for b in _BATCHES.value]
    rows = []
    for name in _ENVS.value:
        built = {b: make_env(name, b, threads) for b in backends}
        ticks = {
            b: _MJX_TICKS.value if b == envs.PhysicsBackend.MJX else _TICKS.value for b in backends
        }
        for batch in batches:
            for row in bench_batch(built, batch, ticks, _REPEATS.value, _SEED.value):
                row = dict(env=name, physics=_PHYSICS.value, **row)
                native = envs.PhysicsBackend(row["backend"]).is_native
                row["threads"] = threads if native else None
                rows.append(row)
                print(
                    f"{name:9s} {row['backend']:15s} B={batch:4d} "
                    f"{row['ms_per_tick']:9.3f} ms/tick {row['env_steps_per_s']:10.0f} steps/s "
                    f"(compile {row['compile_s']:.1f} s, cpu/wall {row['cpu_over_wall']:.2f})",
                    flush=True,
                )
    summary = dict(
        argv=sys.argv,
        **git_state(),
        date=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        cpu=cpu_info(),
        affinity_cores=cores,
        os_cpu_count=os.cpu_count(),
        versions=dict(jax=jax.__version__, mujoco=mujoco.__version__, numpy=np.__version__),
        python=platform.python_version(),
        rows=rows,
    )
    out = _OUT.value or default_out()
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(summary, f, indent=1)
    print(f"wrote {out}")
    print("| env | B | " + " | ".join(f"{b.value} ms/tick (steps/s)" for b in backends) + " |")
    print("| --- | --- |" + " --- |" * len(backends))
    for name in _ENVS.value:
        for batch in batches:
            cells = []
            for b in backends:
                r = next(
                    r for r in rows if (r["env"], r["backend"], r["batch"]) == (name, b, batch)
                )
                cells.append(f"{r['ms_per_tick']:.3f} ({r['env_steps_per_s']:,.0f})")
            print(f"| {name} | {batch} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    app.run(main)
