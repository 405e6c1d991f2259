"""Hopper (or Walker2d): a diffusion planner with inverse dynamics and RDM replanning.

The defaults are the CPU recipe (BUILD_NOTES.md, "Planners"): a residual-MLP
denoiser over the flattened plan, horizon 32, N = 20 steps, τ⁰-prediction, returns guidance
and inverse dynamics, which hops in 8 minutes of one CPU core. The paper's Decision-Diffuser
settings are in the comments (horizon 64, N = N_s = 200, N_f = 40, I = {5, 10, 15}, ε-prediction
U-Net of dim 128); the replanning budget scales with N (N_f = N/5, I at 10-20 % of N).
Common to both: ε = 0.03 random actions, Adam 2e-4, batch 64, returns guidance (w = 1.2,
condition dropout 0.25), returns-to-go / 400, termination penalty −100.

  python -m experiments.train --config=experiments/configs/locomotion.py \
      --config.dataset=data/hopper-medium-expert.hdf5 --workdir=workdir/hopper-me
  # Walker2d: --config.env_name=walker2d
  # The paper's network: --config.model.architecture=unet --config.model.dim=128 \
  #   --config.model.horizon=64 --config.model.n_diffusion_steps=200 ... (a GPU run)

Every field is documented in `base.py`; this file sets what locomotion changes.
"""

import ml_collections

from experiments.configs import base


def get_config() -> ml_collections.ConfigDict:
    """The locomotion experiment (hopper by default)."""
    c = base.get_config()
    c.env_name = "hopper"  # "hopper" or "walker2d".
    c.env_kwargs.physics = "gym"  # "gym" (gymnasium XML, RK4) or "fast" (brax-style, Euler).
    c.env_kwargs.backend = "mjx"  # "mjx" or "native" (MuJoCo C library; the CPU cross-check).

    c.model.horizon = 32  # H (paper locomotion: 64; 32 trains faster and scores higher here).
    c.model.n_diffusion_steps = 20  # N (paper locomotion: 200; Diffuser locomotion: 20).
    c.model.condition = "returns"  # returns embedding with classifier-free guidance.
    c.model.architecture = "mlp"  # residual-MLP denoiser over the flattened plan (DD: U-Net).

    c.data.returns_scale = 400.0  # returns-to-go divisor (DD hopper: 400).
    c.data.termination_penalty = -100.0  # reward added at true terminations (DD: -100).
    c.data.normalizer = "cdf"  # DD locomotion: CDF normalizer.

    c.train.num_steps = 1_000_000  # total steps (DD: 1M); --max_wall_s bounds a CPU run.
    c.train.action_weight = 10.0  # a_0 loss weight (only with include_actions).
    c.train.inv_pairs = 256  # inverse-dynamics pairs per step (0 = all B·(H−1), DD).
    c.train.steps_per_call = 10  # train steps per jitted call (lax.scan).

    c.replan.n_scratch = 20  # N_s = N (paper locomotion: 200 = N).
    c.replan.n_future = 4  # N_f = N/5 (paper locomotion: 40 of 200).
    c.replan.n_past = 4  # N_p (RPDM), as N_f.
    c.replan.kl_steps = (2, 3, 4)  # I (paper: (5, 10, 15) of 200; step 1 is degenerate).
    c.replan.temperature = 0.5  # sampling noise scale (DD: 0.5).
    c.replan.guidance_w = 1.2  # classifier-free guidance weight (DD: 1.2).
    c.methods.dd.scratch_interval = 16  # DD: plan from scratch every 16 steps (H / 2).
    c.methods.dd.future_interval = 4  # DD: future-context repair every 4 steps (H / 8).

    c.eval.episodes_per_seed = 2  # episodes per seed.
    c.eval.epsilon = 0.03  # random-action probability (paper's stochastic setting).
    c.eval.plan_episodes = 1  # episodes whose plans are kept when log_plans.
    c.sweep.episodes_per_seed = 1  # episodes per seed and setting.
    c.sweep.dd_intervals = ((4, 0), (8, 2), (16, 4), (0, 8))  # DD (scratch, future) intervals.
    c.sweep.diffuser_intervals = (0, 8, 16)  # Diffuser scratch intervals (0 = open loop).
    return c
