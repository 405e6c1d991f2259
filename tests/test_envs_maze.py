"""Maze layouts, shortest paths, the waypoint controller and the MJX Maze2D / Multi2D envs.

All three layouts share one compiled rollout (`maze2d.MazeParams` is an argument), so the
module pays for one MJX compile.
"""

import itertools
import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax import envs
from rdm_jax.envs import maze2d, mazes

T = 800  # Rollout length: the longest D4RL episode (maze2d-large).
TRACES = {"rollout": 0}


def _rollout(params, cfg, state, const_action, use_policy):
    """T steps of the waypoint policy (use_policy) or of a constant action.

    Returns (final state, (obs [T, 4], reward [T], action [T, 2])); obs[t] follows action[t].
    """
    TRACES["rollout"] += 1

    def body(s, _):
        policy = maze2d.maze_waypoint_action(params, s.obs, s.info["goal"])
        action = jnp.where(use_policy, policy, const_action)
        s = maze2d.maze_step(params, cfg, s, action)
        return s, (s.obs, s.reward, action)

    return jax.lax.scan(body, state, None, T)


@pytest.fixture(scope="module")
def fns():
    return {
        "rollout": jax.jit(_rollout, static_argnums=1),
        "reset": jax.jit(maze2d.maze_reset, static_argnums=1),
        "reset_to": jax.jit(maze2d.maze_reset_to),
    }


@pytest.fixture(scope="module")
def maze_envs():
    # No NaN host callback (the envs check only shapes): JAX does not persist executables
    # with host callbacks. The NaN check (FiniteActionCheck) is tested in
    # test_action_validation.
    return {m: maze2d.make_maze(f"maze2d-{m}") for m in mazes.MAZE_NAMES}


def _place(fns, env, xy, goal=None):
    goal = mazes.maze_goal_xy(env.maze) if goal is None else goal
    return fns["reset_to"](env.params, jnp.asarray(xy, jnp.float32), jnp.zeros(2), goal)


# ---------------------------------------------------------------- layouts and geometry


def test_layouts_are_d4rl():
    # Shapes, goals and open-cell counts read off D4RL's U_MAZE / MEDIUM_MAZE / LARGE_MAZE
    # strings (d4rl/pointmaze/maze_model.py): 'G' at row 1 col 1, row 6 col 6, row 7 col 9.
    expected = {"umaze": ((5, 5), (1, 1), 7), "medium": ((8, 8), (6, 6), 26)}
    expected["large"] = ((9, 12), (7, 9), 46)
    for name, (shape, goal, n_open) in expected.items():
        maze = mazes.get_maze(name)
        assert maze.shape == shape
        assert maze.goal_cell == goal
        assert len(mazes.open_cells(maze)) == n_open
        assert maze.walls[0].all() and maze.walls[-1].all()  # closed border
    assert mazes.get_maze("maze2d-large-v1") == mazes.get_maze("large")


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="umaze"):
        mazes.get_maze("huge")
    with pytest.raises(ValueError, match="maze2d-umaze"):
        maze2d.make_maze("maze2d-huge")
    with pytest.raises(ValueError, match="goal_radius"):
        maze2d.make_maze("maze2d-umaze", goal_radius=0.0)


def test_wall_boxes_tile_the_walls_exactly():
    for name in mazes.MAZE_NAMES:
        maze = mazes.get_maze(name)
        covered = np.zeros(maze.shape, int)
        for centre, half in mazes.wall_boxes(maze):
            lo = np.round(centre - half - mazes.WALL_OFFSET + 0.5).astype(int)
            hi = np.round(centre + half - mazes.WALL_OFFSET + 0.5).astype(int)
            covered[lo[0] : hi[0], lo[1] : hi[1]] += 1
        np.testing.assert_array_equal(covered, maze.walls.astype(int))
        assert len(mazes.wall_boxes(maze)) <= maze2d.N_WALL_BOXES


