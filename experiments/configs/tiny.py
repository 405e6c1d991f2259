"""A really tiny Maze2D U-Maze pipeline for CI tests and smoke runs (seconds of CPU).

Starts from `maze2d.py` (every field documented there) and shrinks it: the planner is far
too small and too briefly trained to solve the maze; the point is that every stage runs.
"""

import ml_collections

from experiments.configs import maze2d


def get_config() -> ml_collections.ConfigDict:
    """maze2d.py with tiny shapes and counts."""
    c = maze2d.get_config()
    c.model.horizon = 8  # H: 8 steps.
    c.model.n_diffusion_steps = 8  # N: 8 steps.
    c.model.dim = 8  # U-Net base channels.
    c.model.dim_mults = (1, 2)  # two U-Net levels (H must divide by 2).
    c.data.max_path_length = 300  # longest episode kept.

    c.train.batch_size = 16  # windows per step.
    c.train.num_steps = 60  # total steps.
    c.train.learning_rate = 1e-3  # larger steps for a short run.
    c.train.ema_start = 10  # EMA starts early.
    c.train.ema_decay = 0.9  # short EMA memory.
    c.train.log_every = 20  # log three times.
    c.train.save_every = 30  # one intermediate checkpoint and the final one.

    c.replan.n_scratch = 8  # N_s = N.
    c.replan.n_future = 3  # N_f.
    c.replan.n_past = 3  # N_p.
    c.replan.kl_steps = (2, 3, 4)  # I (step 1 is degenerate: β̃_1 = 0).
    c.replan.past_context = 2  # RPDM: must stay below H - 1.
    c.methods.dd.scratch_interval = 6  # DD: scratch every 6 steps.
    c.methods.dd.future_interval = 2  # DD: future-context repair every 2 steps.

    c.eval.methods = ("rdm", "diffuser")  # two methods keep the test short.
    c.eval.seeds = (100, 101)  # two seeds: the SE over seeds is defined.
    c.eval.episodes_per_seed = 1  # one episode per seed.
    c.eval.episode_length = 20  # T: 20 steps (not D4RL's 300; scores are not comparable).
    c.eval.plan_episodes = 1  # plans of the first episode.
    c.eval.calibration_states = 8  # M = 8 calibration plans.

    c.sweep.seeds = (200, 201)  # two tuning seeds (disjoint from c.eval.seeds).
    c.sweep.episodes_per_seed = 1  # one episode per seed and setting.
    c.sweep.rdm_quantiles = ((0.5, 0.9), (0.9, 0.99))  # two RDM points.
    c.sweep.dd_intervals = ((6, 2),)  # one DD point.
    c.sweep.diffuser_intervals = ()  # no Diffuser points.

    c.demo = ml_collections.ConfigDict()  # `python -m experiments.demo --config=<this file>`.
    c.demo.checkpoint_name = "none"  # no shipped checkpoint of this name: always trains.
    c.demo.dataset_steps = 2000  # transitions generated for the demo.
    c.demo.dataset_seed = 0  # seed of the generated dataset.
    return c
