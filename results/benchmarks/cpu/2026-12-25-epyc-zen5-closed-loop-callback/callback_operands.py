"""What one `jax.pure_callback` costs with five small operands and with one (not a test).

Each call of a jitted loop of 100 callbacks: five operands shaped as the hopper physics
callback's (qpos, qvel, warm start [32, 6], ctrl [32, 3], active [32]) or one [32, 22]
operand, each returning [32, 18] zeros. Prints microseconds per callback (median of 50).

  taskset -c 0 python results/benchmarks/cpu/2026-12-25-epyc-zen5-closed-loop-callback/\
    callback_operands.py
"""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
from planner_configs import median_after_warmup

OUT = jax.ShapeDtypeStruct((32, 18), jnp.float32)


def _zeros(*args):
    del args
    return np.zeros((32, 18), np.float32)


def _median_us(fn, *args, n=50):
    """Median microseconds of `n` calls of `fn(*args)` after a warm-up (the benchmarks' rule)."""
    return 1e6 * median_after_warmup(lambda: jax.block_until_ready(fn(*args)), n)


@jax.jit
def five(a, b, c, d, e):
    body = lambda i, acc: acc + jax.pure_callback(_zeros, OUT, a + acc[:, :6], b, c, d, e)
    return jax.lax.fori_loop(0, 100, body, jnp.zeros((32, 18)))


@jax.jit
def one(a):
    body = lambda i, acc: acc + jax.pure_callback(_zeros, OUT, a + acc[:, :1])
    return jax.lax.fori_loop(0, 100, body, jnp.zeros((32, 18)))


if __name__ == "__main__":
    x6, x3, mask = jnp.zeros((32, 6)), jnp.zeros((32, 3)), jnp.zeros((32,), bool)
    print(f"five operands: {_median_us(five, x6, x6, x6, x3, mask) / 100:.1f} us a callback")
    print(f"one operand: {_median_us(one, jnp.zeros((32, 22))) / 100:.1f} us a callback")
