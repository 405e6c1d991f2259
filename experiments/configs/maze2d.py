"""Maze2D U-Maze with a Diffuser-style planner and RDM replanning (paper settings).

Paper values are from DESIGN.md §3 (RDM, NeurIPS 2023) and Diffuser's Maze2D setup: horizon
128 (U-Maze; 256 for Medium/Large), N = N_s = 256, N_f = 80, I = {5, 10, 15}, Adam 2e-4,
batch 64. Diffuser's Maze2D model predicts τ⁰, plans actions and states, is conditioned by
inpainting the goal at the last position, and is executed by a PD tracker.

  python -m experiments.train --config=experiments/configs/maze2d.py \
      --config.dataset=data/maze2d-umaze.hdf5 --workdir=workdir/maze2d-umaze
  # Medium: --config.env_name=maze2d-medium --config.model.horizon=256
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    """The Maze2D U-Maze experiment."""
    c = ml_collections.ConfigDict()
    c.env_name = "maze2d-umaze"  # env the planner is trained for (rdm_jax.envs.ENV_NAMES).
    c.dataset = ""  # D4RL-layout HDF5 file (experiments/make_dataset.py writes one); required.
    c.env_kwargs = ml_collections.ConfigDict()  # extra envs.make arguments (none for mazes).

    c.model = ml_collections.ConfigDict()  # planner networks and diffusion (model.ModelConfig).
    c.model.horizon = 128  # H; paper: 128 U-Maze, 256 Medium / Large.
    c.model.n_diffusion_steps = 256  # N; paper Maze2D: 256.
    c.model.predict_epsilon = False  # Diffuser Maze2D predicts τ⁰ (False), DD predicts ε.
    c.model.clip_denoised = True  # clip predicted τ⁰ to [-1, 1] in normalized space.
    c.model.include_actions = True  # plan (action, state) pairs, as Diffuser does.
    c.model.dim = 32  # U-Net base channels (Diffuser: 32).
    c.model.dim_mults = (1, 4, 8)  # U-Net channel multipliers (Diffuser Maze2D: (1, 4, 8)).
    c.model.condition = "goal"  # goal inpainted at the last plan position.
    c.model.use_inverse_dynamics = False  # the PD tracker executes the plan; no inverse model.
    c.model.inv_hidden_dim = 256  # inverse-dynamics width (unused here).
    c.model.architecture = "unet"  # denoiser: "unet" (temporal U-Net) or "mlp" (TrajectoryMLP).
    c.model.mlp_width = 512  # MLP denoiser: hidden width (architecture "mlp" only).
    c.model.mlp_depth = 3  # MLP denoiser: residual blocks (architecture "mlp" only).

    c.data = ml_collections.ConfigDict()  # training windows (data.SequenceConfig).
    c.data.max_path_length = 40000  # longest episode kept (Diffuser Maze2D: 40000).
    c.data.use_padding = True  # windows may end in the repeated final (goal) state.
    c.data.discount = 0.99  # returns-to-go discount (unused by goal planners).
    c.data.returns_scale = 1.0  # returns-to-go divisor (unused by goal planners).
    c.data.termination_penalty = 0.0  # Maze2D never terminates.
    c.data.normalizer = "limits"  # Diffuser Maze2D: LimitsNormalizer to [-1, 1].

    c.train = ml_collections.ConfigDict()  # optimization (training.TrainConfig).
    c.train.learning_rate = 2e-4  # Adam step size (paper: 2e-4).
    c.train.batch_size = 64  # windows per step (paper: 64).
    c.train.num_steps = 500_000  # total steps (a long GPU run; Diffuser trains 2M).
    c.train.ema_decay = 0.995  # EMA decay (Diffuser: 0.995).
    c.train.ema_start = 1000  # steps before the EMA starts tracking.
    c.train.action_weight = 1.0  # loss weight of a_0 (Diffuser Maze2D: 1).
    c.train.cond_dropout = 0.25  # returns-condition dropout (unused by goal planners).
    c.train.inv_loss_weight = 1.0  # inverse-dynamics loss weight (unused here).
    c.train.grad_clip_norm = 0.0  # global-norm clipping; 0 = off.
    c.train.inv_pairs = 0  # inverse-dynamics pairs per step (0 = all B·(H−1)).
    c.train.steps_per_call = 1  # train steps per jitted call (lax.scan).
    c.train.seed = 0  # root seed of init, batches and noise.
    c.train.log_every = 1000  # steps between progress logs (loss, steps/s, ETA).
    c.train.save_every = 20_000  # steps between checkpoints.
    c.train.keep_period = 0  # checkpoints at multiples of this step are kept (0: newest 3).

    c.replan = ml_collections.ConfigDict()  # shared by all methods (replan.ReplanConfig).
    c.replan.n_scratch = 256  # N_s: steps of a plan from scratch (paper Maze2D: 256).
    c.replan.n_future = 80  # N_f: steps of a future-context repair (paper Maze2D: 80).
    c.replan.n_past = 80  # N_p: steps of a past-context repair (RPDM).
    c.replan.kl_steps = (5, 10, 15)  # I: steps of the likelihood check (paper).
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
    c.replan.temperature = 0.1  # sampling noise scale (RDM release: 0.1).
    c.replan.renoise_scale = 1.0  # forward-noise scale when re-noising a plan.
    c.replan.guidance_w = None  # classifier-free guidance weight (returns planners only).
    c.replan.target_return = 0.9  # returns condition (returns planners only).

    c.methods = ml_collections.ConfigDict()  # per-method overrides of c.replan.
    c.methods.rdm = ml_collections.ConfigDict()  # RDM: calibrated thresholds, no overrides.
    c.methods.dd = ml_collections.ConfigDict()  # DD: fixed-interval replanning.
    c.methods.dd.scratch_interval = 64  # DD: plan from scratch every 64 steps (H / 2).
    c.methods.dd.future_interval = 16  # DD: future-context repair every 16 steps.
    c.methods.diffuser = ml_collections.ConfigDict()  # Diffuser: replanning from scratch only.
    c.methods.diffuser.scratch_interval = 0  # Diffuser: open loop (replan when exhausted).
    c.methods.sdm = ml_collections.ConfigDict()  # SDM: c.replan.distance_threshold.
    c.methods.rpdm = ml_collections.ConfigDict()  # RPDM: calibrated thresholds.

    c.eval = ml_collections.ConfigDict()  # evaluation (evaluate.py) and calibration.
    c.eval.env_name = ""  # env to evaluate on ("" = the checkpoint's env).
    c.eval.methods = ("rdm", "dd", "diffuser")  # methods to compare.
    c.eval.seeds = (100, 101, 102, 103, 104)  # evaluation seeds (disjoint from calibration).
    c.eval.episodes_per_seed = 4  # episodes per seed; keys fold_in(PRNGKey(seed), episode).
    c.eval.episode_length = 0  # T; 0 = the env's D4RL length (U-Maze 300).
    c.eval.epsilon = 0.0  # random-action probability (0: D4RL's deterministic Maze2D).
    c.eval.mode = "map"  # "map": one episode at a time, only taken branches run; or "vmap".
    c.eval.batch_size = 0  # episodes per compiled call (0 = all); progress logs per call.
    c.eval.log_plans = True  # keep plans for the maze plot.
    c.eval.plan_episodes = 2  # episodes whose plans are kept.
    c.eval.controller = "auto"  # planner controller ("auto": PD tracker for Maze2D).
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
    c.sweep.episodes_per_seed = 2  # episodes per seed and setting.
    # RDM points as (future, scratch) quantile pairs of the fresh-plan KL.
    c.sweep.rdm_quantiles = ((0.5, 0.9), (0.8, 0.95), (0.9, 0.99), (0.97, 0.999))
    c.sweep.rdm_n_future = ()  # N_f of every RDM point (() = c.replan.n_future).
    c.sweep.rdm_periodic_scratch = ()  # periodic scratch of every RDM point (ablation).
    c.sweep.rpdm_quantiles = ()  # RPDM points, as rdm_quantiles.
    c.sweep.dd_intervals = ((32, 8), (64, 16), (128, 32))  # DD (scratch, future) intervals.
    c.sweep.diffuser_intervals = (0, 32, 64)  # Diffuser scratch intervals (0 = open loop).
    c.sweep.sdm_thresholds = ()  # SDM distance thresholds.
    c.sweep.log_plans = False  # plans are not kept in sweeps (memory).
    return c
