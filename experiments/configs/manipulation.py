"""Manipulation (open-box, close-box, close-fridge): a state planner with inverse dynamics.

Derived from `locomotion.py` (every field is documented in `base.py`); this file sets
what differs. The replanning budget is the paper's RLBench setting (its release: N_s = 400,
N_f = 100, I = {10, 20, 30}), so the model has N = 400 diffusion steps. The denoiser is the
CPU recipe's residual MLP over the flattened plan, horizon 64 (a demo drives the
hinge through its arc in about 40 steps and finishes by step 80 of 200). Plans are
conditioned on the current state only (no returns guidance: the demonstrations are an
imitation target, most of them succeed, and guidance would double every forward).

  python -m experiments.train --config=experiments/configs/manipulation.py \
      --config.env_name=open-box --config.dataset=data/open-box-demos.hdf5 \
      --workdir=workdir/open-box
  python -m experiments.evaluate --config=experiments/configs/manipulation.py \
      --config.env_name=open-box --workdir=workdir/open-box
  # With disturbances (the hinge nudged back, the grasp pulled away):
  #   --config.eval.disturbance=nudge
"""

import ml_collections

from experiments.configs import locomotion


def get_config() -> ml_collections.ConfigDict:
    """The manipulation experiment (open-box by default)."""
    c = locomotion.get_config()
    c.env_name = "open-box"  # "open-box", "close-box" or "close-fridge".
    c.env_kwargs = ml_collections.ConfigDict()  # the manipulation envs take no extra options.

    c.model.horizon = 64  # H: 64 steps of 40 ms (a demo's drive phase is about 40 steps).
    c.model.n_diffusion_steps = 400  # N = N_s (paper RLBench: N_s = 400).
    c.model.condition = "none"  # current state inpainted; no returns guidance.
    c.model.mlp_width = 512  # MLP denoiser hidden width.
    c.model.mlp_depth = 3  # MLP denoiser residual blocks.

    c.data.max_path_length = 200  # demonstrations: 200 steps.
    c.data.discount = 1.0  # returns-to-go (recorded, unused without returns conditioning).
    c.data.returns_scale = 1.0  # an episode's return is about 1 (the hinge's progress).
    c.data.termination_penalty = 0.0  # episodes never terminate.
    c.data.normalizer = "limits"  # Diffuser's normalizer: the data range onto [-1, 1].

    c.train.learning_rate = 1e-3  # CPU recipe: larger steps for a short run.
    c.train.num_steps = 40_000  # total steps; --max_wall_s bounds a CPU run.
    c.train.ema_start = 1000  # steps before the EMA starts tracking.
    c.train.cond_dropout = 0.0  # no condition to drop.
    c.train.log_every = 500  # progress every 500 steps.
    c.train.save_every = 2000  # checkpoint every 2000 steps (resumable).
    c.train.keep_period = 10_000  # keep the checkpoints at multiples of 10k steps.

    c.replan.n_scratch = 400  # N_s (paper RLBench).
    c.replan.n_future = 100  # N_f (paper RLBench).
    c.replan.n_past = 100  # N_p (RPDM), as N_f.
    c.replan.kl_steps = (10, 20, 30)  # I (paper RLBench).
    c.replan.guidance_w = 1.0  # no guidance (condition "none").
    c.methods.dd.scratch_interval = 32  # DD: scratch every 32 steps (H / 2).
    c.methods.dd.future_interval = 8  # DD: future-context repair every 8 steps (H / 8).

    c.eval.episode_length = 200  # T: the demonstrations' length.
    c.eval.epsilon = 0.0  # no random actions; disturbances come from c.eval.disturbance.
    c.eval.seeds = (100, 101, 102, 103, 104)  # evaluation seeds.
    c.eval.episodes_per_seed = 4  # episodes per seed.
    c.eval.log_plans = True  # 200-step episodes: plans are small enough to keep.
    c.eval.calibration_states = 32  # M fresh calibration plans.
    c.sweep.dd_intervals = ((8, 0), (16, 4), (32, 8), (0, 16))  # DD (scratch, future).
    c.sweep.diffuser_intervals = (0, 16, 32)  # Diffuser scratch intervals (0 = open loop).
    return c
