"""The Maze2D reference protocol's options: D4RL's waypoint rule, Diffuser's segmentation and
windows, true open loop, and the two sampling temperatures (experiments/configs/
maze2d_reference.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toys import P, make

from experiments import from_config
from experiments.configs import maze2d_reference
from rdm_jax import denoiser as denoiser_lib
from rdm_jax import model as model_lib
from rdm_jax import phases
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import schedule as schedule_lib
from rdm_jax.data import (
    LimitsNormalizer,
    SequenceConfig,
    TransitionData,
    maze_controller,
    maze_data,
    maze_segments,
)
from rdm_jax.data.sequence import make_sequence_dataset
from rdm_jax.envs import maze2d

# --- Diffuser's segmentation at the evaluation goal ------------------------------------------


def _maze_data(xy: np.ndarray) -> TransitionData:
    n = len(xy)
    obs = np.concatenate([xy, np.zeros_like(xy)], axis=1).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[::3] = True  # data-goal switches every 3 steps: ignored by the segmentation
    return TransitionData(
        obs, np.zeros((n, 2), np.float32), np.zeros(n), np.zeros(n, bool), timeouts
    )


def test_segment_at_eval_goal_ends_paths_where_the_mass_leaves_the_goal():
    # U-Maze's evaluation goal is cell (1, 1) at (1, 1). Positions by step: away (0-2),
    # at the goal (3-4), away (5-9), at the goal (10), away (11-13): Diffuser's
    # maze2d_set_terminals ends a path at 4 and at 10; the run's last step ends the third.
    away, at = [3.0, 1.0], [1.1, 1.0]
    xy = np.array([away] * 3 + [at] * 2 + [away] * 5 + [at] + [away] * 3, np.float32)
    data = maze_segments.segment_at_eval_goal(_maze_data(xy), "maze2d-umaze")
    np.testing.assert_array_equal(np.flatnonzero(data.timeouts), [4, 10, 13])
    assert not data.terminals.any() and data.metadata["segmentation"] == "eval_goal"
    # Without padding every window of H = 4 lies inside a path: paths of 5, 6 and 3 steps
    # give 2 + 3 + 0 windows, starting at the paths' first steps 0, 5.
    seq = SequenceConfig(
        horizon=4,
        max_path_length=100,
        use_padding=False,
        segmentation="eval_goal",
        goal_conditioned=True,
    )
    windows = make_sequence_dataset(data, seq)
    assert windows.num_windows == 5
    np.testing.assert_array_equal(
        np.asarray(windows.indices), [[0, 0], [0, 1], [1, 0], [1, 1], [1, 2]]
    )


def test_segmentation_names_are_checked():
    with pytest.raises(ValueError, match="Unknown segmentation 'goal'"):
        SequenceConfig(horizon=4, max_path_length=10, segmentation="goal")


# --- D4RL's waypoint rule ---------------------------------------------------------------------

_UMAZE = maze2d.make_maze("maze2d-umaze").params
_GOAL_CELL = jnp.array([1, 1], jnp.int32)
_JITTER = jnp.array([[0.05, 0.15], [0.1, 0.02]], jnp.float32)


def _wp_step(xy, wp_cell, wp_xy, new_goal):
    return maze_controller.d4rl_waypoint_step(
        _UMAZE,
        jnp.asarray(xy, jnp.float32),
        _GOAL_CELL,
        jnp.asarray(wp_cell, jnp.int32),
        jnp.asarray(wp_xy, jnp.float32),
        jnp.asarray(new_goal),
        _JITTER,
    )


def test_d4rl_rule_moves_on_only_within_solve_thresh_of_the_waypoint():
    # From (3, 1) the shortest path to (1, 1) is (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1).
    first = _wp_step([3.0, 1.0], [0, 0], [0.0, 0.0], True)
    np.testing.assert_array_equal(first.wp_cell, [3, 2])
    np.testing.assert_allclose(first.wp_xy, [3.0 - 0.05, 2.0 - 0.15])  # nominal minus jitter
    np.testing.assert_allclose(first.aim, first.wp_xy)
    wp = np.asarray(first.wp_xy)
    # Inside cell (3, 2) but 0.15 from its waypoint: the cell rule would aim at (3, 3) now;
    # D4RL's keeps the waypoint.
    stay = _wp_step(wp + np.array([0.0, 0.15]), [3, 2], wp, False)
    np.testing.assert_array_equal(stay.wp_cell, [3, 2])
    np.testing.assert_allclose(stay.aim, wp)
    # Within 0.1: this step still aims at it, the next waypoint (3, 3) takes over after.
    move = _wp_step(wp + np.array([0.0, 0.09]), [3, 2], wp, False)
    np.testing.assert_allclose(move.aim, wp)
    np.testing.assert_array_equal(move.wp_cell, [3, 3])
    np.testing.assert_allclose(move.wp_xy, [3.0 - 0.1, 3.0 - 0.02])
    # The goal cell's waypoint has no jitter; within 0.1 of the target the task is solved.
    last = _wp_step([1.0, 2.0 - 0.05], [1, 2], [0.95, 1.95], False)
    np.testing.assert_array_equal(last.wp_cell, [1, 1])
    np.testing.assert_allclose(last.wp_xy, [1.0, 1.0])
    solved = _wp_step([1.05, 1.0], [1, 1], [1.0, 1.0], False)
    assert bool(solved.solved)
    np.testing.assert_allclose(solved.aim, [1.0, 1.0])


def test_d4rl_start_cell_is_the_rounded_position_unless_that_is_a_wall():
    goal = _GOAL_CELL
    np.testing.assert_array_equal(
        maze_controller.d4rl_start_cell(_UMAZE, jnp.array([2.6, 1.4]), goal), [3, 1]
    )
    # (2.45, 1.0) rounds to (2, 1), a wall (row 2 is "###O#"); the mass is in cell (3, 1)
    # by the wall geometry (walls sit 0.2 below the nominal grid).
    np.testing.assert_array_equal(
        maze_controller.d4rl_start_cell(_UMAZE, jnp.array([2.45, 1.0]), goal), [3, 1]
    )


def test_waypoint_rule_names_are_checked():
    assert maze_controller.MazeDataConfig().waypoint_rule == maze_controller.WaypointRule.D4RL
    assert maze_data.data_options("maze2d-umaze", {})["waypoint_rule"] == "d4rl"
    with pytest.raises(ValueError, match="Unknown waypoint_rule 'fast'"):
        maze_controller.MazeDataConfig(waypoint_rule="fast")


# --- True open loop and the two temperatures ---------------------------------------------------

H4 = 6
X4 = jnp.stack(
    [jnp.linspace(0.0, 0.5, H4), jnp.linspace(0.0, 0.25, H4), jnp.full(H4, 0.3), jnp.full(H4, 0.1)],
    axis=1,
)  # [H, 4] (x, y, vx, vy)


def _oracle4():
    """A 4-channel (x, y, vx, vy) oracle whose τ⁰ estimate is X4, for the PD tracker."""
    n = 5
    sched = schedule_lib.cosine_schedule(n)

    def apply(params, x, t, cond, cond_mask):
        del params, cond, cond_mask
        ac = sched.alphas_cumprod[t][:, None, None]
        return (x - jnp.sqrt(ac) * X4[None]) / jnp.sqrt(1 - ac)

    mc = model_lib.ModelConfig(
        env_name="point",
        obs_dim=4,
        act_dim=2,
        horizon=H4,
        n_diffusion_steps=n,
        dim=8,
        dim_mults=(1, 2),
        condition="none",
        use_inverse_dynamics=True,
    )
    return model_lib.DiffusionModel(
        mc, denoiser_lib.Diffusion(sched, apply, predict_epsilon=True), lambda p, s, s2: s2 - s
    )


def test_open_loop_keeps_the_plan_and_holds_the_last_waypoint_at_rest():
    norm = {"observations": LimitsNormalizer(mins=-jnp.ones(4), maxs=jnp.ones(4))}
    cfg = rp.ReplanConfig(
        method="diffuser",
        n_scratch=5,
        temperature=1.0,
        initial_temperature=1.0,
        replan_when_exhausted=False,
        guidance_w=None,
    )
    planner = planner_lib.make_planner(_oracle4(), norm, cfg, controller="pd")
    step = jax.jit(planner.step)
    state = planner.init(jax.random.PRNGKey(0))
    decisions, actions = [], []
    for t in range(H4 + 3):  # perfect tracking up to the plan's end, then 3 steps past it
        obs = X4[min(t, H4 - 1)] + (jnp.array([0.1, -0.1, 0.2, 0.0]) if t >= H4 - 1 else 0.0)
        action, state, info = step(P, state, obs)
        decisions.append(int(info.decision))
        actions.append(np.asarray(action))
        if t >= H4 - 1:  # held: a = (wp_xy − s_xy) + (0 − s_v) toward the plan's last state
            want = np.clip((X4[-1, :2] - obs[:2]) - obs[2:], -1, 1)
            np.testing.assert_allclose(action, want, atol=1e-5)
    assert decisions == [rp.Decision.SCRATCH] + [rp.Decision.KEEP] * (H4 + 2)
    np.testing.assert_allclose(state.plan, X4, atol=1e-5)  # observations did not overwrite it
    # Before the end the tracker follows the planned velocity of the next waypoint.
    np.testing.assert_allclose(
        actions[0], np.clip(X4[1, :2] - X4[0, :2] + X4[1, 2:] - X4[0, 2:], -1, 1), atol=1e-5
    )
    # The default (replan_when_exhausted=True) plans again at the same step.
    again = planner_lib.make_planner(
        _oracle4(), norm, dataclasses.replace(cfg, replan_when_exhausted=True), controller="pd"
    )
    st = again.init(jax.random.PRNGKey(0))
    for t in range(H4):
        _, st, info = again.step(P, st, X4[min(t, H4 - 1)])
    assert int(info.decision) == rp.Decision.SCRATCH


def test_initial_temperature_scales_the_scratch_start_and_only_it():
    base = make("rdm", temperature=0.5)
    hot = make("rdm", temperature=0.5, initial_temperature=2.0)
    assert base.spec.config.scratch_temperature == 0.5
    assert hot.spec.config.scratch_temperature == 2.0
    state = base.init(jax.random.PRNGKey(1))
    obs = jnp.array([0.2, -0.1])
    ob = phases.observe(base.spec, P, state, obs, None)
    x_base = phases.start(base.spec, rp.Decision.SCRATCH, state, ob).x  # [1, H, D], s at position 0
    x_hot = phases.start(hot.spec, rp.Decision.SCRATCH, state, ob).x
    np.testing.assert_allclose(x_hot[0, 1:], 4.0 * x_base[0, 1:], rtol=1e-6)  # same draw × 4
    np.testing.assert_allclose(x_hot[0, 0], x_base[0, 0])  # the inpainted current state
    # The step temperature is the reverse steps' (unchanged by initial_temperature).
    assert hot.spec.config.temperature == base.spec.config.temperature == 0.5
    with pytest.raises(ValueError, match="initial_temperature"):
        make("rdm", initial_temperature=-1.0)


def test_reference_config_sets_each_method_as_its_reference():
    c = maze2d_reference.get_config("medium")
    assert c.model.horizon == 256 and c.data.segmentation == "eval_goal"
    assert not c.data.use_padding and c.model.dim == 32
    diffuser = from_config.replan_config(c, "diffuser")
    assert (diffuser.temperature, diffuser.scratch_temperature) == (1.0, 1.0)
    assert not diffuser.replan_when_exhausted
    for method in ("rdm", "dd", "sdm", "rpdm"):
        r = from_config.replan_config(c, method)
        assert (r.temperature, r.scratch_temperature, r.replan_when_exhausted) == (0.1, 1.0, True)
    seq = from_config.sequence_config(c)
    assert seq.segmentation == "eval_goal" and not seq.use_padding
    with pytest.raises(ValueError, match="Unknown maze 'tiny'"):
        maze2d_reference.get_config("tiny")


def _goal_planner(timing: str, **kw):
    mc = dataclasses.replace(_oracle4().config, condition="goal")
    model = dataclasses.replace(_oracle4(), config=mc)
    norm = {"observations": LimitsNormalizer(mins=-jnp.ones(4), maxs=jnp.ones(4))}
    cfg = rp.ReplanConfig(
        method="diffuser",
        n_scratch=5,
        scratch_interval=2,
        temperature=0.0,
        guidance_w=None,
        goal_timing=timing,
        **({"min_goal_steps": 1} | kw),
    )
    return planner_lib.make_planner(model, norm, cfg, controller="pd")


def test_kept_goal_timing_keeps_the_arrival_time_across_plans_from_scratch():
    goal = jnp.array([0.6, 0.3, 0.0, 0.0])
    obs = X4[0]
    runs = {}
    for timing in ("end", "kept"):
        planner = _goal_planner(timing)
        state = planner.init(jax.random.PRNGKey(0))
        seen = []
        for _ in range(5):  # Diffuser every 2 steps: plans from scratch at t = 0, 2, 4
            _, state, info = planner.step(P, state, obs, goal)
            seen.append((int(info.decision), int(state.goal_index)))
        runs[timing] = (seen, state)
    # "end": every plan puts the goal at H−1 = 5. "kept": the first plan arrives at 5; the
    # plan made 2 steps later keeps that arrival (position 3), the next one position 1.
    assert [g for _, g in runs["end"][0]] == [5] * 5
    assert [g for _, g in runs["kept"][0]] == [5, 5, 3, 3, 1]
    assert [d for d, _ in runs["kept"][0]] == [rp.Decision.SCRATCH, 0, rp.Decision.SCRATCH, 0, 2]
    plan = runs["kept"][1].plan  # the last plan: the goal at positions >= 1, at rest
    np.testing.assert_allclose(plan[1:], np.tile(np.asarray(goal), (H4 - 1, 1)), atol=1e-6)
    with pytest.raises(ValueError, match="goal_timing='kept' scores the plan in place"):
        rp.ReplanConfig(goal_timing="kept", kl_context="remaining")
    with pytest.raises(ValueError, match="Unknown goal_timing 'late'"):
        rp.ReplanConfig(goal_timing="late")


def test_late_goal_radius_puts_a_late_plans_goal_back_at_the_end():
    goal = jnp.array([0.6, 0.3, 0.0, 0.0])
    obs = X4[0]
    far = float(jnp.linalg.norm(obs - goal))
    seen = {}
    for radius in (0.0, far / 2, far * 2):
        planner = _goal_planner("kept", min_goal_steps=2, late_goal_radius=radius)
        state = planner.init(jax.random.PRNGKey(0))
        gis = []
        for _ in range(5):  # plans from scratch at t = 0, 2, 4
            _, state, _ = planner.step(P, state, obs, goal)
            gis.append(int(state.goal_index))
        seen[radius] = gis
    # At t = 4 the kept arrival (position 1) is less than min_goal_steps = 2 ahead: off, the
    # goal is clipped to 2; with the observation outside the radius it goes back to H−1 = 5;
    # inside the radius (the plan has arrived) it stays clipped.
    assert seen[0.0] == [5, 5, 3, 3, 2]
    assert seen[far / 2] == [5, 5, 3, 3, 5]
    assert seen[far * 2] == [5, 5, 3, 3, 2]
    # late_goal_steps: the late plan's goal 3 steps ahead (position 3), not at H−1.
    planner = _goal_planner("kept", min_goal_steps=2, late_goal_radius=far / 2, late_goal_steps=3)
    state = planner.init(jax.random.PRNGKey(0))
    gis = []
    for _ in range(5):
        _, state, _ = planner.step(P, state, obs, goal)
        gis.append(int(state.goal_index))
    assert gis == [5, 5, 3, 3, 3]
    with pytest.raises(ValueError, match="late_goal_radius must be >= 0"):
        rp.ReplanConfig(late_goal_radius=-1.0)
    with pytest.raises(ValueError, match="late_goal_steps must be >= 0"):
        rp.ReplanConfig(late_goal_steps=-1)


def test_goal_distance_uses_the_tasks_goal_dims():
    from types import SimpleNamespace

    from rdm_jax import phases

    def spec(env):
        return SimpleNamespace(model=SimpleNamespace(config=SimpleNamespace(env_name=env)))

    obs = jnp.array([1.0, 2.0, 3.0, 0.0])
    goal = jnp.array([1.0, 1.0, 0.0, 0.0])
    # A maze judges arrival on the position alone (velocity 3 ignored); an unregistered env
    # on every dim.
    assert float(phases.goal_distance(spec("maze2d-medium"), obs, goal)) == pytest.approx(1.0)
    assert float(phases.goal_distance(spec("point"), obs, goal)) == pytest.approx(10**0.5)
    assert np.isnan(float(phases.goal_distance(spec("point"), obs, None)))
