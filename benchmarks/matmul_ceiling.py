"""This CPU's float32 matmul ceiling in JAX (XLA:CPU) or PyTorch (not a test).

Times C = A · B for square-ish shapes big enough to be compute-bound, median of `--repeats`
after a warm-up, and prints GFLOP/s (2·M·K·N per call). Run it with each interpreter:

  python benchmarks/matmul_ceiling.py --impl=jax
  .venv-torch/bin/python benchmarks/matmul_ceiling.py --impl=torch
  python benchmarks/matmul_ceiling.py --impl=jax --shapes=128,512,512   # a planner layer

The batch-64 forwards of the 60M-parameter nets are convolutions with 1,024–8,192 rows, so
this ceiling bounds what either side can reach there.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

SHAPES = ((2048, 5120, 1024), (4096, 2560, 512), (1024, 1024, 1024))


def _time(fn, repeats: int) -> float:
    fn()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def parse_shapes(text: str) -> tuple[tuple[int, int, int], ...]:
    """ "M,K,N;M,K,N" -> ((M, K, N), ...).

    Raises:
      ValueError: a shape that is not three positive integers (the message names it).
    """
    shapes = []
    for part in text.split(";"):
        dims = part.split(",")
        if len(dims) != 3 or not all(d.strip().isdigit() and int(d) > 0 for d in dims):
            raise ValueError(f"Shape {part!r}; expected three positive integers M,K,N.")
        shapes.append(tuple(int(d) for d in dims))
    return tuple(shapes)


def run(impl: str, repeats: int, shapes=SHAPES) -> list[dict]:
    """[{impl, m, k, n, ms, gflops}] per (M, K, N) shape in `shapes`."""
    rows = []
    for m, k, n in shapes:
        if impl == "jax":
            import jax
            import jax.numpy as jnp

            a = jax.random.normal(jax.random.PRNGKey(0), (m, k))
            b = jax.random.normal(jax.random.PRNGKey(1), (k, n))
            f = jax.jit(jnp.matmul).lower(a, b).compile()
            s = _time(lambda f=f, a=a, b=b: f(a, b).block_until_ready(), repeats)
        else:
            import torch

            a, b = torch.randn(m, k), torch.randn(k, n)
            with torch.inference_mode():
                s = _time(lambda a=a, b=b: a @ b, repeats)
        rows.append(dict(impl=impl, m=m, k=k, n=n, ms=1e3 * s, gflops=2 * m * k * n / s / 1e9))
        print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--impl", choices=("jax", "torch"), required=True)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument(
        "--shapes",
        default=";".join(",".join(map(str, s)) for s in SHAPES),
        help="M,K,N;M,K,N... (default: the compute-bound shapes above).",
    )
    p.add_argument("--json", default=None, help="Write the rows here.")
    args = p.parse_args()
    out = run(args.impl, args.repeats, parse_shapes(args.shapes))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(rows=out), fh, indent=1)
