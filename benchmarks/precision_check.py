"""bf16 conv operands against float32 on a trained planner: forwards, plans, KL (not a test).

For a checkpoint, builds the planner twice (`ModelConfig.matmul_dtype` "float32" and
"bfloat16"; the same weights) and reports, in the planner's normalized space:

* one denoiser forward (τ⁰ estimate) at network steps t ∈ {1, N/2, N−1}: max and mean |Δ|;
* plans from scratch and N_f-step repairs with the same keys: max and mean |Δ| (sampling
  feeds each step's output to the next, so this includes the drift over all steps);
* the likelihood check (|I| = (5, 10, 15)) of the float32 plans: |ΔKL| per plan, against the
  KL values themselves.

Start states (and goals for goal-conditioned planners) are uniform in [−0.5, 0.5]; returns
planners are conditioned on 0.9 with guidance w = 1.2.

  python benchmarks/precision_check.py --checkpoint=rdm_jax/checkpoints/hopper-medium-expert \
      --json=results/benchmarks/cpu/precision/hopper-medium-expert.json
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from plan_fixtures import plan_conditions

from rdm_jax import checkpoint as ckpt
from rdm_jax import denoiser as denoiser_lib
from rdm_jax import likelihood, sampling
from rdm_jax import model as model_lib

_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Planner checkpoint.", required=True)
_PLANS = flags.DEFINE_integer("plans", 8, "Plans per comparison (one batch).")
_REPAIR = flags.DEFINE_integer("repair_steps", 0, "N_f of the repairs (0: N // 5).")
_TEMPERATURE = flags.DEFINE_float("temperature", 0.5, "Sampling temperature of the plans.")
_JSON = flags.DEFINE_string("json", None, "Write the report to this JSON file.")


def _stats(a, b) -> dict:
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return dict(max_abs=float(d.max()), mean_abs=float(d.mean()))


def compare(checkpoint: str, plans: int, repair_steps: int, temperature: float) -> dict:
    """The report (a dict) for one checkpoint; see the module docstring."""
    loaded = ckpt.load_checkpoint(checkpoint)
    mc = dataclasses.replace(loaded.config, matmul_dtype="float32")
    params = loaded.params.denoiser
    models = {
        p: model_lib.build_model(dataclasses.replace(mc, matmul_dtype=p))
        for p in ("float32", "bfloat16")
    }
    b, h, dim, n = plans, mc.horizon, mc.transition_dim, mc.n_diffusion_steps
    key = jax.random.PRNGKey(0)
    k_start, k_goal, k_x, k_plan, k_rep, k_kl = jax.random.split(key, 6)
    inpaint, cond, w = plan_conditions(mc, b, k_start, k_goal)
    n_f = repair_steps or max(2, n // 5)
    x = jax.random.normal(k_x, (b, h, dim))
    ts = (1, n // 2, n - 1)
    res, ref_plan = {}, None
    for prec, m in models.items():  # float32 first: its plan is the one repaired and scored
        dif = m.diffusion
        fwd = jax.jit(lambda x, t, d=dif: denoiser_lib.model_x0(d, params, x, t, cond, w))
        x0s = [fwd(x, jnp.full((b,), t, jnp.int32)) for t in ts]
        plan = jax.jit(
            lambda k, d=dif: (
                sampling.sample_from_scratch(
                    d,
                    params,
                    k,
                    (b, h, dim),
                    cond=cond,
                    inpaint=inpaint,
                    temperature=temperature,
                    guidance_w=w,
                ).x0
            )
        )(k_plan)
        ref_plan = plan if ref_plan is None else ref_plan
        rep = jax.jit(
            lambda k, d=dif, p0=ref_plan: (
                sampling.sample_from_trajectory(
                    d,
                    params,
                    k,
                    p0,
                    n_f,
                    cond=cond,
                    inpaint=inpaint,
                    temperature=temperature,
                    guidance_w=w,
                ).x0
            )
        )(k_rep)
        kl = jax.jit(
            lambda k, d=dif, p0=ref_plan: (
                likelihood.plan_kl(
                    d, params, k, p0, (5, 10, 15), cond=cond, inpaint=inpaint, guidance_w=w
                ).mean
            )
        )(k_kl)
        res[prec] = dict(x0=x0s, plan=plan, repair=rep, kl=np.asarray(kl, np.float64))
    f32, bf16 = res["float32"], res["bfloat16"]
    dkl = np.abs(bf16["kl"] - f32["kl"])
    report = dict(
        checkpoint=checkpoint,
        horizon=h,
        n_diffusion_steps=n,
        repair_steps=n_f,
        plans=b,
        condition=str(mc.condition),
        forward={f"t={t}": _stats(a, c) for t, a, c in zip(ts, f32["x0"], bf16["x0"], strict=True)},
        plan_from_scratch=_stats(f32["plan"], bf16["plan"]),
        repair=_stats(f32["repair"], bf16["repair"]),
        kl=dict(
            float32=f32["kl"].tolist(),
            bfloat16=bf16["kl"].tolist(),
            max_abs_diff=float(dkl.max()),
            max_rel_diff=float((dkl / np.maximum(np.abs(f32["kl"]), 1e-12)).max()),
        ),
    )
    return report


def main(argv):
    del argv  # Unused.
    report = compare(_CHECKPOINT.value, _PLANS.value, _REPAIR.value, _TEMPERATURE.value)
    print(json.dumps({k: v for k, v in report.items() if k != "kl"}, indent=1))
    print("KL max |Δ|", report["kl"]["max_abs_diff"], "max rel", report["kl"]["max_rel_diff"])
    if _JSON.value:
        os.makedirs(os.path.dirname(_JSON.value) or ".", exist_ok=True)
        with open(_JSON.value, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    app.run(main)