def test_cell_geometry():
    # Cell (i, j) spans [i - 0.7, i + 0.3) in x (D4RL: walls at nominal - 0.2, half width 0.5).
    cells = np.array([[1, 1], [3, 2], [7, 9]])
    np.testing.assert_array_equal(mazes.xy_to_cell(mazes.cell_to_xy(cells)), cells)
    np.testing.assert_array_equal(mazes.xy_to_cell(mazes.cell_center_xy(cells)), cells)
    np.testing.assert_allclose(mazes.cell_center_xy(cells), cells - 0.2)
    pts = np.array([[2.29, 1.0], [2.31, 1.0], [1.0, 0.31], [1.0, 0.29], [1.0, -0.69]])
    want = np.array([[2, 1], [3, 1], [1, 1], [1, 0], [1, 0]])
    np.testing.assert_array_equal(mazes.xy_to_cell(pts), want)
    np.testing.assert_array_equal(np.asarray(mazes.xy_to_cell(jnp.asarray(pts))), want)


# ---------------------------------------------------------------- shortest paths


TINY = mazes.MazeSpec(
    "tiny",
    (
        "#####",
        "#O#O#",
        "#O#O#",
        "#OOO#",
        "#####",
    ),
)


def test_shortest_path_hand_drawn():
    # The only route from (1,1) to (1,3) goes down the left corridor and up the right one.
    want = [(1, 1), (2, 1), (3, 1), (3, 2), (3, 3), (2, 3), (1, 3)]
    assert mazes.shortest_path(TINY, (1, 1), (1, 3)) == want
    assert mazes.shortest_path(TINY, (1, 3), (1, 1)) == want[::-1]
    assert mazes.shortest_path(TINY, (3, 2), (3, 2)) == [(3, 2)]
    # Ring: two routes of equal length (5 moves); BFS must find one of them.
    ring = mazes.MazeSpec("ring", ("######", "#OOOO#", "#O##O#", "#OOOO#", "######"))
    path = mazes.shortest_path(ring, (1, 1), (3, 4))
    assert len(path) == 6 and path[0] == (1, 1) and path[-1] == (3, 4)
    for a, b in itertools.pairwise(path):
        assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and not ring.walls[b]


def test_shortest_path_errors():
    with pytest.raises(ValueError, match="not an open cell"):
        mazes.shortest_path(TINY, (0, 0), (1, 1))
    split = mazes.MazeSpec("split", ("#####", "#O#O#", "#####"))
    with pytest.raises(ValueError, match="unreachable"):
        mazes.shortest_path(split, (1, 1), (1, 3))


