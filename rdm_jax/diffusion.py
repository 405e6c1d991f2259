"""Gaussian diffusion over trajectories, one module per job:

* `rdm_jax.schedule`: the cosine schedule and its coefficients, forward noising
  (`q_sample`, `noise_to_step`), x0-from-ε, the posterior q(τ^{t−1}|τ^t, τ⁰), inpainting;
* `rdm_jax.denoiser`: `Diffusion` (a denoiser bound to a schedule) and the guided τ⁰
  estimate `model_x0`;
* `rdm_jax.sampling`: one reverse step (`reverse_step`, `ddim_step`), `strided_steps`, the
  starts (`scratch_start`, `repair_start`) and the loops (`denoise`, `denoise_ddim`,
  `sample_from_scratch`, `sample_from_trajectory`);
* `rdm_jax.likelihood`: the plan KL (`kl_level`, `step_kl`, `plan_kl`).

This module re-exports the entry points the README names (`plan_kl`,
`sample_from_scratch`, `sample_from_trajectory`, `denoise`); code in this repository imports
the modules above.
"""

from __future__ import annotations

from rdm_jax.likelihood import plan_kl
from rdm_jax.sampling import denoise, sample_from_scratch, sample_from_trajectory

__all__ = ["denoise", "plan_kl", "sample_from_scratch", "sample_from_trajectory"]
