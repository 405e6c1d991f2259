"""How close strided samplers come to the full ODE solve on a trained planner (not a test).

For a checkpoint, draws B start noises τ^N (temperature 1; start states, and goals for
goal-conditioned planners, uniform in [−0.5, 0.5] and inpainted; returns planners at 0.9
with guidance w = 1.2) and solves the probability-flow ODE from each:

* the reference: DDIM at η = 0 on every network index (S = N, the finest discretization a
  discrete-time model has);
* DDIM (η = 0) and DPM-Solver++(2M) at S steps, from the same τ^N, on each `--spacing`
  table (`sampling.strided_steps(N, S)`, `sampling.logsnr_steps(ᾱ, N, S)`).

It reports, in the planner's normalized space, the mean and max |Δ| of each plan against
the reference (the inpainted entries are exact in all of them), so a solver's error shows
without an environment's noise on top. DPM-Solver++ at S = N against the reference is the
floor: two discretizations of the same ODE on the same indices.

  D=results/benchmarks/cpu/2026-12-25-epyc-zen5-sampler-accuracy
  PYTHONPATH=.:benchmarks python benchmarks/sampler_accuracy.py \
      --checkpoint=rdm_jax/checkpoints/maze2d-umaze-reference --steps=1,2,4,8,16,32,64 \
      --json=$D/maze2d-umaze-reference.json
"""

from __future__ import annotations

import json
import os
import sys

import jax
import numpy as np
from absl import app, flags
from plan_fixtures import plan_conditions

from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import provenance, sampling

_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Planner checkpoint.", required=True)
_PLANS = flags.DEFINE_integer("plans", 64, "Plans (one batch).")
_STEPS = flags.DEFINE_list("steps", "2,4,8,16", "Strided step counts S to compare.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the start noise, states and goals.")
_SPACING = flags.DEFINE_list(
    "spacing", "trailing", "Step tables: trailing (sampling.strided_steps), logsnr (logsnr_steps)."
)
_JSON = flags.DEFINE_string("json", None, "Write the report to this JSON file.")


def _stats(a, ref) -> dict:
    d = np.abs(np.asarray(a, np.float64) - np.asarray(ref, np.float64))
    return dict(mean_abs=float(d.mean()), max_abs=float(d.max()))


def table(spacing: str, alphas_cumprod, n: int, s: int):
    """[s] ascending network indices of an s-step run over N = n (`spacing`'s table)."""
    if spacing == "trailing":
        return sampling.strided_steps(n, s)
    if spacing == "logsnr":
        return sampling.logsnr_steps(alphas_cumprod, n, s)
    raise ValueError(f"--spacing {spacing!r}; expected trailing or logsnr.")


def compare(
    checkpoint: str, plans: int, steps: list[int], seed: int, spacings=("trailing",)
) -> dict:
    """The report (a dict) for one checkpoint; see the module docstring."""
    loaded = ckpt.load_checkpoint(checkpoint)
    mc = loaded.config
    dif = model_lib.build_model(mc).diffusion
    params = loaded.params.denoiser
    b, h, dim, n = plans, mc.horizon, mc.transition_dim, mc.n_diffusion_steps
    bad = [s for s in steps if not 1 <= s <= n]
    if bad:
        raise ValueError(f"--steps {bad} outside [1, N = {n}] for {checkpoint}.")
    k_start, k_goal, k_x = jax.random.split(jax.random.PRNGKey(seed), 3)
    inpaint, cond, w = plan_conditions(mc, b, k_start, k_goal)
    xn = jax.random.normal(k_x, (b, h, dim))  # [B, H, D] τ^N at temperature 1
    kw = dict(cond=cond, inpaint=inpaint, guidance_w=w)

    def ddim(table):
        return sampling.denoise_ddim(dif, params, k_x, xn, table, eta=0.0, **kw).x0

    def dpmpp(table):
        return sampling.denoise_dpmpp_2m(dif, params, xn, table, **kw).x0

    solvers = {"ddim": ddim, "dpmpp_2m": dpmpp}  # each loop is one compiled fori_loop
    ref = ddim(np.arange(n))
    ac = dif.schedule.alphas_cumprod
    rows = []
    for spacing in spacings:
        for s in sorted(set(steps) | {n}):
            tab = table(spacing, ac, n, s)
            for name, fn in solvers.items():
                if s == n and name == "ddim":
                    continue  # the reference itself (every index, whatever the spacing)
                if s == n and spacing != spacings[0]:
                    continue  # every spacing's S = N table is every index
                row = dict(solver=name, spacing=spacing, steps=s, **_stats(fn(tab), ref))
                rows.append(row)
    return dict(
        checkpoint=checkpoint,
        horizon=h,
        n_diffusion_steps=n,
        plans=b,
        seed=seed,
        condition=str(mc.condition),
        predict_epsilon=bool(mc.predict_epsilon),
        reference="ddim eta=0, every index",
        rows=rows,
    )


def main(argv):
    del argv  # Unused.
    steps = [int(s) for s in _STEPS.value]
    report = compare(_CHECKPOINT.value, _PLANS.value, steps, _SEED.value, tuple(_SPACING.value))
    for r in report["rows"]:
        print(f"{r['solver']:9s} {r['spacing']:8s} S={r['steps']:4d}  mean |Δ| "
              f"{r['mean_abs']:.4f}  max |Δ| {r['max_abs']:.4f}")  # fmt: skip
    if _JSON.value:
        os.makedirs(os.path.dirname(_JSON.value) or ".", exist_ok=True)
        report["provenance"] = provenance.provenance(sys.argv)
        with open(_JSON.value, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    app.run(main)
