"""The 64-episode closed loop at full width and with narrow ticks, one process (not a test).

The shipped hopper-medium-expert planner at the stochastic table's RDM setting, 200-step
episodes, `native_ffi` physics, the scheduler over all 64 episodes split over the process's
devices (`sharding.shard_batched`; one device: unsharded), float32; at full width and with
`min_rows=8`, compiled side by side, their runs alternating. Prints and writes the median
rates, the per-pair ratios, whether the logs agree (they do not: narrower calls round
differently), the largest difference of an episode's return, the mean returns and the
forwards each run needed and executed.

  D=results/benchmarks/cpu/2026-12-25-epyc-zen5-reference-loop-narrow-ticks
  XLA_FLAGS=--xla_force_host_platform_device_count=2 taskset -c 0,1 python \
    $D/narrow_ticks_ab.py 8 $D/narrow_ticks_ab_2dev.json
"""

import os
import sys

import jax
import numpy as np

sys.path[:0] = [os.path.join(os.getcwd(), "benchmarks"), os.getcwd()]
from absl import flags  # noqa: E402
from in_process_ab import alternate, hopper_rdm, logs_equal, report  # noqa: E402

from rdm_jax import scheduler, sharding  # noqa: E402


def main():
    flags.FLAGS(sys.argv[:1])
    rounds = int(sys.argv[1])
    out = sys.argv[2] if len(sys.argv) > 2 else None
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    env, planner, params = hopper_rdm("native_ffi")
    programs = {}
    for name, min_rows in (("full_width", None), ("min_rows_8", 8)):
        fn = scheduler.make_scheduler(env, planner, 200, min_rows=min_rows)
        if jax.device_count() > 1:
            fn = sharding.shard_batched(fn, sharding.make_mesh())
        programs[name] = fn.lower(params, keys).compile()
    runs, walls, cpus = alternate(programs, (params, keys), rounds)
    extra = dict(batch=64, runner="scheduler", backend="native_ffi", devices=jax.device_count())
    returns = {}
    for name, (log, stats) in runs.items():
        returns[name] = np.asarray(log.reward).sum(axis=1)
        extra[f"{name}_mean_return"] = float(returns[name].mean())
        extra[f"{name}_forwards_needed"] = int(np.sum(stats.rows_needed))
        extra[f"{name}_forwards_executed"] = int(np.sum(stats.rows_executed))
    full, narrow = runs["full_width"][0], runs["min_rows_8"][0]
    extra["max_return_difference"] = float(
        np.abs(returns["full_width"] - returns["min_rows_8"]).max()
    )
    extra["decisions_equal"] = bool(np.array_equal(full.decision, narrow.decision))
    same = logs_equal(full, narrow)
    report(narrow, same, walls, cpus, ("full_width", "min_rows_8"), extra, out)


if __name__ == "__main__":
    main()
