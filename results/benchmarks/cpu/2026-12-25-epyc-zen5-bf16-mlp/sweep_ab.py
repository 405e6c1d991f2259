"""The 64-episode closed loop with float32 and bf16 matmul operands, one process (not a test).

The shipped hopper-medium-expert planner at the stochastic table's RDM setting, 200-step
episodes, `native_ffi` physics, the scheduler over all 64 episodes on the process's devices
(one core: one device); both programs compiled side by side, their runs alternating. Prints
the median rates, the median per-pair ratio, whether the logs agree (they do not: bf16
rounds differently), the mean returns and the forwards each run needed and executed.

  taskset -c 1 python results/benchmarks/cpu/2026-12-25-epyc-zen5-bf16-mlp/sweep_ab.py 8 OUT.json
"""

import os
import sys

import jax
import numpy as np

sys.path[:0] = [os.path.join(os.getcwd(), "benchmarks"), os.getcwd()]
from absl import flags  # noqa: E402
from in_process_ab import alternate, hopper_rdm, logs_equal, report  # noqa: E402

from rdm_jax import scheduler  # noqa: E402


def main():
    flags.FLAGS(sys.argv[:1])
    rounds = int(sys.argv[1])
    out = sys.argv[2] if len(sys.argv) > 2 else None
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    programs = {}
    for name, dtype in (("float32", None), ("bfloat16", "bfloat16")):
        env, planner, params = hopper_rdm("native_ffi", dtype)
        programs[name] = scheduler.make_scheduler(env, planner, 200).lower(params, keys).compile()
    runs, walls, cpus = alternate(programs, (params, keys), rounds)
    extra = dict(batch=64, runner="scheduler", backend="native_ffi", devices=jax.device_count())
    for name, (log, stats) in runs.items():
        extra[f"{name}_mean_return"] = float(np.asarray(log.reward).sum(axis=1).mean())
        extra[f"{name}_forwards_needed"] = int(stats.rows_needed)
        extra[f"{name}_forwards_executed"] = int(stats.rows_executed)
    same = logs_equal(runs["float32"][0], runs["bfloat16"][0])
    names = ("float32", "bfloat16")
    report(runs["bfloat16"][0], same, walls, cpus, names, extra, out)


if __name__ == "__main__":
    main()
