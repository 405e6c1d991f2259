"""The CPU demo (`python -m experiments.demo`): a small Maze2D U-Maze planner, end to end.

Starts from `maze2d.py` (every field documented there) and shrinks the model, data and
training so that data → train → evaluate → plot fits in minutes on a 2-core CPU. The planner
is small and briefly trained: expect far lower scores than the paper's.
"""

import ml_collections

from experiments.configs import maze2d


def get_config() -> ml_collections.ConfigDict:
    """maze2d.py shrunk for a CPU demo."""
    c = maze2d.get_config()
    c.model.horizon = 128  # H: 128, the paper's U-Maze horizon (the median data path is 75 steps).
    c.model.n_diffusion_steps = 32  # N: 32 (paper: 256).
    c.model.dim = 8  # U-Net base channels (paper: 32); 64k parameters.
    c.model.dim_mults = (1, 2, 4)  # three U-Net levels.

    c.train.batch_size = 32  # windows per step (paper: 64).
    c.train.num_steps = 4000  # total steps (a few minutes on 2 CPU cores).
    c.train.learning_rate = 2e-3  # larger steps for a short run.
    c.train.ema_start = 500  # EMA starts after 500 steps.
    c.train.ema_decay = 0.99  # EMA decay.
    c.train.log_every = 250  # progress every 250 steps.
    c.train.save_every = 1000  # checkpoint every 1000 steps (the demo resumes from them).

    c.replan.n_scratch = 32  # N_s = N.
    c.replan.n_future = 8  # N_f = N / 4 (paper: 80 of 256).
    c.replan.n_past = 8  # N_p.
    c.replan.kl_steps = (2, 4, 6)  # I, scaled down with N (step 1 is degenerate).
    c.methods.dd.scratch_interval = 64  # DD: scratch every 64 steps (H / 2).
    c.methods.dd.future_interval = 16  # DD: future-context repair every 16 steps.

    c.eval.methods = ("rdm", "diffuser", "dd")  # RDM vs open-loop Diffuser vs fixed intervals.
    c.eval.seeds = (100, 101, 102, 103)  # four evaluation seeds.
    c.eval.episodes_per_seed = 1  # one 300-step episode per seed.
    c.eval.plan_episodes = 1  # plans of the first episode for the maze plot.
    c.eval.calibration_states = 32  # M = 32 calibration plans (calibration_source "fresh").
    c.eval.calibration_episodes = 2  # episodes of an in-use calibration (if chosen).

    c.demo = ml_collections.ConfigDict()  # demo-only settings.
    c.demo.checkpoint_name = "maze2d-umaze"  # shipped checkpoint rdm_jax/checkpoints/<name>/.
    c.demo.dataset_steps = 100_000  # transitions generated when no checkpoint is shipped.
    c.demo.dataset_seed = 0  # seed of the generated dataset.
    # Replanning for the shipped checkpoint (paper Maze2D settings for its N = 256 model);
    # the small settings above are for the planner the demo trains itself (N = 32).
    c.demo.shipped_replan = ml_collections.ConfigDict()
    c.demo.shipped_replan.n_scratch = 256  # N_s = the shipped model's N.
    c.demo.shipped_replan.n_future = 80  # N_f (paper Maze2D).
    c.demo.shipped_replan.n_past = 80  # N_p.
    c.demo.shipped_replan.kl_steps = (5, 10, 15)  # I (paper).
    return c
