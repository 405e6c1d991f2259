"""Cold compile time and per-call run time of one env's jitted reset and step (a script).

The test suite's cost on a 2-core CPU is mostly XLA compiles of MJX physics (BUILD_NOTES
"Test suite"), so this measures them directly: `jit(reset)` and `jit(step)` are lowered and
compiled ahead of time (`.lower(...).compile()`, timed apart), then the compiled step runs
`--steps` times from the reset state with a constant action. No persistent compilation
cache is used (it is switched off below), so every compile is cold. XLA flags come from
the environment, which is how compile-speed flags were compared:

  python benchmarks/bench_compile.py --env=hopper --physics=gym
  XLA_FLAGS=--xla_backend_optimization_level=0 python benchmarks/bench_compile.py --env=hopper
  python benchmarks/bench_compile.py --env=maze2d-umaze

Prints one JSON line: env, physics, XLA_FLAGS, reset / step trace+lower and compile seconds,
and the step's median milliseconds per call.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp

from rdm_jax import envs


def _aot(fn, *args):
    """(compiled `jit(fn)` for `args`, trace+lower seconds, compile seconds)."""
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, t1 - t0, time.perf_counter() - t1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="hopper", help="an envs.make name (default hopper)")
    parser.add_argument(
        "--physics", default="", help="locomotion physics (gym, fast, ...); '' = the env's default"
    )
    parser.add_argument("--steps", type=int, default=50, help="timed step calls (default 50)")
    args = parser.parse_args()
    if args.steps < 1:
        raise SystemExit(f"--steps must be >= 1; got {args.steps}.")
    jax.config.update("jax_compilation_cache_dir", None)  # cold compiles only
    env = envs.make(args.env, **({"physics": args.physics} if args.physics else {}))
    key = jax.random.PRNGKey(0)
    out = {"env": args.env, "physics": args.physics, "xla_flags": os.environ.get("XLA_FLAGS")}

    reset, out["reset_lower_s"], out["reset_compile_s"] = _aot(env.reset, key)
    state = reset(key)
    action = jnp.full((env.action_size,), 0.1, jnp.float32)
    step, out["step_lower_s"], out["step_compile_s"] = _aot(env.step, state, action)
    state = jax.block_until_ready(step(state, action))  # warm-up
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        state = jax.block_until_ready(step(state, action))
        times.append(time.perf_counter() - t0)
    out["step_ms"] = 1e3 * statistics.median(times)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
