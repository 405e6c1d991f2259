"""Maze2D U-Maze with a Diffuser-style planner and RDM replanning (paper settings).

Paper values are from DESIGN.md §3 (RDM, NeurIPS 2023) and Diffuser's Maze2D setup: horizon
128 (U-Maze; 256 for Medium/Large), N = N_s = 256, N_f = 80, I = {5, 10, 15}, Adam 2e-4,
batch 64. Diffuser's Maze2D model predicts τ⁰, plans actions and states, is conditioned by
inpainting the goal at the last position, and is executed by a PD tracker.

  python -m experiments.train --config=experiments/configs/maze2d.py \
      --config.dataset=data/maze2d-umaze.hdf5 --workdir=workdir/maze2d-umaze
  # Medium: --config.env_name=maze2d-medium --config.model.horizon=256

Every field is documented in `base.py`; this file sets what Maze2D changes.
"""

import ml_collections

from experiments.configs import base


def get_config() -> ml_collections.ConfigDict:
    """The Maze2D U-Maze experiment."""
    c = base.get_config()
    c.env_name = "maze2d-umaze"  # Maze2D U-Maze (Medium / Large: maze2d-medium / -large).
    c.model.horizon = 128  # H (paper: 128 U-Maze, 256 Medium / Large).
    c.model.include_actions = True  # plan (action, state) pairs, as Diffuser does.
    c.model.condition = "goal"  # goal inpainted at the last plan position.
    c.model.use_inverse_dynamics = False  # the PD tracker executes the plan.
    c.data.max_path_length = 40000  # longest episode kept (Diffuser Maze2D: 40000).
    # Padded steps at rest: qvel (obs channels 2, 3) zeroed, not the goal-arrival speed
    # repeated (docs/design.md, "Data"; the shipped maze planners are trained with it).
    c.data.rest_dims = (2, 3)
    c.eval.log_plans = True  # keep plans for the maze plot.
    c.eval.controller = "pd"  # Diffuser's PD tracker of the next planned waypoint.
    return c
