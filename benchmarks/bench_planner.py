"""Micro-benchmark of the diffusion planner on this machine (not a test).

Times, for a planner configuration: one denoiser forward, a full N-step plan from scratch
(guided: cond + uncond in one batched forward per step), an N_f-step repair from an existing
plan, and one likelihood check (|I| steps as one batched forward). Each function is jitted
once; compile time is reported separately; the rest is the median of `--repeats` runs.

  python benchmarks/bench_planner.py --config=rdm_locomotion --batch=1,64
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
from absl import app, flags
from planner_configs import CONFIGS, device_info, median_after_warmup

from rdm_jax import denoiser as denoiser_lib
from rdm_jax import likelihood, sampling
from rdm_jax import model as model_lib
from rdm_jax import schedule as schedule_lib

_CONFIG = flags.DEFINE_enum("config", "rdm_locomotion", list(CONFIGS), "Planner configuration.")
_BATCH = flags.DEFINE_list("batch", ["1", "64"], "Batch sizes to time.")
_REPEATS = flags.DEFINE_integer("repeats", 5, "Timed runs per measurement (median).")
_KL_STEPS = flags.DEFINE_list("kl_steps", ["5", "10", "15"], "Likelihood step set I.")
_SKIP_PLAN_AT = flags.DEFINE_integer(
    "skip_plan_above", 1_000_000, "Skip full plans for batches larger than this."
)
_MEASURE = flags.DEFINE_multi_enum(
    "measure",
    ["forward", "kl", "repair", "plan"],
    ["forward", "kl", "repair", "plan"],
    "What to time (repeat the flag); the full plan at batch 64 on CPU takes ~15 min a run.",
)
_JSON = flags.DEFINE_string("json", None, "Write results to this JSON file.")


def _time(fn, *args, repeats):
    """(compile seconds, median run seconds): AOT compile, then `median_after_warmup`."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    run = lambda: jax.block_until_ready(compiled(*args))
    return compile_s, median_after_warmup(run, repeats)


def _bench_batch(dif, params, mc, spec, b, repeats, kl_steps):
    """Times forward / KL / repair / full plan at batch b; returns a result row."""
    w = spec["guidance_w"]
    shape = (b, mc.horizon, mc.transition_dim)
    cond = jnp.ones((b, 1)) if mc.condition == "returns" else None
    start = jnp.zeros((b, mc.obs_dim))
    inp = schedule_lib.inpaint_states(b, mc.horizon, mc.transition_dim, {0: start}, mc.obs_offset)
    x = jax.random.normal(jax.random.PRNGKey(1), shape)
    t = jnp.full((b,), 10, jnp.int32)
    key = jax.random.PRNGKey(2)

    fwd = jax.jit(lambda p, x, t: denoiser_lib.model_x0(dif, p, x, t, cond, w))
    kl = jax.jit(
        lambda p, k, x0: likelihood.plan_kl(dif, p, k, x0, kl_steps, cond=cond, guidance_w=w)
    )
    repair = jax.jit(
        lambda p, k, x0: sampling.sample_from_trajectory(
            dif, p, k, x0, spec["repair_steps"], cond=cond, inpaint=inp, guidance_w=w
        )
    )
    scratch = jax.jit(
        lambda p, k: sampling.sample_from_scratch(
            dif, p, k, shape, cond=cond, inpaint=inp, temperature=0.5, guidance_w=w
        )
    )
    passes = denoiser_lib.forwards_per_step(cond, w)
    row = dict(batch=b)
    measure = set(_MEASURE.value)
    if "forward" in measure:
        c, m = _time(fwd, params, x, t, repeats=repeats)
        row.update(step_compile_s=c, step_ms=1e3 * m, ms_per_forward=1e3 * m / passes)
    if "kl" in measure:
        c, m = _time(kl, params, key, x, repeats=repeats)
        row.update(kl_compile_s=c, kl_ms=1e3 * m)
    if "repair" in measure:
        c, m = _time(repair, params, key, x, repeats=repeats)
        row.update(repair_steps=spec["repair_steps"], repair_compile_s=c, repair_s=m)
    if "plan" in measure and b <= _SKIP_PLAN_AT.value:
        c, m = _time(scratch, params, key, repeats=max(1, min(repeats, 3)))
        row.update(plan_steps=mc.n_diffusion_steps, plan_compile_s=c, plan_s=m)
    return row


def run(config_name: str, batches: list[int], repeats: int, kl_steps: tuple[int, ...]):
    """Returns a list of result rows (dicts) for one configuration."""
    spec = CONFIGS[config_name]
    mc = model_lib.ModelConfig(**spec["model"])
    planner = model_lib.build_model(mc)
    params = jax.jit(lambda k: model_lib.init_params(mc, k))(jax.random.PRNGKey(0)).denoiser
    rows = []
    for b in batches:
        row = _bench_batch(planner.diffusion, params, mc, spec, b, repeats, kl_steps)
        row.update(config=config_name, params=sum(a.size for a in jax.tree.leaves(params)))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(argv):
    del argv  # Unused.
    rows = run(
        _CONFIG.value,
        [int(b) for b in _BATCH.value],
        _REPEATS.value,
        tuple(int(s) for s in _KL_STEPS.value),
    )
    env = device_info()
    nan = float("nan")
    print(f"{'config':16s} {'B':>4s} {'ms/fwd':>8s} {'KL ms':>8s} {'repair s':>9s} {'plan s':>8s}")
    for r in rows:
        print(
            f"{r['config']:16s} {r['batch']:4d} {r.get('ms_per_forward', nan):8.2f} "
            f"{r.get('kl_ms', nan):8.1f} {r.get('repair_s', nan):9.3f} {r.get('plan_s', nan):8.3f}"
        )
    if _JSON.value:
        with open(_JSON.value, "w") as f:
            json.dump(dict(env=env, rows=rows), f, indent=1)


if __name__ == "__main__":
    app.run(main)
