"""Maze2D dataset generation: determinism, chunking, goal switches, MJX/native parity, files.

Every MJX run uses N_STEPS-sized requests with CHUNK steps per scan, so the module compiles
the generation scan once (all layouts share it: `MazeParams` is an argument).
"""

import mujoco
import numpy as np
import pytest

from rdm_jax.data import d4rl, generate, maze_data, maze_segments, transitions
from rdm_jax.envs import maze2d, mazes

pytestmark = pytest.mark.slow

CHUNK = 200
N_STEPS = 600


def _gen(name="maze2d-umaze", num_steps=N_STEPS, seed=0, **kw):
    return maze_data.generate_maze_dataset(name, num_steps, seed, chunk_size=CHUNK, **kw)


@pytest.fixture(scope="module")
def umaze():
    return _gen()


def _assert_same(
    a: transitions.TransitionData, b: transitions.TransitionData, n: int | None = None
):
    for key in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations"):
        np.testing.assert_array_equal(getattr(a, key)[:n], getattr(b, key)[:n], err_msg=key)
    np.testing.assert_array_equal(a.infos["goal"][:n], b.infos["goal"][:n])


def test_shapes_flags_and_metadata(umaze):
    assert umaze.observations.shape == (N_STEPS, 4) and umaze.actions.shape == (N_STEPS, 2)
    assert umaze.infos["goal"].shape == (N_STEPS, 2)
    assert not umaze.terminals.any() and umaze.timeouts[-1]
    assert np.all(np.abs(umaze.actions) <= 1.0)
    assert set(np.unique(umaze.rewards)) <= {0.0, 1.0}
    # next_observations[t] is the state the next record starts from (one continuous run).
    np.testing.assert_array_equal(umaze.next_observations[:-1], umaze.observations[1:])
    meta = umaze.metadata
    assert meta["env"] == "maze2d-umaze" and meta["physics"] == "mjx"
    assert meta["seed"] == 0 and meta["steps"] == N_STEPS and meta["max_segment_steps"] == 300
    assert meta["rdm_jax_version"] and "git_commit" in meta and "waypoint" in meta["policy"]


def test_same_seed_same_data_other_seed_differs(umaze):
    _assert_same(umaze, _gen())
    other = _gen(seed=1)
    assert not np.array_equal(umaze.observations, other.observations)


def test_chunking_does_not_change_the_data(umaze):
    """Noise and goals are keyed by the global step, so a shorter request is a prefix."""
    n = N_STEPS - CHUNK // 2
    short = _gen(num_steps=n)  # last chunk truncated
    assert short.timeouts[-1]  # the end of a run is always a timeout
    short.timeouts[-1] = umaze.timeouts[n - 1]
    _assert_same(short, umaze, n)


def test_goal_switches(umaze):
    """Several goals per run; segments end at the goal (< solve_thresh) or at the limit."""
    ends = np.flatnonzero(umaze.timeouts[:-1])
    assert len(ends) >= 4, len(ends)
    goal = umaze.infos["goal"]
    # One goal per segment, a new one after every switch (goals are continuous draws).
    bounds = transitions.episode_bounds(umaze.terminals, umaze.timeouts)
    for start, end in bounds:
        assert np.all(goal[start:end] == goal[start])
    assert np.all(np.any(goal[ends] != goal[ends + 1], axis=1))
    # The controller aims at the goal cell's nominal point, which is within 0.1 (the goal
    # noise, per axis) of the recorded goal; a segment ends when xy is within 0.1 of it.
    cell_point = mazes.cell_to_xy(mazes.xy_to_cell(goal[ends]))
    dist = np.linalg.norm(umaze.observations[ends, :2] - cell_point, axis=1)
    lengths = bounds[:-1, 1] - bounds[:-1, 0]
    assert np.all((dist < 0.1) | (lengths == 300))
    assert np.all(np.abs(goal - mazes.cell_to_xy(mazes.xy_to_cell(goal))) <= 0.1 + 1e-6)
    # Reward 1 exactly when the next position is within 0.5 of the goal.
    near = np.linalg.norm(umaze.next_observations[:, :2] - goal, axis=1) <= 0.5
    np.testing.assert_array_equal(umaze.rewards, near.astype(np.float32))


