"""Hopper (or Walker2d): a diffusion planner with inverse dynamics and RDM replanning.

The defaults are the CPU recipe of issue 15 (BUILD_NOTES.md, "CPU recipe"): a residual-MLP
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
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    """The locomotion experiment (hopper by default)."""
    c = ml_collections.ConfigDict()
    c.env_name = "hopper"  # "hopper" or "walker2d".
    c.dataset = ""  # D4RL-layout HDF5 file, e.g. hopper-medium-expert; required.
    c.env_kwargs = ml_collections.ConfigDict()  # extra envs.make arguments.
    c.env_kwargs.physics = "gym"  # "gym" (gymnasium XML, RK4) or "fast" (brax-style, Euler).
    c.env_kwargs.backend = "mjx"  # "mjx" or "native" (MuJoCo C library; the CPU cross-check).

    c.model = ml_collections.ConfigDict()  # planner networks and diffusion (model.ModelConfig).
    c.model.horizon = 32  # H (paper locomotion: 64; 32 trains faster and scores higher here).
    c.model.n_diffusion_steps = 20  # N (paper locomotion: 200; Diffuser locomotion: 20).
    c.model.predict_epsilon = False  # τ⁰-prediction (Diffuser); DD predicts ε.
    c.model.clip_denoised = True  # clip predicted τ⁰ to [-1, 1].
    c.model.include_actions = False  # states only; actions from inverse dynamics (DD).
    c.model.dim = 32  # U-Net base channels / MLP embedding width (DD U-Net: 128).
    c.model.dim_mults = (1, 4, 8)  # U-Net channel multipliers (DD: (1, 4, 8)); unused by "mlp".
    c.model.condition = "returns"  # returns embedding with classifier-free guidance.
    c.model.use_inverse_dynamics = True  # MLP (s_t, s_t+1) -> a_t.
    c.model.inv_hidden_dim = 256  # inverse-dynamics hidden width (DD: 256).
    c.model.architecture = "mlp"  # denoiser: "mlp" (TrajectoryMLP) or "unet" (DD's U-Net).
    c.model.mlp_width = 512  # MLP denoiser: hidden width (architecture "mlp" only).
    c.model.mlp_depth = 3  # MLP denoiser: residual blocks (architecture "mlp" only).

    c.data = ml_collections.ConfigDict()  # training windows (data.SequenceConfig).
    c.data.max_path_length = 1000  # D4RL locomotion episodes: 1000 steps.
    c.data.use_padding = True  # windows may run into edge padding after an episode.
    c.data.discount = 0.99  # returns-to-go discount (DD: 0.99).
    c.data.returns_scale = 400.0  # returns-to-go divisor (DD hopper: 400).
    c.data.termination_penalty = -100.0  # reward added at true terminations (DD: -100).
    c.data.normalizer = "cdf"  # DD locomotion: CDF normalizer.

    c.train = ml_collections.ConfigDict()  # optimization (training.TrainConfig).
    c.train.learning_rate = 2e-4  # Adam step size (paper: 2e-4).
    c.train.batch_size = 64  # windows per step (paper: 64).
    c.train.num_steps = 1_000_000  # total steps (DD: 1M); --max_wall_s bounds a CPU run.
    c.train.ema_decay = 0.995  # EMA decay (DD: 0.995).
    c.train.ema_start = 1000  # steps before the EMA starts tracking.
    c.train.action_weight = 10.0  # a_0 loss weight (only with include_actions).
    c.train.cond_dropout = 0.25  # returns-condition dropout for guidance (DD: 0.25).
    c.train.inv_loss_weight = 1.0  # inverse-dynamics loss weight.
    c.train.grad_clip_norm = 0.0  # global-norm clipping; 0 = off.
    c.train.inv_pairs = 256  # inverse-dynamics pairs per step (0 = all B·(H−1), DD).
    c.train.steps_per_call = 10  # train steps per jitted call (lax.scan).
    c.train.seed = 0  # root seed of init, batches and noise.
    c.train.log_every = 1000  # steps between progress logs (a multiple of steps_per_call).
    c.train.save_every = 20_000  # steps between checkpoints (a multiple of steps_per_call).
    c.train.keep_period = 0  # checkpoints at multiples of this step are kept (0: newest 3).

    c.replan = ml_collections.ConfigDict()  # shared by all methods (replan.ReplanConfig).
    c.replan.n_scratch = 20  # N_s = N (paper locomotion: 200 = N).
    c.replan.n_future = 4  # N_f = N/5 (paper locomotion: 40 of 200).
    c.replan.n_past = 4  # N_p (RPDM), as N_f.
    c.replan.kl_steps = (2, 3, 4)  # I (paper: (5, 10, 15) of 200; step 1 is degenerate).
    c.replan.future_threshold = 0.5  # RDM future threshold (nats); replaced by calibration.
    c.replan.scratch_threshold = 0.7  # RDM scratch threshold (nats); replaced by calibration.
    c.replan.scratch_interval = 0  # DD / Diffuser: scratch every k steps (0: when exhausted).
    c.replan.future_interval = 0  # DD: future-context repair every k steps (0: never).
    c.replan.distance_threshold = 0.1  # SDM: normalized state error that triggers a repair.
    # Scratch once H-1 steps since the last scratch plan (None: on for rdm/rpdm only).
    c.replan.periodic_scratch = ml_collections.config_dict.placeholder(bool)
    c.replan.kl_context = "observed_prefix"  # KL scores: "observed_prefix" or "remaining".
    c.replan.past_shift = False  # RPDM: False = paper (executed states fixed in place).
    c.replan.past_context = 8  # RPDM with past_shift: executed states kept (window).
    c.replan.temperature = 0.5  # sampling noise scale (DD: 0.5).
    c.replan.renoise_scale = 1.0  # forward-noise scale when re-noising a plan.
    c.replan.guidance_w = 1.2  # classifier-free guidance weight (DD: 1.2).
    c.replan.target_return = 0.9  # returns condition in scaled units (DD hopper: 0.9).

    c.methods = ml_collections.ConfigDict()  # per-method overrides of c.replan.
    c.methods.rdm = ml_collections.ConfigDict()  # RDM: calibrated thresholds.
    c.methods.dd = ml_collections.ConfigDict()  # DD: fixed-interval replanning.
    c.methods.dd.scratch_interval = 16  # DD: plan from scratch every 16 steps (H / 2).
    c.methods.dd.future_interval = 4  # DD: future-context repair every 4 steps (H / 8).
    c.methods.diffuser = ml_collections.ConfigDict()  # Diffuser: replanning from scratch only.
    c.methods.diffuser.scratch_interval = 0  # Diffuser: open loop (replan when exhausted).
    c.methods.sdm = ml_collections.ConfigDict()  # SDM: c.replan.distance_threshold.
    c.methods.rpdm = ml_collections.ConfigDict()  # RPDM: calibrated thresholds.

    c.eval = ml_collections.ConfigDict()  # evaluation (evaluate.py) and calibration.
    c.eval.env_name = ""  # env to evaluate on ("" = the checkpoint's env).
    c.eval.methods = ("rdm", "dd", "diffuser")  # methods to compare.
    c.eval.seeds = (100, 101, 102, 103, 104)  # evaluation seeds (disjoint from calibration).
    c.eval.episodes_per_seed = 2  # episodes per seed; keys fold_in(PRNGKey(seed), episode).
    c.eval.episode_length = 0  # T; 0 = 1000 (D4RL).
    c.eval.epsilon = 0.03  # random-action probability (paper's stochastic setting).
    c.eval.disturbance = "none"  # manipulation only: "none" | "grasp" | "nudge" | "both".
    c.eval.mode = "map"  # "map": only taken branches run; "vmap": lock-step.
    c.eval.batch_size = 0  # episodes per compiled call (0 = all); progress logs per call.
    c.eval.log_plans = False  # plans of 1000-step episodes are large; off by default.
    c.eval.plan_episodes = 1  # episodes whose plans are kept when log_plans.
    c.eval.controller = "auto"  # planner controller ("auto": inverse dynamics here).
    c.eval.calibrate = True  # set RDM/RPDM thresholds from fresh-plan KL quantiles.
    c.eval.calibration_seed = 9000  # seed of the calibration starts and plans.
    c.eval.calibration_source = "fresh"  # "fresh" plans or plans "in_use" at every age.
    c.eval.calibration_states = 64  # M start states (env resets) for fresh calibration.
    c.eval.calibration_episodes = 8  # episodes for in-use calibration.
    c.eval.calibration_interval = 0  # in-use: scratch every k steps (0: open loop, ages < H).
    c.eval.future_quantile = 0.9  # future threshold = this quantile of fresh-plan KL.
    c.eval.scratch_quantile = 0.99  # scratch threshold = this quantile × margin.
    c.eval.scratch_margin = 1.5  # multiplier of the scratch quantile (>= 1).

    c.sweep = ml_collections.ConfigDict()  # return-vs-diffusion-budget grid (sweep.py).
    c.sweep.seeds = (200, 201, 202, 203, 204)  # tuning seeds, disjoint from c.eval.seeds.
    c.sweep.episodes_per_seed = 1  # episodes per seed and setting.
    c.sweep.rdm_quantiles = ((0.5, 0.9), (0.8, 0.95), (0.9, 0.99), (0.97, 0.999))  # RDM points.
    c.sweep.rdm_n_future = ()  # N_f of every RDM point (() = c.replan.n_future).
    c.sweep.rdm_periodic_scratch = ()  # periodic scratch of every RDM point (ablation).
    c.sweep.rpdm_quantiles = ()  # RPDM points, as rdm_quantiles.
    c.sweep.dd_intervals = ((4, 0), (8, 2), (16, 4), (0, 8))  # DD (scratch, future) intervals.
    c.sweep.diffuser_intervals = (0, 8, 16)  # Diffuser scratch intervals (0 = open loop).
    c.sweep.sdm_thresholds = ()  # SDM distance thresholds.
    c.sweep.log_plans = False  # plans are not kept in sweeps (memory).
    return c
