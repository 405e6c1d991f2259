"""Maze2D by the reference protocol: D4RL's data, Diffuser's windows, true open loop.

  python -m experiments.train --config=experiments/configs/maze2d_reference.py:umaze \
      --config.dataset=data/maze2d-umaze.hdf5 --workdir=workdir/maze2d-umaze-reference
  python -m experiments.evaluate --config=experiments/configs/maze2d_reference.py:medium \
      --checkpoint=rdm_jax/checkpoints/maze2d-medium-reference --workdir=results/maze2d-medium

The argument after the colon picks the layout: umaze | medium | large. Each setting below
is the reference's, with its source:

- data: `make_dataset.py --dataset=maze2d-<maze>` (default waypoint rule "d4rl": D4RL's
  `pointmaze/waypoint_controller.py` moves to the next waypoint only within 0.1 of it;
  D4RL's sizes 1M / 2M / 4M steps);
- windows: Diffuser's `maze2d_set_terminals` (`datasets/preprocessing.py`): episodes end
  where the mass leaves the *evaluation* goal, and `use_padding=False`
  (`config/maze2d.py`): every window lies inside a long path;
- planner: Diffuser's Maze2D model (`config/maze2d.py`): H 128 / 256 / 384, N 256,
  τ⁰-prediction, actions + states, dim 32, mults (1, 4, 8), batch 32, lr 2e-4; the goal
  inpainted at H−1 as (goal_xy, 0, 0) (`scripts/plan_maze2d.py`);
- open loop ("diffuser"): plan once, past the plan's end hold its last waypoint with zero
  velocity (`replan_when_exhausted=False`); temperature 1.0 for the initial noise and
  every step (Diffuser's `p_sample_loop`);
- rdm and the other replanning methods: RDM's release (`evaluate.py`): standard-normal
  initial noise and every step's noise × 0.1 (`initial_temperature=1.0`,
  `temperature=0.1`); a plan that runs out is replanned from scratch.

The rdm_jax v1 maze protocol (cell-switch data, data-goal segments padded at rest,
replanning on exhaustion, temperature 0.1 everywhere) is `maze2d.py`.
"""

import ml_collections

from experiments.configs import maze2d

_HORIZONS = {"umaze": 128, "medium": 256, "large": 384}  # Diffuser's config/maze2d.py


def get_config(maze: str = "umaze") -> ml_collections.ConfigDict:
    """The reference-protocol Maze2D experiment on layout `maze`."""
    if maze not in _HORIZONS:
        raise ValueError(f"Unknown maze {maze!r}; expected one of {sorted(_HORIZONS)}.")
    c = maze2d.get_config()
    h = _HORIZONS[maze]
    c.env_name = f"maze2d-{maze}"  # D4RL's maze2d-<maze>-v1 (the fixed evaluation goal).
    c.model.horizon = h  # H: Diffuser's 128 / 256 / 384.
    c.model.dim = 32  # Diffuser's width.
    c.model.dim_mults = (1, 4, 8)  # Diffuser's Maze2D multipliers.
    c.train.batch_size = 32  # Diffuser's config/maze2d.py batch size.
    c.data.segmentation = "eval_goal"  # Diffuser's maze2d_set_terminals.
    c.data.use_padding = False  # Diffuser's Maze2D windows: fully inside a path.
    c.data.rest_dims = ()  # no padding, so nothing to put at rest.
    c.replan.temperature = 0.1  # RDM's release: every step's noise × 0.1.
    c.replan.initial_temperature = 1.0  # RDM's release: standard-normal τ^N.
    c.methods.diffuser.temperature = 1.0  # Diffuser samples at temperature 1.
    c.methods.diffuser.initial_temperature = 1.0  # Diffuser: τ^N ~ N(0, I).
    c.methods.diffuser.replan_when_exhausted = False  # plan once, hold the last waypoint.
    c.methods.dd.scratch_interval = h // 2  # DD: scratch every H/2 (U-Maze 64).
    c.methods.dd.future_interval = h // 8  # DD: repair every H/8 (U-Maze 16).
    c.sweep.dd_intervals = ((h // 4, h // 16), (h // 2, h // 8))  # DD budget points.
    c.sweep.diffuser_intervals = (0, h // 4)  # open loop and Diffuser every H/4.
    return c
