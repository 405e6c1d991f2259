r"""Benchmarks the temporal U-Net: every conv layer shape per implementation, and whole forwards.

Three configurations:
  a  Diffuser hopper:          horizon 32,  D 14, dim 32,  mults (1, 2, 4, 8), no cond
  b  Decision Diffuser hopper: horizon 100, D 11, dim 128, mults (1, 4, 8),    cond_dim 1
  c  RDM locomotion:           horizon 64,  D 11, dim 128, mults (1, 4, 8),    cond_dim 1

Per forward: median (and min) wall time of the jitted, compiled function (params passed as
arguments, after warm-up, `block_until_ready`), and compile time (lower + compile)
separately. The implementations being compared are called in round-robin, so that load from
other processes on a shared CPU falls on each of them alike.

  python benchmarks/bench_networks.py --mode=net --json=/tmp/bench_net.json
  python benchmarks/bench_networks.py --mode=layers --layer_batches=1,64
"""

from __future__ import annotations

import collections
import functools
import json
import random
import statistics
import time

import jax
import jax.numpy as jnp
from absl import app, flags

from rdm_jax import layers, networks

CONFIGS = {
    "a": dict(horizon=32, transition_dim=14, dim=32, dim_mults=(1, 2, 4, 8), cond_dim=0),
    "b": dict(horizon=100, transition_dim=11, dim=128, dim_mults=(1, 4, 8), cond_dim=1),
    "c": dict(horizon=64, transition_dim=11, dim=128, dim_mults=(1, 4, 8), cond_dim=1),
}
NET_BATCHES = {"a": (1, 64), "b": (1, 2, 64, 128), "c": (1, 3, 6, 64)}

_MODE = flags.DEFINE_enum(
    "mode", "all", ["net", "layers", "grad", "all"], "What to benchmark (all = the three)."
)
_CONFIGS = flags.DEFINE_list("configs", ["a", "b", "c"], "Configurations (a, b, c).")
_IMPLS = flags.DEFINE_list(
    "net_impls", ["im2col:phase", "lax:lax"], "conv_impl:upsample_impl pairs for --mode=net."
)
_LAYER_BATCHES = flags.DEFINE_list("layer_batches", ["1", "64"], "Batch sizes, --mode=layers.")
_DTYPE = flags.DEFINE_enum("dtype", "float32", ["float32", "bfloat16"], "Compute dtype.")
_REPEATS = flags.DEFINE_integer("repeats", 15, "Minimum timed calls per measurement.")
_MIN_TIME = flags.DEFINE_float("min_time", 0.5, "Minimum seconds of timed calls.")
_CAST_PARAMS = flags.DEFINE_bool("cast_params", False, "Store params in --dtype (net mode).")
_GRAD_BATCH = flags.DEFINE_integer("grad_batch", 64, "Batch size for --mode=grad.")
_JSON = flags.DEFINE_string("json", None, "Write all rows as JSON here.")


def time_interleaved(cases: dict[str, tuple]) -> dict[str, dict]:
    """Times several jitted functions on a shared CPU, fairly.

    cases: name -> (fn, args). Each is compiled (timed), warmed up, then all are called in
    rounds (order shuffled per round) so that load from other processes falls on every case
    alike. Returns, per name: compile_s, median ms, min ms, number of calls and XLA's flop
    count.
    """
    compiled, out = {}, {}
    for name, (fn, args) in cases.items():
        start = time.perf_counter()
        compiled[name] = jax.jit(fn).lower(*args).compile()
        cost = compiled[name].cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        out[name] = dict(
            compile_s=time.perf_counter() - start, flops=float((cost or {}).get("flops", 0.0))
        )
    start = time.perf_counter()
    for _ in range(2):  # Warm-up.
        for name, (_, args) in cases.items():
            jax.block_until_ready(compiled[name](*args))
    one_round = (time.perf_counter() - start) / 2
    n = max(_REPEATS.value, min(300, int(_MIN_TIME.value / max(one_round, 1e-6))))
    times, order = collections.defaultdict(list), list(cases)
    rng = random.Random(0)
    for _ in range(n):
        rng.shuffle(order)  # A slow call can slow the next one (caches): vary who follows.
        for name in order:
            args = cases[name][1]
            start = time.perf_counter()
            jax.block_until_ready(compiled[name](*args))
            times[name].append(time.perf_counter() - start)
    for name, ts in times.items():
        out[name].update(ms=1e3 * statistics.median(ts), min_ms=1e3 * min(ts), n=n)
    return out


