"""One-command benchmark harness: runs the benchmark scripts, writes JSON + tables.

Each piece runs as its own subprocess (so compiles, device memory and peak RSS do not leak
between measurements) and writes its own JSON into `--out`:

  planner      bench_planner.py per configuration and batch: ms per denoiser forward, s per
               plan from scratch, s per N_f-step repair, ms per likelihood check (|I| = 3).
  train        bench_training.py per configuration: train steps/s (paper batch).
  closed_loop  bench_runners.py --runners=map --batch=1: env steps/s of one full RDM
               episode, planning included (the decision frequency).
  memory       the same at two episode lengths with --ignore_done (every step plans),
               one process each: peak RSS growth.
  runners      bench_runners.py at --runner_batch: scheduler vs lax.map vs vmap.
  reference    reference_torch.py per configuration and batch, run with --torch_python: the
               same planner in PyTorch (one call per guidance pass, as the reference code),
               timed in the same run; the tables' reference column then reads these.

Then every JSON in `--out` is loaded (rows of one configuration and batch from several
files are merged, newer fields win) and `summary.json` (rows + hardware / versions) and
`TABLE.md` (ours beside the PyTorch reference, speed-up = reference / ours) are written.

  python benchmarks/harness.py                                  # everything, this backend
  python benchmarks/harness.py --pieces=planner,train --configs=diffuser_hopper --batches=1
  python benchmarks/harness.py --table_only --out=results/benchmarks/cpu/<date>-<cpu>

On a VM whose speed drifts between runs, `--rounds=R` runs ours and the reference side by
side R times (see `interleave_rounds`) and reports the median of the per-round ratios:

  python benchmarks/harness.py --pieces=planner,reference --configs=rdm_locomotion \
      --batches=1 --repeats=1 --rounds=3 --torch_python=.venv-torch/bin/python
"""

from __future__ import annotations

import datetime
import glob
import json
import os
import subprocess
import sys
import time

from absl import app, flags
from harness_tables import build_table, load_rows
from planner_configs import CONFIGS

PIECES = ("planner", "train", "closed_loop", "memory", "runners", "reference")
DEFAULT_CONFIGS = ("diffuser_hopper", "dd_hopper", "rdm_locomotion")
MEASURES = ("forward", "kl", "repair", "plan")
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

# Versions and the device, from a child process: the harness itself never starts a JAX
# backend (on GPU that would preallocate memory the benchmarks need).
_PROBE = """
import importlib.metadata as md, json, platform, jax
d = jax.devices()[0]
def ver(p):
    try:
        return md.version(p)
    except md.PackageNotFoundError:
        return None
pkgs = ("jax", "jaxlib", "jax-cuda12-plugin", "flax", "optax", "numpy", "mujoco", "mujoco-mjx")
v = {p: ver(p) for p in pkgs if ver(p)}
print(json.dumps(dict(versions=v, python=platform.python_version(), backend=jax.default_backend(),
    device=str(d), device_kind=d.device_kind, device_count=jax.device_count(),
    compilation_cache_dir=jax.config.jax_compilation_cache_dir)))
"""


def parse_choices(values: list[str], choices: tuple[str, ...] | list[str], name: str) -> list:
    """`values` if every one is in `choices`, else a ValueError naming the bad ones."""
    bad = [v for v in values if v not in choices]
    if bad or not values:
        raise ValueError(f"--{name}={','.join(values)}: {bad} not in {list(choices)}.")
    return list(values)


def parse_batches(values: list[str]) -> list[int]:
    """Positive integer batch sizes, else a ValueError naming the bad value."""
    try:
        out = [int(v) for v in values]
    except ValueError:
        out = [0]
    if not out or min(out) < 1:
        raise ValueError(f"--batches={','.join(values)}: expected positive integers.")
    return out


# The /proc/cpuinfo flags that decide which fast paths a CPU has (bf16 / int8 units).
CPU_FEATURES = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "avx_vnni", "amx_bf16")