@pytest.mark.parametrize("name", ["maze2d-medium", "maze2d-large"])
def test_other_layouts_switch_goals_and_stay_in_open_cells(name):
    data = _gen(name)
    # D4RL's controller needs ~165 / ~245 steps a segment on Medium / Large.
    assert data.timeouts[:-1].sum() >= 1
    maze = mazes.get_maze(name)
    cells = mazes.xy_to_cell(data.observations[:, :2])
    assert not maze.walls[cells[:, 0], cells[:, 1]].any()


def test_native_backend_matches_mjx(umaze):
    """Same draws, same controller: the two backends agree until a contact in the margin
    zone (MJX's sphere-box collision ignores geom margin; native MuJoCo does not)."""
    native = _gen(physics="native")
    assert native.metadata["physics"].startswith("native-mujoco")
    np.testing.assert_allclose(native.observations[:100], umaze.observations[:100], atol=1e-4)
    np.testing.assert_array_equal(native.timeouts[:100], umaze.timeouts[:100])


def test_mjx_physics_one_step_parity_with_native_mujoco(umaze):
    """Each recorded transition replayed for one step in native MuJoCo (float64)."""
    env = maze2d.make_maze("maze2d-umaze")
    data = mujoco.MjData(env.mj_model)
    err = np.zeros(N_STEPS)
    for t in range(N_STEPS):
        obs = umaze.observations[t]
        data.qpos[:] = obs[:2]
        data.qvel[:] = np.clip(obs[2:], -maze2d.MAX_SPEED, maze2d.MAX_SPEED)
        data.ctrl[:] = umaze.actions[t]
        mujoco.mj_step(env.mj_model, data)
        err[t] = np.abs(np.r_[data.qpos, data.qvel] - umaze.next_observations[t]).max()
    # float32 vs float64: ~1e-7 per step; margin-zone contacts (<1% of steps) differ more.
    assert np.median(err) < 1e-5 and np.mean(err > 1e-4) < 0.01, (np.median(err), err.max())


def test_file_round_trip(umaze, tmp_path):
    path = tmp_path / "maze2d-umaze.hdf5"
    d4rl.write_d4rl(path, umaze)
    loaded = d4rl.load_d4rl(path, obs_dim=4, act_dim=2)
    _assert_same(loaded, umaze)
    assert loaded.metadata == umaze.metadata


def test_dispatch_and_errors():
    assert generate.DEFAULT_STEPS["maze2d-large"] == 4_000_000
    assert generate.default_physics("maze2d-umaze") == "mjx"
    with pytest.raises(ValueError, match="Unknown dataset 'maze2d-tiny'"):
        generate.generate_dataset("maze2d-tiny", 10)
    with pytest.raises(ValueError, match="Unknown maze physics 'gpu'"):
        maze_data.generate_maze_dataset("maze2d-umaze", 10, physics="gpu")
    with pytest.raises(ValueError, match="Multi2D trains on the maze2d"):
        maze_data.generate_maze_dataset("multi2d-umaze", 10)
    with pytest.raises(ValueError, match="num_steps must be >= 1"):
        maze_data.generate_maze_dataset("maze2d-umaze", 0)
    with pytest.raises(ValueError, match="unknown options"):
        generate.data_options("maze2d-umaze", {"noise": 0.1})


def test_fixed_goal_timeouts_hand_made():
    # maze2d-umaze's fixed goal is cell (1, 1) -> point (1, 1). Positions: away, at, at,
    # away, at: Diffuser ends an episode where the mass leaves the goal (index 2 only).
    xy = np.array([[3.0, 1.0], [1.0, 1.1], [1.2, 1.0], [2.0, 1.0], [1.0, 1.0]], np.float32)
    obs = np.concatenate([xy, np.zeros_like(xy)], axis=1)
    n = len(obs)
    data = transitions.TransitionData(
        obs, np.zeros((n, 2)), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
    )
    got = maze_segments.fixed_goal_timeouts(data, "maze2d-umaze")
    np.testing.assert_array_equal(got, [False, False, True, False, False])
