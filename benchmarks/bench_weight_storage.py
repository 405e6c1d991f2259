"""Does a batch-1 forward of the 60M-parameter nets wait on its weight read?

Stores the big conv kernels of a planner configuration in fewer bytes and times the same
denoiser step, interleaved (every round runs each variant once, so the VM's drift hits all
alike), against the float32 net:

  base      the library's U-Net (float32 kernels, its own conv paths);
  float32   the big kernels output-major, [O, K·C], float32 (the layout the others use);
  bfloat16  the same as the uint16 bits of their bf16 rounding, widened by a 16-bit shift;
  int8      symmetric int8 with one float32 scale per output channel.

A packed conv multiplies im2col windows with chunks of 128 output rows, each widened to
float32 just before its matmul (`lax.map`), so the float32 copy of a chunk stays in cache.
Kernels below `--min_scalars` stay float32. The packed layers are a benchmark-only override
of `layers.Conv1d` (the library does not ship them: docs/performance.md has why).

Also reports the largest |Δτ⁰| of each variant's step against `base` (random init, so a
measure of rounding, not of a trained planner's plans).

  python benchmarks/bench_weight_storage.py --config=rdm_locomotion --rows=1,2 \
      --json=results/benchmarks/cpu/weight_storage/rdm_locomotion.json
"""

from __future__ import annotations

import json
import statistics
import time
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from absl import app, flags
from jax import lax
from planner_configs import CONFIGS, device_info

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import layers, networks
from rdm_jax import model as model_lib

STORAGES = ("float32", "bfloat16", "int8")
CHUNK_ROWS = 128

_CONFIG = flags.DEFINE_enum("config", "rdm_locomotion", list(CONFIGS), "Planner config.")
_ROWS = flags.DEFINE_list(
    "rows", ["1", "2"], "Network rows per call: 1 = an unguided batch-1 step, 2 = guided."
)
_ROUNDS = flags.DEFINE_integer("rounds", 15, "Interleaved rounds (median over rounds).")
_MIN = flags.DEFINE_integer("min_scalars", 2_000_000, "Pack conv kernels at least this big.")
_DIM = flags.DEFINE_integer("dim", 0, "U-Net base channels instead of the config's (0: keep).")
_JSON = flags.DEFINE_string("json", None, "Write the results here.")


def _bf16_bits(w: jax.Array) -> jax.Array:
    """float32 -> the uint16 bits of its bfloat16 rounding (round to nearest even)."""
    u = lax.bitcast_convert_type(w, jnp.uint32)
    u = u + jnp.uint32(0x7FFF) + ((u >> 16) & jnp.uint32(1))
    return (u >> 16).astype(jnp.uint16)


def _widen(w: jax.Array) -> jax.Array:
    """A packed chunk as float32: uint16 holds bf16 bits (a shift), int8 is unscaled."""
    if w.dtype == jnp.uint16:
        return lax.bitcast_convert_type(w.astype(jnp.uint32) << 16, jnp.float32)
    return w.astype(jnp.float32)


