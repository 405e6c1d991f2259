"""The shipped hopper MLP's guided forward with float32 and bf16 matmul operands (not a test).

One process, the two programs alternating: `phases.model_x0` of the hopper-medium-expert
planner (its weights) on 64 rows with guidance (128 per-sample forwards), 300 calls in a
compiled loop per timed run. Prints and writes the ms per call, the per-pair ratios and the
largest |bf16 - f32| of one call's tau0 estimates.

  taskset -c 1 python results/benchmarks/cpu/2026-12-25-epyc-zen5-bf16-mlp/forward_ab.py 8 OUT.json
"""

import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path[:0] = [os.path.join(os.getcwd(), "benchmarks"), os.getcwd()]
from absl import flags  # noqa: E402
from in_process_ab import hopper_rdm  # noqa: E402

from rdm_jax import phases  # noqa: E402

CALLS = 300


def main():
    flags.FLAGS(sys.argv[:1])
    rounds = int(sys.argv[1])
    out = sys.argv[2] if len(sys.argv) > 2 else None
    b = 64
    x = jax.random.normal(jax.random.PRNGKey(1), (b, 32, 11))  # [B, H, D]
    t = jnp.arange(b, dtype=jnp.int32) % 20
    kl = jnp.zeros((b,), bool).at[: b // 3].set(True)
    programs, once = {}, {}
    for name, dtype in (("float32", None), ("bfloat16", "bfloat16")):
        _, planner, params = hopper_rdm("native_batched", dtype)
        spec = planner.spec

        def loop(p, x, spec=spec):
            body = lambda i, x: phases.model_x0(spec, p, x, t, kl)
            return jax.lax.fori_loop(0, CALLS, body, x)

        programs[name] = (jax.jit(loop), params)
        once[name] = np.asarray(phases.model_x0(spec, params, x, t, kl))
    walls = {k: [] for k in programs}
    for fn, p in programs.values():
        jax.block_until_ready(fn(p, x))
    for _ in range(rounds):
        for name, (fn, p) in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(p, x))
            walls[name].append(1e3 * (time.perf_counter() - t0) / CALLS)
    res = dict(
        rows=b,
        forwards_per_call=2 * b,
        ms_per_call=walls,
        median_ms={k: statistics.median(v) for k, v in walls.items()},
        pair_ratios=[a / c for a, c in zip(walls["float32"], walls["bfloat16"], strict=True)],
        max_abs_diff=float(np.abs(once["bfloat16"] - once["float32"]).max()),
        max_abs_out=float(np.abs(once["float32"]).max()),
        devices=jax.device_count(),
    )
    res["median_pair_ratio"] = statistics.median(res["pair_ratios"])
    print(json.dumps(res, indent=1))
    if out:
        with open(out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