def _inputs(cfg: dict, batch: int):
    key_x, key_c = jax.random.split(jax.random.key(0))
    x = jax.random.normal(key_x, (batch, cfg["horizon"], cfg["transition_dim"]))  # [B, H, D]
    t = jnp.arange(batch, dtype=jnp.int32) % 200  # [B]
    cond = jax.random.normal(key_c, (batch, 1)) if cfg["cond_dim"] else None  # [B, 1]
    mask = (jnp.arange(batch) % 2 == 0).astype(jnp.float32) if cfg["cond_dim"] else None
    return x, t, cond, mask


def _models(cfg: dict, dtype) -> dict[str, networks.TemporalUnet]:
    models = {}
    for pair in _IMPLS.value:
        conv_impl, up_impl = pair.split(":")
        models[pair] = networks.TemporalUnet(
            **cfg, dtype=dtype, conv_impl=conv_impl, upsample_impl=up_impl
        )
    return models


def _params(cfg: dict, dtype):
    params = jax.jit(networks.TemporalUnet(**cfg).init)(jax.random.key(1), *_inputs(cfg, 1))
    if _CAST_PARAMS.value:
        params = jax.tree_util.tree_map(lambda p: p.astype(dtype), params)
    return params


def bench_net(name: str, dtype) -> list[dict]:
    """Whole-forward timings, every implementation pair, every batch size of config `name`."""
    cfg, rows = CONFIGS[name], []
    params, models = _params(cfg, dtype), _models(cfg, dtype)
    n_params = networks.param_count(params)
    for batch in NET_BATCHES[name]:
        args = (params, *_inputs(cfg, batch))
        res = time_interleaved({pair: (m.apply, args) for pair, m in models.items()})
        for pair, r in res.items():
            rows.append(dict(kind="net", config=name, impl=pair, batch=batch, params=n_params, **r))
            print(
                f"net {name} {pair:13s} B={batch:4d}  median {r['ms']:9.3f} ms  min "
                f"{r['min_ms']:9.3f} ms  compile {r['compile_s']:5.1f} s  "
                f"{r['flops'] / r['ms'] / 1e6:6.1f} GFLOP/s",
                flush=True,
            )
    return rows


def bench_grad(name: str, dtype) -> list[dict]:
    """Times jit(grad) of a mean-squared loss at the training batch (--grad_batch)."""
    cfg, batch = CONFIGS[name], _GRAD_BATCH.value
    params, models = _params(cfg, dtype), _models(cfg, dtype)
    x, t, cond, mask = _inputs(cfg, batch)

    def grad_fn(model):
        def loss(p, x, t, cond, mask):
            return jnp.mean((model.apply(p, x, t, cond, mask) - x) ** 2)

        return jax.grad(loss)

    args = (params, x, t, cond, mask)
    res = time_interleaved({pair: (grad_fn(m), args) for pair, m in models.items()})
    rows = []
    for pair, r in res.items():
        rows.append(dict(kind="grad", config=name, impl=pair, batch=batch, **r))
        print(
            f"grad {name} {pair:13s} B={batch:4d}  median {r['ms']:9.3f} ms  min "
            f"{r['min_ms']:9.3f} ms  compile {r['compile_s']:5.1f} s",
            flush=True,
        )
    return rows