def parse_cpuinfo(text: str) -> dict:
    """The first processor of a /proc/cpuinfo text: model name, family and model numbers
    (Zen 3 / 4 / 5 share the name "AMD EPYC" on these VMs) and its `CPU_FEATURES` flags."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break  # the end of the first processor's block
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags_ = set(fields.get("flags", "").split())
    number = lambda k: int(fields[k]) if fields.get(k, "").isdigit() else None
    return dict(
        cpu_model=fields.get("model name", "unknown"),
        cpu_family=number("cpu family"),
        cpu_model_number=number("model"),
        cpu_features=[f for f in CPU_FEATURES if f in flags_],
    )


def cpu_info() -> dict:
    """CPU model (from /proc/cpuinfo), cores usable by this process, load average."""
    info = dict(cpu_model="unknown")
    if os.path.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            info = parse_cpuinfo(f.read())
    return dict(
        **info,
        cpu_count=os.cpu_count(),
        cpu_affinity=len(os.sched_getaffinity(0)),
        loadavg=list(os.getloadavg()),
    )


def probe_env() -> dict:
    """Versions, backend, device (child process), CPU info and the UTC date."""
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True, cwd=REPO
    )
    env = json.loads(out.stdout.strip().splitlines()[-1])
    env.update(cpu_info())
    env["date"] = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return env


def plan_commands(
    pieces: list[str],
    configs: list[str],
    batches: list[int],
    *,
    repeats: int,
    measure: list[str],
    skip_plan_above: int,
    train_steps: int,
    checkpoint: str,
    closed_loop_steps: int,
    memory_steps: list[int],
    runner_batch: int,
    runner_steps: int,
    torch_python: str = "python",
) -> list[tuple[str, str, list[str]]]:
    """The subprocesses to run: [(piece, json file name, argv)].

    argv starts with the interpreter (`sys.executable`, or `torch_python` for the
    reference piece) and the script.

    Identical runs (e.g. the closed-loop episode and a memory episode of the same length)
    share one JSON name and are listed once.
    """
    script = lambda name: os.path.join(HERE, name)
    source = [f"--checkpoint={checkpoint}"] if checkpoint else ["--net=rdm_locomotion"]
    tag = "".join(m[0] for m in measure) if sorted(measure) != sorted(MEASURES) else ""
    jobs = []
    for piece in pieces:
        if piece in ("planner", "reference"):  # Same flags: ours, or the torch planner.
            python, bench = (sys.executable, "bench_planner.py")
            if piece == "reference":
                python, bench = (torch_python, "reference_torch.py")
            for c in configs:
                for b in batches:
                    name = f"{piece}_{c}_b{b}{'_' + tag if tag else ''}.json"
                    argv = [python, script(bench), f"--config={c}", f"--batch={b}"]
                    argv += [f"--repeats={repeats}", f"--skip_plan_above={skip_plan_above}"]
                    argv += [f"--measure={m}" for m in measure]
                    jobs.append((piece, name, argv))
        elif piece == "train":
            for c in configs:
                argv = [script("bench_training.py"), f"--config={c}", f"--steps={train_steps}"]
                jobs.append((piece, f"train_{c}.json", [sys.executable, *argv]))
        elif piece in ("closed_loop", "memory"):
            # Memory episodes never end on a fall (--ignore_done): all T steps plan.
            lengths = [closed_loop_steps] if piece == "closed_loop" else memory_steps
            full = [] if piece == "closed_loop" else ["--ignore_done"]
            for t in lengths:
                argv = [script("bench_runners.py"), *source, "--batch=1", f"--steps={t}", *full]
                name = f"runners_map_b1_T{t}{'_full' if full else ''}.json"
                jobs.append((piece, name, [sys.executable, *argv, "--runners=map"]))
        elif piece == "runners":
            argv = [script("bench_runners.py"), *source, f"--batch={runner_batch}"]
            argv += [f"--steps={runner_steps}", "--runners=scheduler,map,vmap"]
            name = f"runners_b{runner_batch}_T{runner_steps}.json"
            jobs.append((piece, name, [sys.executable, *argv]))
    seen, unique = set(), []
    for job in jobs:
        if job[1] not in seen:
            seen.add(job[1])
            unique.append(job)
    return unique


def interleave_rounds(
    jobs: list[tuple[str, str, list[str]]], rounds: int
) -> list[tuple[str, str, list[str]]]:
    """The planner and reference jobs `rounds` times, side by side; the other jobs once.

    Round r runs, per configuration and batch, our planner then the reference, each JSON
    named `<name>_r<r>.json`; the tables take medians over rounds and the speed-up as the
    median of the per-round ratios (`harness_tables.load_rows`), so a drift of the machine's
    speed between runs hits both sides of a ratio alike. With rounds = 1, `jobs` as they are.
    """
    if rounds < 1:
        raise ValueError(f"rounds {rounds}; expected a positive integer.")
    if rounds == 1:
        return list(jobs)
    paired = [j for j in jobs if j[0] in ("planner", "reference")]
    pairs: dict[str, list] = {}
    for job in paired:  # planner_<c>_b<b>.json and reference_<c>_b<b>.json share a key
        pairs.setdefault(job[1].split("_", 1)[1], []).append(job)
    out = []
    for r in range(rounds):
        for group in pairs.values():
            for piece, name, argv in sorted(group, key=lambda j: j[0] != "planner"):
                out.append((piece, name.replace(".json", f"_r{r}.json"), argv))
    return out + [j for j in jobs if j[0] not in ("planner", "reference")]


def run_job(out: str, piece: str, name: str, argv: list[str], timeout_s: float | None) -> dict:
    """Runs one benchmark subprocess (log in <out>/logs/); returns its run record."""
    path = os.path.join(out, name)
    log = os.path.join(out, "logs", name.replace(".json", ".log"))
    cmd = [*argv, f"--json={path}"]
    if os.path.exists(path):  # A failed run must not leave an older JSON in the tables.
        os.remove(path)
    rel = lambda a: a.replace(REPO + os.sep, "")  # results record repository paths
    print(f"[{piece}] {' '.join(rel(a) for a in argv[1:])}")
    record = dict(piece=piece, json=name, command=[rel(a) for a in cmd[1:]])
    record["loadavg_before"] = list(os.getloadavg())
    t0 = time.perf_counter()
    with open(log, "w") as f:
        try:
            rc = subprocess.run(
                cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO, timeout=timeout_s
            ).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    record.update(rc=rc, wall_s=time.perf_counter() - t0, loadavg_after=list(os.getloadavg()))
    status = "ok" if rc == 0 else f"FAILED (rc {rc}, see {os.path.relpath(log, REPO)})"
    print(f"    {record['wall_s']:.1f} s, {status}", flush=True)
    return record


def write_outputs(out: str, env: dict, runs: list[dict]) -> tuple[str, str]:
    """Loads every benchmark JSON in `out`; writes summary.json and TABLE.md; their paths."""
    files = sorted(glob.glob(os.path.join(out, "*.json")), key=os.path.getmtime)
    files = [f for f in files if os.path.basename(f) not in ("summary.json", "env.json")]
    loaded = []
    for f in files:
        with open(f) as fh:
            loaded.append((os.path.basename(f), json.load(fh)))
    rows = load_rows(loaded)
    if not env:  # No env.json: what the benchmark JSONs recorded themselves.
        env = next((d.get("env", {}) for _, d in loaded if d.get("env")), {})
    summary_path = os.path.join(out, "summary.json")
    table_path = os.path.join(out, "TABLE.md")
    with open(summary_path, "w") as f:
        json.dump(dict(env=env, runs=runs, rows=rows), f, indent=1)
    with open(table_path, "w") as f:
        f.write(build_table(rows, env, runs))
    return summary_path, table_path


def _read_json(path: str, default):
    if not os.path.isfile(path):
        return default
    with open(path) as f:
        return json.load(f)


def define_flags() -> None:
    """The script's flags (defined only when run as a script, so the module is importable)."""
    flags.DEFINE_string("out", None, "Output folder (default: results/benchmarks/<backend>).")
    flags.DEFINE_list("pieces", list(PIECES), f"What to run, a subset of {list(PIECES)}.")
    flags.DEFINE_list("configs", list(DEFAULT_CONFIGS), f"Planner configs, of {list(CONFIGS)}.")
    flags.DEFINE_list("batches", ["1", "64"], "Planner batch sizes.")
    flags.DEFINE_integer("repeats", 5, "Timed runs per planner measurement (median).")
    flags.DEFINE_integer(
        "rounds",
        1,
        "Run the planner and reference pieces this many times, ours then the reference per "
        "configuration and batch in each round; tables give medians over rounds and the "
        "speed-up as the median of per-round ratios (a noisy VM's drift cancels).",
    )
    flags.DEFINE_list("measure", list(MEASURES), f"Planner measurements, of {list(MEASURES)}.")
    flags.DEFINE_integer(
        "skip_plan_above", None, "Skip full plans above this batch (default: 1 on CPU, none else)."
    )
    flags.DEFINE_integer("train_steps", 20, "Timed train steps per configuration.")
    flags.DEFINE_string(
        "checkpoint",
        "rdm_jax/checkpoints/hopper-medium-expert",
        "Trained planner for the closed-loop pieces ('' = untrained rdm_locomotion net).",
    )
    flags.DEFINE_integer("closed_loop_steps", 1000, "Env steps of the closed-loop episode.")
    flags.DEFINE_list("memory_steps", ["250", "1000"], "Episode lengths of the memory piece.")
    flags.DEFINE_integer("runner_batch", 64, "Episodes in flight for the runners piece.")
    flags.DEFINE_integer("runner_steps", 100, "Env steps per episode for the runners piece.")
    flags.DEFINE_float("timeout_s", None, "Kill a benchmark subprocess after this long.")
    flags.DEFINE_string(
        "torch_python", "python", "Interpreter with torch + numpy for the reference piece."
    )
    flags.DEFINE_bool("table_only", False, "Only rebuild summary.json + TABLE.md from --out.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    f = flags.FLAGS
    try:
        pieces = parse_choices(f.pieces, PIECES, "pieces")
        configs = parse_choices(f.configs, list(CONFIGS), "configs")
        measure = parse_choices(f.measure, MEASURES, "measure")
        batches = parse_batches(f.batches)
        memory_steps = parse_batches(f.memory_steps)
    except ValueError as e:
        raise app.UsageError(str(e)) from e
    if f.table_only:
        if not f.out or not os.path.isdir(f.out):
            raise app.UsageError(f"--table_only needs an existing --out folder; got {f.out!r}.")
        out = os.path.abspath(f.out)
        new = []
        env = _read_json(os.path.join(out, "env.json"), {})
        runs = _read_json(os.path.join(out, "summary.json"), {}).get("runs", [])
    else:
        env = probe_env()
        out = os.path.abspath(f.out or os.path.join(REPO, "results", "benchmarks", env["backend"]))
        os.makedirs(os.path.join(out, "logs"), exist_ok=True)
        with open(os.path.join(out, "env.json"), "w") as fh:
            json.dump(env, fh, indent=1)
        skip = f.skip_plan_above
        if skip is None:
            skip = 1 if env["backend"] == "cpu" else 1_000_000
        jobs = plan_commands(
            pieces,
            configs,
            batches,
            repeats=f.repeats,
            measure=measure,
            skip_plan_above=skip,
            train_steps=f.train_steps,
            checkpoint=f.checkpoint,
            closed_loop_steps=f.closed_loop_steps,
            memory_steps=memory_steps,
            runner_batch=f.runner_batch,
            runner_steps=f.runner_steps,
            torch_python=f.torch_python,
        )
        try:
            jobs = interleave_rounds(jobs, f.rounds)
        except ValueError as e:
            raise app.UsageError(f"--rounds: {e}") from e
        old = _read_json(os.path.join(out, "summary.json"), {}).get("runs", [])
        new = [run_job(out, *job, f.timeout_s) for job in jobs]
        names = {r["json"] for r in new}
        runs = [r for r in old if r["json"] not in names] + new
    summary, table = write_outputs(out, env, runs)
    print(f"wrote {summary} and {table}")
    with open(table) as fh:
        print(fh.read())
    failed = [r["json"] for r in new if r["rc"] != 0]
    if failed:
        print(f"failed pieces: {failed}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    define_flags()
    app.run(main)