def test_next_cell_table_follows_shortest_paths():
    maze = mazes.get_maze("medium")
    table = mazes.next_cell_table(maze)
    n_cols = maze.shape[1]
    cells = [tuple(c) for c in mazes.open_cells(maze).tolist()]
    for start in cells[::3]:
        for goal in cells[::4]:
            path, k, k_goal = [start], start[0] * n_cols + start[1], goal[0] * n_cols + goal[1]
            while k != k_goal:
                k = int(table[k, k_goal])
                path.append((k // n_cols, k % n_cols))
            assert path == mazes.shortest_path(maze, start, goal)


def test_waypoint_numpy_and_jax_agree(maze_envs):
    env = maze_envs["large"]
    maze = env.maze
    policy = mazes.make_waypoint_policy(maze)
    goal_xy = np.array([7.05, 8.95], np.float32)
    rng = np.random.default_rng(0)
    for cell in mazes.open_cells(maze)[::5]:
        obs = np.concatenate([mazes.cell_to_xy(cell) + rng.uniform(-0.3, 0.2, 2), [0.3, -0.2]])
        obs = obs.astype(np.float32)
        want = mazes.waypoint_action(obs, maze, (7, 9), goal_xy)
        np.testing.assert_allclose(np.asarray(policy(jnp.asarray(obs), goal_xy)), want, atol=1e-6)
        got = env.waypoint_action(jnp.asarray(obs), jnp.asarray(goal_xy))  # padded table
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-6)


# ---------------------------------------------------------------- the MJX env


def test_env_contract_and_registry(maze_envs):
    env = envs.make("maze2d-umaze")
    assert isinstance(env, maze2d.MazeEnv) and env.name == "maze2d-umaze"
    assert (env.observation_size, env.action_size, env.backend) == (4, 2, "mjx")
    assert env.mj_model.nq == env.sys.nq == 2 and env.episode_length == 300
    assert maze2d.EPISODE_LENGTHS == {"umaze": 300, "medium": 600, "large": 800}
    # D4RL's point mass: sphere r = 0.1, density 1000 -> 4/3 π 0.1³ 1000 = 4.18879 kg.
    body = env.mj_model.body("particle").id
    np.testing.assert_allclose(env.mj_model.body_mass[body], 4.0 / 3.0 * np.pi, rtol=1e-6)
    np.testing.assert_allclose(env.mj_model.actuator_gear[:, 0], [100.0, 100.0])
    assert env.mj_model.opt.timestep == pytest.approx(0.01)


def test_maze_config_rest_dims_are_the_velocity_channels(fns, maze_envs):
    # The padded steps of maze training windows are set to rest by zeroing these channels
    # (SequenceConfig.rest_dims); they must be qvel, not position.
    from experiments.configs import maze2d as maze_config

    env = maze_envs["umaze"]
    state = _place(fns, env, [1.2, 0.8], goal=jnp.asarray([1.0, 1.0]))
    s = maze2d.maze_step(env.params, env.config, state, jnp.asarray([0.5, -0.3]))
    dims = list(maze_config.get_config().data.rest_dims)
    assert dims == [2, 3]
    np.testing.assert_array_equal(s.obs[jnp.asarray(dims)], s.pipeline_state.qvel)
    assert float(jnp.abs(s.pipeline_state.qvel).max()) > 0  # moving: the check has teeth


def test_action_validation(fns):
    env = envs.make("maze2d-umaze", check_finite_actions=True)  # FiniteActionCheck
    state = _place(fns, env, [1.0, 1.0])
    with pytest.raises(ValueError, match=r"expected \(2,\)"):
        env.step(state, jnp.zeros(3))
    with pytest.raises(ValueError, match=r"maze2d-umaze: action .* contains NaN"):
        env.step(state, jnp.array([jnp.nan, 0.0]))


@pytest.mark.slow
@pytest.mark.parametrize("name", mazes.MAZE_NAMES)
def test_waypoint_controller_reaches_goal(fns, maze_envs, name):
    """jit smoke test for every layout, and D4RL's controller recipe solves it in time."""
    env = maze_envs[name]
    maze = env.maze
    state = fns["reset"](env.params, env.config, jax.random.PRNGKey(0))
    assert state.obs.shape == (4,) and state.obs.dtype == jnp.float32
    np.testing.assert_array_equal(state.info["goal"], mazes.maze_goal_xy(maze))
    assert not maze.walls[tuple(mazes.xy_to_cell(np.asarray(state.obs[:2])))]
    # Start at the open cell farthest (in BFS steps) from the goal.
    far = max(
        (tuple(c) for c in mazes.open_cells(maze).tolist()),
        key=lambda c: len(mazes.shortest_path(maze, c, maze.goal_cell)),
    )
    state = _place(fns, env, mazes.cell_to_xy(np.array(far)))
    final, (obs, reward, _) = fns["rollout"](env.params, env.config, state, jnp.zeros(2), True)
    assert obs.shape == (T, 4) and reward.shape == (T,)
    assert set(np.unique(np.asarray(reward))) <= {0.0, 1.0}
    hits = np.flatnonzero(np.asarray(reward) > 0)
    assert hits.size and hits[0] < maze2d.EPISODE_LENGTHS[name], (name, hits[:1])
    assert float(final.metrics["dist_to_goal"]) <= 0.5  # and it stays there
    assert TRACES["rollout"] == 1  # one compile serves every layout


@pytest.mark.slow
def test_wall_stops_the_mass(fns, maze_envs):
    env = maze_envs["umaze"]
    start = _place(fns, env, [3.0, 1.0])  # bottom-left cell of the U
    # -x: interior wall cell (2, 1) spans x in [1.3, 2.3]; the ball (r = 0.1) rests at 2.4.
    _, (obs, _, _) = fns["rollout"](env.params, env.config, start, jnp.array([-1.0, 0.0]), False)
    assert float(obs[:, 0].min()) > 2.3
    assert float(obs[-1, 0]) == pytest.approx(2.4, abs=0.02)
    # +y: cells (3, 2), (3, 3) open, wall (3, 4) starts at y = 3.3; rest at 3.2.
    _, (obs, _, _) = fns["rollout"](env.params, env.config, start, jnp.array([0.0, 1.0]), False)
    assert float(obs[:, 1].max()) < 3.3
    assert float(obs[-1, 1]) == pytest.approx(3.2, abs=0.02)
    assert float(np.abs(obs[:, 2:]).max()) <= maze2d.MAX_SPEED + 1.0  # speed capped (~5 m/s)


@pytest.mark.slow
def test_reward_fires_only_inside_goal_radius(fns, maze_envs):
    env = maze_envs["umaze"]
    goal = mazes.maze_goal_xy(env.maze)  # (1, 1); cell (1, 2) is open, wall face at x = 0.3
    for direction in (np.array([0.0, 1.0]), np.array([-1.0, 0.0])):
        for dist, want in ((0.49, 1.0), (0.51, 0.0)):
            state = _place(fns, env, goal + dist * direction)
            # Zero velocity and zero action: the mass does not move, so every step counts.
            _, (obs, reward, _) = fns["rollout"](env.params, env.config, state, jnp.zeros(2), False)
            np.testing.assert_allclose(obs[:, :2], np.tile(goal + dist * direction, (T, 1)))
            assert np.all(np.asarray(reward) == want), (direction, dist)


@pytest.mark.slow
def test_same_key_same_rollout(fns, maze_envs):
    env = maze_envs["medium"]

    def run(seed):
        state = fns["reset"](env.params, env.config, jax.random.PRNGKey(seed))
        return fns["rollout"](env.params, env.config, state, jnp.zeros(2), True)

    a, b = run(3), run(3)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    # Another key: another start (cell and noise), so another rollout; were the key
    # ignored, the equality above would hold all the same.
    obs_a, obs_c = np.asarray(a[1][0]), np.asarray(run(4)[1][0])  # [T, 4]
    assert not np.allclose(obs_a[0], obs_c[0], atol=1e-3)
    assert not np.allclose(obs_a, obs_c, atol=1e-3)


@pytest.mark.slow
def test_mjx_matches_native_mujoco(fns, maze_envs):
    """Parity: from every MJX state of a waypoint rollout, native mj_step gives the same next
    state (D4RL's step: clip qvel to ±5, set ctrl, one mj_step)."""
    import mujoco

    env = maze_envs["large"]
    start = _place(fns, env, [7.0, 1.0])
    _, (obs, _, action) = fns["rollout"](env.params, env.config, start, jnp.zeros(2), True)
    obs, action = np.asarray(obs), np.asarray(action)
    model = env.mj_model
    data = mujoco.MjData(model)
    prev = np.array([7.0, 1.0, 0.0, 0.0], np.float32)  # the start state
    errors = []
    for t in range(0, T, 4):  # every 4th step keeps the host loop short
        before = prev if t == 0 else obs[t - 1]
        data.qpos[:], data.qvel[:] = before[:2], np.clip(before[2:], -5.0, 5.0)
        data.ctrl[:] = action[t]
        mujoco.mj_step(model, data)
        errors.append(np.abs(np.concatenate([data.qpos, data.qvel]) - obs[t]).max())
    assert max(errors) < 1e-5  # float32 MJX vs float64 MuJoCo


def test_multi2d_goals_per_key(fns):
    env = maze2d.make_maze("multi2d-large")
    keys = jax.random.split(jax.random.PRNGKey(0), 32)
    states = [fns["reset"](env.params, env.config, k) for k in keys]  # one compile
    goals = np.stack([np.asarray(s.info["goal"]) for s in states])
    cells = np.stack([np.asarray(s.info["goal_cell"]) for s in states])
    assert len({tuple(c) for c in cells.tolist()}) > 8  # 32 draws over 46 cells
    assert not env.maze.walls[cells[:, 0], cells[:, 1]].any()
    assert np.abs(goals - cells).max() <= 0.1  # D4RL's set_target jitter U(-0.1, 0.1)
    np.testing.assert_array_equal(states[0].pipeline_state.mocap_pos[0, :2], goals[0])
    # A batch of resets draws each key's goal as its single reset does.
    batched = jax.jit(jax.vmap(maze2d.maze_reset, in_axes=(None, None, 0)), static_argnums=1)
    np.testing.assert_allclose(batched(env.params, env.config, keys[:4]).info["goal"], goals[:4])
    # jit == no-jit for reset (cheap: no physics in reset); XLA may fuse to 1 ulp apart.
    eager = env.reset(keys[1])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), eager, states[1])
    # maze2d keeps D4RL's fixed goal whatever the key.
    fixed = maze2d.make_maze("maze2d-large")
    for k in keys[:4]:
        state = fns["reset"](fixed.params, fixed.config, k)
        np.testing.assert_array_equal(state.info["goal"], [7.0, 9.0])
