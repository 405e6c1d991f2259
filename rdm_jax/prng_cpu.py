"""Threefry on XLA:CPU without a while loop per draw (the same bits, fewer thunks).

JAX lowers its threefry2x32 hash for the CPU as a `fori_loop` over the hash's five rounds
(`jax._src.random.threefry2x32`, "rolled loops", to keep compile time down); on GPU and
TPU it emits the same rounds unrolled. On the CPU every `jax.random` draw in a compiled
loop then runs as its own while loop of small thunks, which XLA cannot fuse with the code
around it. In the batched scheduler's tick (32 episodes, the shipped hopper planner, a few
[H, D] normal draws per episode) those loops took about a sixth of the tick
(docs/performance.md, "Where a tick goes").

`install()` registers JAX's own unrolled lowering of the hash for the CPU platform. The
hash is 32-bit integer adds, rotations and xors, so every key and every random number is
bit for bit what the rolled loop computes (tested); only the compiled code changes: in
that tick it ran faster and compiled faster (7 s against 12–17 s for the scheduler).
`rdm_jax.rollout` calls it on import, so every runner, the scheduler and calibration get
it. Set `RDM_JAX_ROLLED_THREEFRY=1` to keep JAX's default (e.g. to time both).
"""

from __future__ import annotations

import os

_ENV_OPT_OUT = "RDM_JAX_ROLLED_THREEFRY"
_installed = False


def install() -> bool:
    """Registers the unrolled threefry lowering for "cpu" (idempotent).

    Affects programs lowered afterwards, in this process. Does nothing where
    `RDM_JAX_ROLLED_THREEFRY` is set to a non-empty value other than "0", or where this
    JAX lacks the private pieces it uses (then JAX's default stays).

    Returns:
      True if the unrolled lowering is in place for the CPU after the call.
    """
    global _installed
    if _installed:
        return True
    if os.environ.get(_ENV_OPT_OUT, "") not in ("", "0"):
        return False
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as threefry
    except ImportError:  # a JAX whose internals moved: keep its own lowering
        return False
    rule = getattr(threefry, "_threefry2x32_lowering_rule", None)
    prim = getattr(threefry, "threefry2x32_p", None)
    if rule is None or prim is None:
        return False
    mlir.register_lowering(prim, rule, platform="cpu")
    _installed = True
    return True
