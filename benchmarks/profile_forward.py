"""Where a denoiser forward's time goes on XLA:CPU, by layer kind (not a test).

Compiles one forward of a planner configuration (`planner_configs`), writes its optimized
HLO, runs it under `jax.profiler` with XLA's per-thunk trace events
(`--xla_cpu_enable_xprof_traceme`, set here) and attributes the time to the op each thunk
runs, named by the HLO metadata (`op_name`): convolutions and matmuls, group norm, Mish,
bias / residual adds (fusions rooted there also hold the norm's scale and the Mish of the
block), the embedding MLPs, pads / slices / concatenations.

A thunk's time is its trace event's duration. Thunks that hand their work to the intra-op
thread pool (the Eigen convolutions of the 60M-parameter nets) return before it is done, so
there the attributed time falls short of the wall time; both are printed. For the Diffuser
net at batch 64 they agree within ~10 %.

  python benchmarks/profile_forward.py --config=diffuser_hopper --batch=64 \
      --hlo_out=/tmp/diffuser_b64.hlo.txt
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true"
).strip()

import collections
import glob
import gzip
import json
import re
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp
from absl import app, flags
from planner_configs import CONFIGS

from rdm_jax import model as model_lib

_CONFIG = flags.DEFINE_enum("config", "diffuser_hopper", list(CONFIGS), "Planner config.")
_BATCH = flags.DEFINE_integer("batch", 1, "Network rows (a guided step of B plans is 2B).")
_REPEATS = flags.DEFINE_integer("repeats", 5, "Profiled calls (times are per call).")
_HLO = flags.DEFINE_string("hlo_out", None, "Write the optimized HLO text here.")
_TOP = flags.DEFINE_integer("top", 10, "Slowest thunks to list.")
_JSON = flags.DEFINE_string("json", None, "Write the profile here.")

# Thread-pool and runtime events: not thunks.
_RUNTIME = ("PjitFunction", "ThreadpoolListener", "CommonPjRt", "ThunkExecutor", "Handle ")
_RUNTIME += ("Wait ", "Allocate", "ParseArguments", "PythonRef", "SlinkyThreadPool", "$")
_RUNTIME += ("end: ",)


def layer_kind(op_name: str) -> str:
    """The layer kind of an HLO op from its metadata op_name (a flax module path)."""
    last = op_name.split("/")[-1]
    if "GroupNorm" in op_name:
        return "group norm"
    if any(k in last for k in ("tanh", "softplus", "log1p", "exp", "max", "div", "select_n")):
        return "mish"
    convs = ("Conv1d", "ConvTranspose", "residual", "final_conv", "_pool", "_up")
    if last in ("dot_general", "conv_general_dilated") and any(k in op_name for k in convs):
        return "conv / matmul"
    if any(k in op_name for k in ("time_", "cond_", "Dense_0", "sin", "cos")):
        return "embedding MLPs, Dense(emb)"
    if last in ("concatenate", "pad", "slice", "stack", "reshape", "transpose", "copy"):
        return "pad / slice / concat / copy"
    if last in ("add", "mul", "sub", "broadcast_in_dim"):
        return "bias / residual add (+ fused norm, Mish)"
    return "other"


def profile(config: str, batch: int, repeats: int) -> tuple[dict, str]:
    """({kind: ms per call}, top thunks, wall ms) for one forward; and the optimized HLO."""
    mc = model_lib.ModelConfig(**CONFIGS[config]["model"])
    net = model_lib.build_model(mc)
    params = model_lib.init_params(mc, jax.random.PRNGKey(0)).denoiser
    x = jax.random.normal(jax.random.PRNGKey(1), (batch, mc.horizon, mc.transition_dim))
    t = jnp.full((batch,), 10, jnp.int32)
    cond = jnp.ones((batch, 1)) if mc.condition == "returns" else None
    mask = None if cond is None else jnp.ones((batch,))
    fn = jax.jit(lambda p, x, t: net.diffusion.apply_fn(p, x, t, cond, mask))
    compiled = fn.lower(params, x, t).compile()
    hlo = compiled.as_text()
    for _ in range(2):
        jax.block_until_ready(compiled(params, x, t))
    trace_dir = tempfile.mkdtemp(prefix="profile_forward_")
    jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
    t0 = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(compiled(params, x, t))
    wall_ms = 1e3 * (time.perf_counter() - t0) / repeats
    jax.profiler.stop_trace()
    (path,) = glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True)
    with gzip.open(path) as f:
        events = json.load(f)
    shutil.rmtree(trace_dir, ignore_errors=True)
    events = events["traceEvents"] if isinstance(events, dict) else events
    thunks = [e for e in events if e.get("ph") == "X" and not e["name"].startswith(_RUNTIME)]
    ops = dict(re.findall(r"%([\w.\-]+) = [^\n]*?op_name=\"([^\"]*)\"", hlo))
    per_thunk = collections.defaultdict(float)
    for e in thunks:
        per_thunk[e["name"]] += e.get("dur", 0) / 1e3
    kinds = collections.defaultdict(float)
    for name, ms in per_thunk.items():
        kinds[layer_kind(ops.get(name.split(":")[0].strip(), name))] += ms / repeats
    top = sorted(per_thunk.items(), key=lambda kv: -kv[1])[: _TOP.value]
    out = dict(
        config=config,
        batch=batch,
        wall_ms=wall_ms,
        traced_ms=sum(kinds.values()),
        kinds=dict(sorted(kinds.items(), key=lambda kv: -kv[1])),
        top=[(n, ms / repeats, ops.get(n.split(":")[0].strip(), "")) for n, ms in top],
    )
    return out, hlo


def main(argv):
    del argv  # Unused.
    out, hlo = profile(_CONFIG.value, _BATCH.value, _REPEATS.value)
    if _HLO.value:
        with open(_HLO.value, "w") as f:
            f.write(hlo)
    print(
        f"{out['config']} batch {out['batch']}: {out['wall_ms']:.2f} ms per call, "
        f"{out['traced_ms']:.2f} ms attributed to thunks"
    )
    for kind, ms in out["kinds"].items():
        print(f"  {kind:42s} {ms:8.2f} ms  {100 * ms / out['traced_ms']:5.1f} %")
    print("  slowest thunks:")
    for name, ms, op in out["top"]:
        print(f"    {name[:28]:28s} {ms:7.3f} ms  {op[-70:]}")
    if _JSON.value:
        with open(_JSON.value, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    app.run(main)