def pack_kernel(kernel: jax.Array, storage: str) -> dict:
    """kernel [K, C, O] -> {"w": [n, O/n, K·C]} (+ {"scale": [n, O/n]} for int8)."""
    k, c, o = kernel.shape
    n = o // CHUNK_ROWS if o % CHUNK_ROWS == 0 else 1
    m = kernel.reshape(k * c, o).T  # [O, K·C]: each output channel's weights contiguous
    if storage == "int8":
        scale = jnp.max(jnp.abs(m), axis=1) / 127.0
        scale = jnp.where(scale > 0, scale, 1.0)
        q = jnp.clip(jnp.round(m / scale[:, None]), -127, 127).astype(jnp.int8)
        return {"w": q.reshape(n, o // n, k * c), "scale": scale.reshape(n, o // n)}
    w = _bf16_bits(m) if storage == "bfloat16" else m
    return {"w": w.reshape(n, o // n, k * c)}


def packed_conv1d(x: jax.Array, packed: dict, stride: int, padding: int) -> jax.Array:
    """x [B, L, C] -> [B, L', O]: im2col windows times each packed chunk in turn."""
    w, scale = packed["w"], packed.get("scale")
    n, r, kc = w.shape
    k = kc // x.shape[-1]
    out_len = (x.shape[1] + 2 * padding - k) // stride + 1
    patches = layers._windows(x, [j - padding for j in range(k)], out_len, stride)

    def chunk(args):
        wc, sc = args
        y = lax.dot_general(patches, _widen(wc), (((2,), (1,)), ((), ())))  # [B, L', r]
        return y if sc is None else y * sc

    ys = lax.map(chunk, (w, scale))  # [n, B, L', r]
    return jnp.moveaxis(ys, 0, 2).reshape(x.shape[0], out_len, n * r)


def pack_params(params: Any, storage: str, min_scalars: int) -> Any:
    """The denoiser params with each Conv1d kernel of >= min_scalars scalars packed."""

    def walk(node, name):
        if not isinstance(node, dict):
            return node
        kernel = node.get("kernel")
        conv = kernel is not None and kernel.ndim == 3 and not name.endswith("_up")
        if conv and kernel.size >= min_scalars:
            rest = {k: v for k, v in node.items() if k != "kernel"}
            return {**rest, "packed": pack_kernel(kernel, storage)}
        return {k: walk(v, k) for k, v in node.items()}

    return walk(dict(params), "")


class Conv1d(layers.Conv1d):  # Same class name: flax names submodules after it.
    """layers.Conv1d that reads a packed kernel where the params hold one."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if not self.has_variable("params", "packed"):
            return super().__call__(x)
        fan_in = self.kernel_size * x.shape[-1]
        bias = self.param("bias", layers._torch_uniform(fan_in), (self.features,))
        pad = self.kernel_size // 2 if self.padding is None else self.padding
        return packed_conv1d(x, self.get_variable("params", "packed"), self.stride, pad) + bias


def run(config: str, rows: list[int], rounds: int, min_scalars: int, dim: int = 0) -> list[dict]:
    """Interleaved step times (ms, median over rounds) per variant and row count."""
    bad = [n for n in rows if n not in (1, 2)]
    if bad:
        raise ValueError(f"--rows values {bad}; expected 1 (unguided) or 2 (guided).")
    networks.Conv1d = Conv1d  # TemporalUnet looks the class up in `networks` when called.
    spec = CONFIGS[config]
    mc = model_lib.ModelConfig(**{**spec["model"], **({"dim": dim} if dim else {})})
    dif = model_lib.build_model(mc).diffusion
    params = jax.jit(lambda k: model_lib.init_params(mc, k))(jax.random.PRNGKey(0)).denoiser
    variants = {"base": params}
    for s in STORAGES:
        variants[s] = jax.jit(lambda p, s=s: pack_params(p, s, min_scalars))(params)
    packed_bytes = {v: sum(a.nbytes for a in jax.tree.leaves(p)) for v, p in variants.items()}
    x = jax.random.normal(jax.random.PRNGKey(1), (1, mc.horizon, mc.transition_dim))
    cond = jnp.ones((1, 1)) if mc.condition == "returns" else None
    t = jnp.full((1,), 10, jnp.int32)
    out = []
    for n_rows in rows:
        w = spec["guidance_w"] if n_rows == 2 else None
        step = jax.jit(lambda p, x, t=t, c=cond, w=w: denoiser_lib.model_x0(dif, p, x, t, c, w))
        compiled = {v: step.lower(p, x).compile() for v, p in variants.items()}
        x0 = {v: jax.block_until_ready(compiled[v](p, x)) for v, p in variants.items()}
        times = {v: [] for v in variants}
        for _ in range(rounds):
            for v, p in variants.items():
                t0 = time.perf_counter()
                jax.block_until_ready(compiled[v](p, x))
                times[v].append(time.perf_counter() - t0)
        base = statistics.median(times["base"])
        for v in variants:
            med = statistics.median(times[v])
            row = dict(
                config=config,
                dim=mc.dim,
                rows=n_rows,
                variant=v,
                step_ms=1e3 * med,
                min_ms=1e3 * min(times[v]),
                speedup_vs_base=base / med,
                max_abs_dx0=float(jnp.max(jnp.abs(x0[v] - x0["base"]))),
                param_bytes=packed_bytes[v],
            )
            out.append(row)
            print(json.dumps(row), flush=True)
    return out


def main(argv):
    del argv
    rows = [int(r) for r in _ROWS.value]
    rows = run(_CONFIG.value, rows, _ROUNDS.value, _MIN.value, _DIM.value)
    if _JSON.value:
        meta = dict(rounds=_ROUNDS.value, min_scalars=_MIN.value, chunk_rows=CHUNK_ROWS)
        with open(_JSON.value, "w") as f:
            json.dump(dict(env=device_info(), meta=meta, rows=rows), f, indent=1)


if __name__ == "__main__":
    app.run(main)