def print_table(rows: list[dict]) -> None:
    """Markdown table of the whole-forward and gradient rows."""
    print(
        "\n| what | config | impl (conv:upsample) | batch | median ms | min ms | compile s "
        "| GFLOP/s |"
    )
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        if r["kind"] in ("net", "grad"):
            print(
                f"| {r['kind']} | {r['config']} | {r['impl']} | {r['batch']} | {r['ms']:.2f} | "
                f"{r['min_ms']:.2f} | {r['compile_s']:.1f} | "
                f"{r['flops'] / r['ms'] / 1e6:.0f} |"
            )
    counts = sorted({(r["config"], r["params"]) for r in rows if r["kind"] == "net"})
    print("params: " + ", ".join(f"{c} {n:,}" for c, n in counts))


def layer_shapes(name: str) -> collections.Counter:
    """Counter of (module, L_in, C_in, C_out, K, stride) over the conv layers of a config."""
    cfg, seen = CONFIGS[name], collections.Counter()

    def record(next_fun, args, kwargs, context):
        mod = context.module
        if context.method_name == "__call__" and isinstance(
            mod, layers.Conv1d | layers.ConvTranspose1d
        ):
            _, length, chans = args[0].shape
            seen[
                (type(mod).__name__, length, chans, mod.features, mod.kernel_size, mod.stride)
            ] += 1
        return next_fun(*args, **kwargs)

    with networks.nn.intercept_methods(record):
        jax.eval_shape(networks.TemporalUnet(**cfg).init, jax.random.key(0), *_inputs(cfg, 1))
    return seen


def bench_layers(name: str, dtype) -> list[dict]:
    """Times each conv layer shape of a config with every implementation."""
    rows, totals = [], collections.defaultdict(float)
    for (module, length, c_in, c_out, k, stride), count in sorted(layer_shapes(name).items()):
        is_up = module == "ConvTranspose1d"
        impls = layers.UPSAMPLE_IMPLS if is_up else layers.CONV_IMPLS
        for batch in map(int, _LAYER_BATCHES.value):
            x = jax.random.normal(jax.random.key(0), (batch, length, c_in), dtype)
            w = jax.random.normal(jax.random.key(1), (k, c_in, c_out), dtype) / (k * c_in) ** 0.5
            line = f"{name} {module[:6]} L={length:3d} {c_in:4d}->{c_out:4d} K={k} s={stride}"
            line += f" x{count} B={batch:3d}:"
            op = layers.conv_transpose1d if is_up else layers.conv1d
            pad = 1 if is_up else k // 2
            res = time_interleaved(
                {
                    impl: (functools.partial(op, stride=stride, padding=pad, impl=impl), (x, w))
                    for impl in impls
                }
            )
            for impl, r in res.items():
                totals[(batch, "up" if is_up else "conv", impl)] += count * r["ms"]
                rows.append(
                    dict(
                        kind="layer",
                        config=name,
                        module=module,
                        length=length,
                        c_in=c_in,
                        c_out=c_out,
                        kernel=k,
                        stride=stride,
                        count=count,
                        batch=batch,
                        impl=impl,
                        ms=r["ms"],
                        min_ms=r["min_ms"],
                    )
                )
                line += f"  {impl} {r['ms']:8.3f}"
            print(line + " ms", flush=True)
    for (batch, group, impl), ms in sorted(totals.items()):
        print(f"{name} B={batch:3d} sum over {group} layers x count, {impl:7s}: {ms:9.3f} ms")
    return rows


def main(argv):
    del argv  # Unused.
    dtype = jnp.dtype(_DTYPE.value)
    print(f"jax {jax.__version__}, devices {jax.devices()}, dtype {dtype.name}")
    rows = []
    for name in _CONFIGS.value:
        if _MODE.value in ("layers", "all"):
            rows += bench_layers(name, dtype)
        if _MODE.value in ("net", "all"):
            rows += bench_net(name, dtype)
        if _MODE.value in ("grad", "all"):
            rows += bench_grad(name, dtype)
    print_table(rows)
    if _JSON.value:
        meta = dict(jax=jax.__version__, device=str(jax.devices()[0]), dtype=dtype.name)
        with open(_JSON.value, "w") as f:
            json.dump(dict(meta=meta, rows=rows), f, indent=1)


if __name__ == "__main__":
    app.run(main)
