"""Test plans' conditions shared by the sampler benchmarks (`precision_check.py`,
`sampler_accuracy.py`): no flags, so both can import it."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rdm_jax import schedule as schedule_lib


def plan_conditions(mc, b: int, k_start: jax.Array, k_goal: jax.Array):
    """(inpaint, cond, guidance w) of b test plans of a planner with ModelConfig `mc`.

    Start states (and goals for a goal-conditioned planner, at H − 1) uniform in
    [−0.5, 0.5] of normalized space; a returns planner at 0.9 with w = 1.2, else None.
    """
    h = mc.horizon
    known = {0: jax.random.uniform(k_start, (b, mc.obs_dim), minval=-0.5, maxval=0.5)}
    if mc.condition == "goal":
        known[h - 1] = jax.random.uniform(k_goal, (b, mc.obs_dim), minval=-0.5, maxval=0.5)
    inpaint = schedule_lib.inpaint_states(b, h, mc.transition_dim, known, mc.obs_offset)
    cond = jnp.full((b, 1), 0.9) if mc.condition == "returns" else None
    return inpaint, cond, 1.2 if cond is not None else None
