"""Two compiled programs timed in one process, their runs alternating (a helper, not a test).

On a shared VM whose speed drifts by up to 2x within minutes, separate processes compare
badly; alternating the runs of two programs compiled side by side puts the drift on both
alike. Used by the A/B scripts kept beside their results (results/benchmarks/cpu/...).
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable

import jax
import numpy as np

SETTING = "results/hopper-medium-expert/sweep/stochastic_table/meta.json:rdm-f0.122-s0.282"


def hopper_rdm(backend: str = "native_batched", matmul_dtype: str | None = None):
    """(env, planner, params) of the shipped hopper-medium-expert planner at the stochastic
    table's RDM setting (ε = 0.03, gym physics, one stepping thread), as bench_runners.py;
    `matmul_dtype`: its denoiser's matmul operands (None: the checkpoint's, float32)."""
    from bench_runners import build_trained

    env, planner, params, _ = build_trained(
        "rdm_jax/checkpoints/hopper-medium-expert",
        "gym",
        0.03,
        (0.5, 0.9),
        backend,
        1,
        SETTING,
        matmul_dtype,
    )
    return env, planner, params


def logs_equal(a, b) -> bool:
    """Whether two pytrees of arrays agree in every leaf (NaN equal to NaN in floats)."""
    return all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=np.asarray(x).dtype.kind == "f")
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def alternate(programs: dict[str, Callable], args: tuple, rounds: int, pick=lambda out: out):
    """Runs each program once (its log: `pick(output)`), then `rounds` rounds of one run each.

    Returns (logs {name: log}, walls {name: [s]}, cpus {name: [process CPU s]}).
    """
    logs = {k: pick(jax.block_until_ready(fn(*args))) for k, fn in programs.items()}
    walls = {k: [] for k in programs}
    cpus = {k: [] for k in programs}
    for _ in range(rounds):
        for name, fn in programs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(*args))
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(time.process_time() - c0)
    return logs, walls, cpus


def report(log, same: bool, walls: dict, cpus: dict, names: tuple, extra: dict, path=None):
    """Prints and returns (and writes to `path` as JSON) the comparison of `names`
    (before, after): decisions (alive steps of `log`), its mean return, rates (decisions /
    median wall s), every run, and the per-pair ratios before / after."""
    before, after = names
    decisions = int(np.asarray(log.alive).sum())
    out = dict(extra, decisions=decisions, logs_equal=same)
    out["mean_return"] = float(np.asarray(log.reward).sum(axis=1).mean())
    for name in names:
        out[f"{name}_s"] = walls[name]
        out[f"{name}_cpu_s"] = cpus[name]
        out[f"{name}_rate"] = decisions / statistics.median(walls[name])
    out["pair_ratios"] = [a / b for a, b in zip(walls[before], walls[after], strict=True)]
    out["median_pair_ratio"] = statistics.median(out["pair_ratios"])
    print(
        f"logs equal: {same}; decisions/s {before} {out[f'{before}_rate']:.0f}, {after} "
        f"{out[f'{after}_rate']:.0f}; median pair ratio {out['median_pair_ratio']:.3f}"
    )
    if path:
        with open(path, "w") as f:
            json.dump(out, f, indent=1)
    return out
