"""Where a scheduler tick goes: one device's share of the batch-64 closed loop (not a test).

Times, on the current process's CPU, the scheduler over B episodes of the shipped hopper
planner at a recorded RDM setting, and the pieces of its tick alone: the guided network
call of B rows (2B forwards), the env step of all B envs (`--backend`'s physics), and a
[B, 1, H, D] normal draw; and XLA:CPU's erf_inv (the normal transform) on the same
11,264 numbers in shapes whose minor dimension is 11 (the plans' D) or a multiple of 16.

The run's floor: what the sweep would take if a tick cost only its network call and every
network call did useful work (rows needed / 2B full-width calls), plus one env step per
decision at the batch-B step's cost per env, both timed as 100 calls in one compiled loop
(no dispatch between calls, as in the run). A run at the floor has no scheduling, no
likelihood or reverse-step math and no idle rows; the network and the physics are the
same programs as in the run.

  taskset -c 0 python benchmarks/profile_scheduler_tick.py --batch=32
  taskset -c 1 python benchmarks/profile_scheduler_tick.py --batch=64 --backend=native_ffi \
      --json=OUT.json
"""

from __future__ import annotations

import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from bench_runners import build_trained

from experiments import quiet_logs
from rdm_jax import phases, provenance, scheduler

# bench_runners' flags (--batch, --steps, --setting, --checkpoint, --repeats, --backend,
# --matmul_dtype; --json writes the timings there), with this benchmark's defaults: one
# device's block of the batch-64 run at the table's RDM setting.
FLAGS = flags.FLAGS
for _name, _default in (
    ("batch", 32),
    ("steps", 200),
    ("setting", "results/hopper-medium-expert/sweep/stochastic_table/meta.json:rdm-f0.122-s0.282"),
    ("checkpoint", "rdm_jax/checkpoints/hopper-medium-expert"),
    ("repeats", 3),
    ("backend", "native_batched"),
):
    FLAGS.set_default(_name, _default)


def _per_call_s(fn, carry, *args, n: int = 100, runs: int = 3) -> float:
    """Median over `runs` timed runs (after a warm one) of the wall seconds per call of
    `fn(carry, *args) -> carry`, called `n` times in one compiled loop: a call's cost as
    inside the scheduler's program, with no dispatch between calls."""
    loop = jax.jit(lambda c, *a: jax.lax.fori_loop(0, n, lambda i, c: fn(c, *a), c))
    jax.block_until_ready(loop(carry, *args))
    walls = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(loop(carry, *args))
        walls.append((time.perf_counter() - t0) / n)
    return statistics.median(walls)


def _median_s(fn, *args, n: int = 200) -> float:
    """Median wall seconds of `n` calls of `fn(*args)` after one warm call."""
    jax.block_until_ready(fn(*args))
    runs = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def main(argv):
    del argv  # Unused.
    quiet_logs.quiet_library_logs()
    b = FLAGS.batch
    env, planner, params, _ = build_trained(
        FLAGS.checkpoint,
        "gym",
        0.03,
        (0.5, 0.9),
        FLAGS.backend,
        1,
        FLAGS.setting,
        FLAGS.matmul_dtype,
    )
    spec = planner.spec
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    run = scheduler.make_scheduler(env, planner, FLAGS.steps).lower(params, keys).compile()
    h, d = spec.horizon, spec.model.config.transition_dim
    x = jax.random.normal(jax.random.PRNGKey(1), (b, h, d))  # [B, H, D]
    t = jnp.full((b,), 3, jnp.int32)
    kl = jnp.zeros((b,), bool).at[: b // 3].set(True)
    net = lambda x, p: phases.model_x0(spec, p, x, t, kl)  # τ⁰ [B, H, D] fed back as x
    env_state = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.vmap(env.step)
    action = jnp.zeros((b, env.action_size))
    # Each repeat: the run, then its pieces right after it (the VM's speed drifts).
    rows = []
    for _ in range(FLAGS.repeats):
        t0 = time.perf_counter()
        log, stats = jax.block_until_ready(run(params, keys))
        wall = time.perf_counter() - t0
        net_s = _per_call_s(net, x, params)
        step_s = _per_call_s(step, env_state, action)
        rows.append(dict(wall_s=wall, network_call_s=net_s, env_step_s=step_s))
    ticks = int(stats.ticks)
    decisions = int(np.asarray(log.alive).sum())
    needed, executed = int(stats.rows_needed), int(stats.rows_executed)
    for r in rows:
        r["floor_network_s"] = needed / (spec.passes * b) * r["network_call_s"]
        r["floor_physics_s"] = decisions * r["env_step_s"] / b
        r["floor_s"] = r["floor_network_s"] + r["floor_physics_s"]
        r["run_over_floor"] = r["wall_s"] / r["floor_s"]
    med = lambda k: statistics.median(r[k] for r in rows)
    wall = med("wall_s")
    print(
        f"scheduler B={b}: {wall:.3f} s, {ticks} ticks, {1e3 * wall / ticks:.2f} ms/tick, "
        f"{decisions / ticks:.1f} decisions/tick, {decisions / wall:.0f} decisions/s; forwards "
        f"needed {needed}, executed {executed}"
    )
    print(f"network, {b} rows guided: {1e3 * med('network_call_s'):.2f} ms")
    print(f"env step, {b} envs ({FLAGS.backend}): {1e3 * med('env_step_s'):.2f} ms")
    print(
        f"floor: {med('floor_s'):.3f} s ({med('floor_network_s'):.3f} network for the needed "
        f"forwards, {med('floor_physics_s'):.3f} physics), {decisions / med('floor_s'):.0f} "
        f"decisions/s; the run takes {med('run_over_floor'):.2f}x the floor"
    )
    if FLAGS.json:
        out = dict(
            batch=b,
            steps=FLAGS.steps,
            backend=FLAGS.backend,
            matmul_dtype=FLAGS.matmul_dtype,
            setting=FLAGS.setting,
            checkpoint=FLAGS.checkpoint,
            ticks=ticks,
            decisions=decisions,
            forwards_needed=needed,
            forwards_executed=executed,
            repeats=rows,
            median={k: med(k) for k in rows[0]},
            meta=provenance.provenance(sys.argv),
        )
        with open(FLAGS.json, "w") as f:
            json.dump(out, f, indent=1)
    normal = jax.jit(jax.vmap(lambda k: jax.random.normal(k, (1, h, d))))
    print(f"normal draw [{b}, 1, {h}, {d}]: {1e6 * _median_s(normal, keys):.0f} us")
    u = jax.random.uniform(jax.random.PRNGKey(2), (b * h * d,), minval=-0.99, maxval=0.99)
    erf_inv = jax.jit(jax.lax.erf_inv)
    for shape in [(b, 1, h, d), (b * h, d), (b, h * d), (b * h * d // 16, 16)]:
        us = 1e6 * _median_s(erf_inv, u.reshape(shape))
        print(f"erf_inv {shape}: {us:.0f} us")


if __name__ == "__main__":
    app.run(main)
