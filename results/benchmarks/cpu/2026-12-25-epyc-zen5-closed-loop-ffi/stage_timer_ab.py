"""Batch-64 `native_batched` runs with MuJoCo's stage timer on and off, in one process.

One compiled scheduler program (the shipped hopper-medium-expert planner at the stochastic
table's RDM setting, 200-step episodes, 2 host devices); its runs alternate between the
Python bindings' default `mjcb_time` left installed ("timer") and turned off before each
step as the native backends now do ("no_timer"). It prints the median rates, the median
per-pair ratio and whether the two logs agree in every field.

  XLA_FLAGS=--xla_force_host_platform_device_count=2 taskset -c 0,1 python \
    results/benchmarks/cpu/2026-12-25-epyc-zen5-closed-loop-ffi/stage_timer_ab.py 64 8 OUT.json
"""

import os
import sys

import jax

sys.path[:0] = [os.path.join(os.getcwd(), "benchmarks"), os.getcwd()]
from absl import flags  # noqa: E402
from in_process_ab import alternate, hopper_rdm, logs_equal, report  # noqa: E402

from rdm_jax import scheduler, sharding  # noqa: E402
from rdm_jax.envs import native  # noqa: E402


def main():
    flags.FLAGS(sys.argv[:1])
    batch, rounds = int(sys.argv[1]), int(sys.argv[2])
    out = sys.argv[3] if len(sys.argv) > 3 else None
    env, planner, params = hopper_rdm("native_batched")
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    fn = sharding.shard_batched(scheduler.make_scheduler(env, planner, 200), sharding.make_mesh())
    compiled = fn.lower(params, keys).compile()
    timer = native._DEFAULT_TIMER
    drop = timer.drop

    def with_timer(p, k):
        timer.drop = lambda: None
        timer._slot.value = timer._default
        try:
            return jax.block_until_ready(compiled(p, k))  # the callbacks run meanwhile
        finally:
            timer.drop = drop

    programs = {"timer": with_timer, "no_timer": compiled}
    logs, walls, cpus = alternate(programs, (params, keys), rounds, lambda o: o[0])
    extra = dict(batch=batch, runner="scheduler", devices=jax.device_count())
    same = logs_equal(logs["timer"], logs["no_timer"])
    report(logs["no_timer"], same, walls, cpus, ("timer", "no_timer"), extra, out)


if __name__ == "__main__":
    main()
