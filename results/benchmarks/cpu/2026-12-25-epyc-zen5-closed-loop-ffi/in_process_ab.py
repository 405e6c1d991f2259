"""Physics through a host callback against an XLA FFI call, in one process (not a test).

On a shared VM whose speed drifts by up to 2x within minutes, two processes compare badly.
Here both programs are compiled in one process and their runs alternate:

* callback: backend "native_batched", the physics a `jax.pure_callback` into Python that
  steps the batch with one `mujoco.batch.Batch` call;
* ffi: backend "native_ffi", the physics an XLA FFI custom call into C++.

Both run the shipped hopper-medium-expert planner at the stochastic table's RDM setting,
200-step episodes; the scheduler split over all host devices (`sharding.shard_batched`),
or with a fourth argument `map`, `lax.map` runners. It prints the median rates, the median
per-pair ratio, and whether the two logs agree in every field (NaN-aware).

  XLA_FLAGS=--xla_force_host_platform_device_count=2 taskset -c 0,1 python \
    results/benchmarks/cpu/2026-12-25-epyc-zen5-closed-loop-ffi/in_process_ab.py 64 10 OUT.json
  taskset -c 0 python \
    results/benchmarks/cpu/2026-12-25-epyc-zen5-closed-loop-ffi/in_process_ab.py 1 12 OUT.json map
"""

import copy
import os
import sys

import jax

sys.path[:0] = [os.path.join(os.getcwd(), "benchmarks"), os.getcwd()]
from absl import flags  # noqa: E402
from in_process_ab import alternate, hopper_rdm, logs_equal, report  # noqa: E402

from rdm_jax import envs, rollout, scheduler, sharding  # noqa: E402


def main():
    flags.FLAGS(sys.argv[:1])
    batch, rounds = int(sys.argv[1]), int(sys.argv[2])
    out = sys.argv[3] if len(sys.argv) > 3 else None
    runner = sys.argv[4] if len(sys.argv) > 4 else "scheduler"
    env, planner, params = hopper_rdm("native_batched")
    ffi_env = copy.copy(env)  # the same stochastic-action wrapper around the FFI physics
    ffi_env.env = envs.make("hopper", backend="native_ffi", physics="gym")
    keys = jax.random.split(jax.random.PRNGKey(0), batch)

    def compiled(e):
        if runner == "map":
            return rollout.make_runner(e, planner, 200, mode="map").lower(params, keys).compile()
        fn = sharding.shard_batched(scheduler.make_scheduler(e, planner, 200), sharding.make_mesh())
        return fn.lower(params, keys).compile()

    programs = {"callback": compiled(env), "ffi": compiled(ffi_env)}
    pick = (lambda o: o) if runner == "map" else (lambda o: o[0])
    logs, walls, cpus = alternate(programs, (params, keys), rounds, pick)
    log = logs["ffi"]
    extra = dict(batch=batch, runner=runner, devices=jax.device_count())
    report(log, logs_equal(logs["callback"], log), walls, cpus, ("callback", "ffi"), extra, out)


if __name__ == "__main__":
    main()
