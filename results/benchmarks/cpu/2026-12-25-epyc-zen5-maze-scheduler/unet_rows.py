"""The shipped Maze2D U-Maze planner's denoiser call at 1–40 rows on one core (not a test).

Times `phases.model_x0` (the planner's network call: rows x [B, H, D] at network index 3) as
50 calls in one compiled loop, each call's output fed back as the next one's input (no
dispatch between calls, as inside a runner), median of 3 timed loops after a warm one.
Prints and writes ms per call and per row for each batch B.

  D=results/benchmarks/cpu/2026-12-25-epyc-zen5-maze-scheduler
  taskset -c 1 python $D/unet_rows.py $D/unet_rows.json
"""

import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.getcwd())
from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import phases, provenance
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp

BATCHES = (1, 2, 4, 8, 20, 40)


def _looped(spec, t, kl, n: int = 50):
    """`loop(x, params)`: n network calls of rows x [B, H, D] at t [B], chained."""

    def loop(x, params):
        return jax.lax.fori_loop(0, n, lambda i, c: phases.model_x0(spec, params, c, t, kl), x)

    return loop


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else None
    loaded = ckpt.load_checkpoint("rdm_jax/checkpoints/maze2d-umaze")
    mc = loaded.config
    cfg = rp.ReplanConfig(method="rdm", n_scratch=mc.n_diffusion_steps)
    model = model_lib.build_model(mc)
    planner = planner_lib.make_planner(model, loaded.normalizers, cfg, controller="pd")
    spec = planner.spec
    params = loaded.params.with_normalizers(loaded.normalizers)
    rows = []
    for b in BATCHES:
        x = jax.random.normal(jax.random.PRNGKey(1), (b, spec.horizon, mc.transition_dim))
        t = jnp.full((b,), 3, jnp.int32)
        kl = jnp.zeros((b,), bool)
        loop = jax.jit(_looped(spec, t, kl))
        jax.block_until_ready(loop(x, params))
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(loop(x, params))
            walls.append((time.perf_counter() - t0) / 50)
        ms = 1e3 * statistics.median(walls)
        rows.append(dict(batch=b, ms_per_call=ms, ms_per_row=ms / b))
        print(f"B={b}: {ms:.2f} ms per call, {ms / b:.3f} ms per row")
    if out:
        with open(out, "w") as f:
            json.dump(dict(rows=rows, meta=provenance.provenance(sys.argv)), f, indent=1)


if __name__ == "__main__":
    main()
