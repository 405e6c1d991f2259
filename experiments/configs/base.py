"""The fields every experiment config has, each documented once; the domains override values.

`maze2d.py`, `locomotion.py` and `manipulation.py` start from `get_config()` here and set
what their domain changes (the paper's values are noted beside each override). The values
here are Diffuser's defaults where a domain-neutral one exists; `env_name` and `dataset`
must be set.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    """Every field of an experiment config, with Diffuser's defaults."""
    c = ml_collections.ConfigDict()
    c.env_name = ""  # env the planner is trained for (rdm_jax.envs.ENV_NAMES); set per domain.
    c.dataset = ""  # D4RL-layout HDF5 file (experiments/make_dataset.py writes one); required.
    c.env_kwargs = ml_collections.ConfigDict()  # extra envs.make arguments (per env).

    c.model = ml_collections.ConfigDict()  # planner networks and diffusion (model.ModelConfig).
    c.model.horizon = 64  # H (paper: 64 locomotion, 128 U-Maze, 256 Medium / Large).
    c.model.n_diffusion_steps = 256  # N (paper: 256 Maze2D, 200 locomotion).
    c.model.predict_epsilon = False  # Diffuser Maze2D predicts τ⁰ (False), DD predicts ε.
    c.model.clip_denoised = True  # clip predicted τ⁰ to [-1, 1] in normalized space.
    c.model.include_actions = False  # True: plan (action, state) pairs, as Diffuser does.
    c.model.dim = 32  # U-Net base channels (Diffuser: 32).
    c.model.dim_mults = (1, 4, 8)  # U-Net channel multipliers (Diffuser Maze2D: (1, 4, 8)).
    c.model.condition = "none"  # "none" | "returns" (guidance) | "goal" (inpainted last state).
    c.model.use_inverse_dynamics = True  # MLP (s_t, s_t+1) -> a_t executes a state plan.
    c.model.inv_hidden_dim = 256  # inverse-dynamics hidden width (DD: 256).
    c.model.architecture = "unet"  # denoiser: "unet" (temporal U-Net) or "mlp" (TrajectoryMLP).
    c.model.mlp_width = 512  # MLP denoiser: hidden width (architecture "mlp" only).
    c.model.mlp_depth = 3  # MLP denoiser: residual blocks (architecture "mlp" only).

    c.data = ml_collections.ConfigDict()  # training windows (data.SequenceConfig).
    c.data.max_path_length = 1000  # longest episode kept (D4RL locomotion: 1000).
    c.data.use_padding = True  # windows may run into edge padding after an episode.
    c.data.discount = 0.99  # returns-to-go discount (returns planners).
    c.data.returns_scale = 1.0  # returns-to-go divisor (returns planners).
    c.data.termination_penalty = 0.0  # reward added at true terminations.
    c.data.normalizer = "limits"  # "limits" (Diffuser: data range to [-1, 1]) | "gaussian" | "cdf".
    c.data.rest_dims = ()  # obs channels zeroed on padded steps (velocities; () = edge padding).
    # Where episodes end: "timeouts" (the file's) or "eval_goal" (Maze2D, Diffuser's
    # maze2d_set_terminals: where the mass leaves the evaluation goal).
    c.data.segmentation = "timeouts"

    c.train = ml_collections.ConfigDict()  # optimization (training.TrainConfig).
    c.train.learning_rate = 2e-4  # Adam step size (paper: 2e-4).
    c.train.batch_size = 64  # windows per step (paper: 64).
    c.train.num_steps = 500_000  # total steps (a long GPU run; Diffuser trains 2M).
    c.train.ema_decay = 0.995  # EMA decay (Diffuser: 0.995).
    c.train.ema_start = 1000  # steps before the EMA starts tracking.
    c.train.action_weight = 1.0  # loss weight of a_0 (only with include_actions).
    c.train.cond_dropout = 0.25  # returns-condition dropout for guidance (DD: 0.25).
    c.train.inv_loss_weight = 1.0  # inverse-dynamics loss weight.
    c.train.grad_clip_norm = 0.0  # global-norm clipping; 0 = off.
    c.train.inv_pairs = 0  # inverse-dynamics pairs per step (0 = all B·(H−1)).
    c.train.steps_per_call = 1  # train steps per jitted call (lax.scan).
    c.train.seed = 0  # root seed of init, batches and noise.
    c.train.log_every = 1000  # steps between progress logs (loss, steps/s, ETA).
    c.train.save_every = 20_000  # steps between checkpoints.
    c.train.keep_period = 0  # checkpoints at multiples of this step are kept (0: newest 3).

    c.replan = ml_collections.ConfigDict()  # shared by all methods (replan.ReplanConfig).
    c.replan.n_scratch = 256  # N_s: steps of a plan from scratch (= N).
    c.replan.n_future = 80  # N_f: steps of a future-context repair (paper Maze2D: 80).
    c.replan.n_past = 80  # N_p: steps of a past-context repair (RPDM).
    c.replan.kl_steps = (5, 10, 15)  # I: steps of the likelihood check (paper).
    c.replan.future_threshold = 0.5  # RDM future threshold (nats); replaced by calibration.
    c.replan.scratch_threshold = 0.7  # RDM scratch threshold (nats); replaced by calibration.
    # DD / Diffuser: scratch every k steps (0: when exhausted); RDM / RPDM: a forced scratch
    # k steps after the last one (the release's `interval`; 0: off).
    c.replan.scratch_interval = 0
    c.replan.future_interval = 0  # DD: future-context repair every k steps (0: never).
    c.replan.distance_threshold = 0.1  # SDM: normalized state error that triggers a repair.
    # Scratch once H-1 steps since the last scratch plan (None: on for rdm/rpdm only).
    c.replan.periodic_scratch = ml_collections.config_dict.placeholder(bool)
    # RDM / RPDM: a repair due within this many steps of the last plan update replans from
    # scratch instead (0: off, the paper's rule).
    c.replan.escalate_within = 0
    # RDM / RPDM / SDM: a repair needs at least this many env steps since the last plan
    # update, else the plan is kept (0: off; RDM release --small_interval k = k - 1 here).
    c.replan.repair_gap = 0
    # Repair depth: "paper" (noise to N_f, denoise N_f) or "release" (noise to N_f // 3, then
    # N_f denoising steps from N_f, as the RDM release's p_sample_loop; also N_p for RPDM).
    c.replan.repair_depth = "paper"
    # True: the likelihood check uses the guided model (2 passes a level); False: the
    # conditional pass alone (1 pass; the RDM release's calc_vlb).
    c.replan.kl_guidance = True
    c.replan.kl_context = "observed_prefix"  # KL scores: "observed_prefix" or "remaining".
    c.replan.past_shift = False  # RPDM: False = paper (executed states fixed in place).
    c.replan.past_context = 8  # RPDM with past_shift: executed states kept (window).
    c.replan.temperature = 0.1  # every reverse step's noise scale (RDM release: 0.1).
    # Scratch plans' initial noise scale (None: = temperature; Diffuser and RDM release: 1.0).
    c.replan.initial_temperature = ml_collections.config_dict.placeholder(float)
    # An exhausted plan: True = plan again from scratch; False = Diffuser's open loop (hold
    # the last waypoint at zero velocity).
    c.replan.replan_when_exhausted = True
    # Goal-conditioned (maze) plan updates: "end" = the goal at H-1 (Diffuser's condition);
    # "kept" = where the current plan reaches it, so an update keeps the arrival time.
    c.replan.goal_timing = "end"
    c.replan.min_goal_steps = 16  # "kept": the goal at least this many steps ahead.
    # "kept": a plan from scratch for a late plan puts the goal back at H−1 when the
    # observation is farther than this from the goal (raw units); 0 = off.
    c.replan.late_goal_radius = 0.0
    # With late_goal_radius: a late plan's goal this many steps ahead; 0 = H−1.
    c.replan.late_goal_steps = 0
    c.replan.renoise_scale = 1.0  # forward-noise scale when re-noising a plan.
    # Reverse steps: "ddpm" (ancestral, every step), "ddim" (strided DDIM, Song et al.) or
    # "dpmpp_2m" (strided DPM-Solver++(2M), Lu et al.; deterministic).
    c.replan.sampler = "ddpm"
    c.replan.sample_steps = 0  # ddim / dpmpp_2m: steps S of a scratch plan (0: n_scratch).
    # ddim / dpmpp_2m: steps of a repair over N_f (N_p); 0: the scratch stride,
    # ceil(N_f * S / N_s).
    c.replan.repair_steps = 0
    c.replan.eta = 0.0  # ddim: eta in [0, 1] (0: deterministic, 1: respaced ancestral).
    # ddim / dpmpp_2m: "trailing" (even indices from the top) or "logsnr" (even log-SNR
    # from the top index to index 0, DPM-Solver's spacing).
    c.replan.step_spacing = "trailing"
    c.replan.guidance_w = None  # classifier-free guidance weight (returns planners only).
    c.replan.target_return = 0.9  # returns condition (returns planners only).

    c.methods = ml_collections.ConfigDict()  # per-method overrides of c.replan.
    c.methods.rdm = ml_collections.ConfigDict()  # RDM: calibrated thresholds, no overrides.
    c.methods.dd = ml_collections.ConfigDict()  # DD: fixed-interval replanning.
    c.methods.dd.scratch_interval = 64  # DD: plan from scratch every k steps (H / 2).
    c.methods.dd.future_interval = 16  # DD: future-context repair every k steps.
    c.methods.diffuser = ml_collections.ConfigDict()  # Diffuser: replanning from scratch only.
    c.methods.diffuser.scratch_interval = 0  # Diffuser: open loop (replan when exhausted).
    c.methods.sdm = ml_collections.ConfigDict()  # SDM: c.replan.distance_threshold.
    c.methods.rpdm = ml_collections.ConfigDict()  # RPDM: calibrated thresholds.

    c.eval = ml_collections.ConfigDict()  # evaluation (evaluate.py) and calibration.
    c.eval.env_name = ""  # env to evaluate on ("" = the checkpoint's env).
    c.eval.methods = ("rdm", "dd", "diffuser")  # methods to compare.
    c.eval.seeds = (100, 101, 102, 103, 104)  # evaluation seeds (disjoint from calibration).
    c.eval.episodes_per_seed = 4  # episodes per seed; keys fold_in(PRNGKey(seed), episode).
    c.eval.first_episode = 0  # first episode index per seed (a table in pieces: 0, 2, 4, ...).
    c.eval.episode_length = 0  # T; 0 = the env's length (Maze2D 300/600/800, else 1000).
    c.eval.epsilon = 0.0  # random-action probability (paper locomotion: 0.03).
    c.eval.disturbance = "none"  # manipulation only: "none" | "grasp" | "nudge" | "both".
    c.eval.push_prob = 0.0  # mazes / MJX locomotion: per-step probability of a random push.
    c.eval.push_scale = 0.0  # std of a push, added to qvel (m/s); > 0 iff push_prob > 0.
    c.eval.mode = "map"  # "map": one episode at a time, only taken branches run; "vmap";
    # or "scheduler": episodes in slots of one batched network call per tick (scheduler.py).
    c.eval.slots = 0  # scheduler: episodes in flight (0 = every episode of a call).
    c.eval.env_slots = 0  # scheduler: envs stepped per tick (0 = all slots; CPU: 8).
    c.eval.min_rows = 0  # scheduler: narrowest network call (0 = always full; CPU: 8).
    c.eval.batch_size = 0  # episodes per compiled call (0 = all); progress logs per call.
    # Operand precision of the denoiser's matmuls at evaluation (U-Net convolutions, MLP
    # layers): "" = the checkpoint's (float32 for every shipped one), or "float32" /
    # "bfloat16" (model.ModelConfig.matmul_dtype).
    c.eval.matmul_dtype = ""
    c.eval.log_plans = False  # keep plans of the first plan_episodes episodes (memory).
    c.eval.plan_episodes = 2  # episodes whose plans are kept.
    # How plans become actions: "" = the model's own (planned actions with include_actions,
    # else inverse dynamics); "pd" = the Maze2D PD tracker; or "actions" / "inverse_dynamics".
    c.eval.controller = ""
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
    c.sweep.rdm_escalate_within = ()  # escalate_within of every RDM point (() = the config's).
    c.sweep.rdm_repair_gap = ()  # repair_gap of every RDM point (() = the config's).
    c.sweep.rdm_scratch_interval = ()  # forced-scratch interval of every RDM point (() = config's).
    c.sweep.rpdm_quantiles = ()  # RPDM points, as rdm_quantiles.
    c.sweep.dd_intervals = ((32, 8), (64, 16), (128, 32))  # DD (scratch, future) intervals.
    c.sweep.diffuser_intervals = (0, 32, 64)  # Diffuser scratch intervals (0 = open loop).
    c.sweep.sdm_thresholds = ()  # SDM distance thresholds.
    c.sweep.log_plans = False  # plans are not kept in sweeps (memory).
    return c
