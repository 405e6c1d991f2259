"""The parent commit's scheduler tick against this commit's, in one process (not a test).

On a shared VM whose speed swings by up to 2x between runs minutes apart, two processes
compare badly. Here both ticks are compiled in one process and their runs alternate:

* parent: each physics callback passes five operands (qpos, qvel, warm start, ctrl,
  active); one `mujoco.batch.Batch` per size is shared under a lock held for the whole
  step, so the two devices' steps wait for each other; the likelihood rows are selected
  in the plan's [H, D] shape and flattened afterwards.
* this commit: one packed operand, a Batch per call in flight, rows selected flat.

Both run the shipped hopper-medium-expert planner at the stochastic table's RDM setting,
200-step episodes, split over all host devices (`sharding.shard_batched`); with a fourth
argument `map`, `lax.map` runners instead (the row selection is the scheduler's alone, so
there only the callback and the stepper differ). It prints the median rates, the per-pair
ratios, and whether the two logs agree in every field.

  XLA_FLAGS=--xla_force_host_platform_device_count=2 taskset -c 0,1 python \
    results/benchmarks/cpu/2026-12-25-epyc-zen5-closed-loop-callback/in_process_ab.py \
    64 10 OUT.json
  taskset -c 0 python results/benchmarks/cpu/2026-12-25-epyc-zen5-closed-loop-callback/\
    in_process_ab.py 1 16 OUT.json map
"""

import copy
import json
import os
import statistics
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path[:0] = [os.path.join(os.getcwd(), "benchmarks"), os.getcwd()]
from absl import flags  # noqa: E402
from bench_runners import build_trained  # noqa: E402

from rdm_jax import rollout, scheduler, sharding  # noqa: E402
from rdm_jax import step as step_lib  # noqa: E402
from rdm_jax.envs import native  # noqa: E402

SETTING = "results/hopper-medium-expert/sweep/stochastic_table/meta.json:rdm-f0.122-s0.282"


class LockedStepper(native._BatchStepper):
    """The parent's stepper: one lock held across every step."""

    def __init__(self, *args):
        super().__init__(*args)
        self._step_lock = threading.Lock()

    def __call__(self, *args, **kwargs):
        with self._step_lock:
            return super().__call__(*args, **kwargs)


class ParentEnv(native.BatchedNativeLocomotionEnv):
    """The parent's physics callback: five operands."""

    _stepper_cls = LockedStepper

    def physics_step(self, data, ctrl, active=None):
        nq, nv = self.mj_model.nq, self.mj_model.nv
        out_shape = jax.ShapeDtypeStruct((nq + 2 * nv,), jnp.float32)
        args = (data.qpos, data.qvel, data.qacc_warmstart, ctrl)
        if active is not None:
            args += (jnp.asarray(active, bool),)
        out = jax.pure_callback(self._stepper, out_shape, *args, vmap_method="broadcast_all")
        return native.NativeData(out[..., :nq], out[..., nq : nq + nv], out[..., nq + nv :])


def main():
    flags.FLAGS(sys.argv[:1])
    batch, rounds = int(sys.argv[1]), int(sys.argv[2])
    runner = sys.argv[4] if len(sys.argv) > 4 else "scheduler"
    env, planner, params, _ = build_trained(
        "rdm_jax/checkpoints/hopper-medium-expert",
        "gym",
        0.03,
        (0.5, 0.9),
        "native_batched",
        1,
        SETTING,
    )
    parent_env = copy.copy(env)
    parent_env.env = ParentEnv("hopper", "gym", num_threads=1)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    mesh = sharding.make_mesh()
    this_row = step_lib.row

    def parent_row(spec, work, flat=False):  # selected in plan shape, then flattened
        x, t, kl = this_row(spec, work)
        return (x.reshape(-1) if flat else x), t, kl

    def compiled(e, row):
        if runner == "map":
            return rollout.make_runner(e, planner, 200, mode="map").lower(params, keys).compile()
        step_lib.row = row
        try:
            fn = sharding.shard_batched(scheduler.make_scheduler(e, planner, 200), mesh)
            return fn.lower(params, keys).compile()
        finally:
            step_lib.row = this_row

    this, parent = compiled(env, this_row), compiled(parent_env, parent_row)
    pick = (lambda out: out) if runner == "map" else (lambda out: out[0])
    log_this = pick(jax.block_until_ready(this(params, keys)))
    log_parent = pick(jax.block_until_ready(parent(params, keys)))
    same = all(
        np.array_equal(np.asarray(a), np.asarray(b), equal_nan=np.asarray(a).dtype.kind == "f")
        for a, b in zip(jax.tree.leaves(log_this), jax.tree.leaves(log_parent), strict=True)
    )
    walls = {"parent": [], "this": []}
    cpus = {"parent": [], "this": []}
    for _ in range(rounds):
        for name, fn in (("parent", parent), ("this", this)):
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(params, keys))
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(time.process_time() - c0)
    decisions = int(np.asarray(log_this.alive).sum())
    result = dict(
        batch=batch,
        runner=runner,
        devices=jax.device_count(),
        decisions=decisions,
        logs_equal=same,
        mean_return=float(np.asarray(log_this.reward).sum(axis=1).mean()),
        parent_s=walls["parent"],
        this_s=walls["this"],
        parent_cpu_s=cpus["parent"],
        this_cpu_s=cpus["this"],
        parent_rate=decisions / statistics.median(walls["parent"]),
        this_rate=decisions / statistics.median(walls["this"]),
        pair_ratios=[a / b for a, b in zip(walls["parent"], walls["this"], strict=True)],
    )
    print(
        f"logs equal: {same}; decisions/s parent {result['parent_rate']:.0f}, this "
        f"{result['this_rate']:.0f}; median pair ratio "
        f"{statistics.median(result['pair_ratios']):.3f}"
    )
    if len(sys.argv) > 3:
        with open(sys.argv[3], "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
