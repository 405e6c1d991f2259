"""The demo's choice of the episode its plots show: the start farthest from the goal."""

import types

import numpy as np

from experiments import demo
from rdm_jax.envs import mazes

# U-Maze (goal 'G' at cell (1, 1)):   #####
#                                      #GOO#
#                                      ###O#
#                                      #OOO#
#                                      #####
CELLS = [(1, 1), (3, 3), (3, 1), (1, 3)]  # 0, 4, 6 and 2 cells from the goal
PAIRS = np.array([[100, 0], [101, 0], [102, 0], [103, 0]])


def _log(starts, goals=None, horizon=4):
    obs = np.zeros((len(starts), 5, 4), np.float32)
    obs[:, 0, :2] = mazes.cell_to_xy(np.asarray(starts))
    if goals is None:
        plan = np.zeros((len(starts), 5, 0, 0), np.float32)
    else:
        plan = np.zeros((len(starts), 5, horizon, 4), np.float32)
        plan[:, 0, -1, :2] = mazes.cell_to_xy(np.asarray(goals))
    return types.SimpleNamespace(obs=obs, plan=plan)


def test_farthest_start_by_the_mazes_shortest_path():
    logs = {"rdm": _log(CELLS), "dd": _log(CELLS[::-1])}  # the first setting's starts count
    shown = demo.farthest_episode(logs, PAIRS, "maze2d-umaze", rows=4)
    assert shown == {"row": 2, "cells": 6, "seed": 102, "episode": 0, "candidates": 4}
    assert len(mazes.shortest_path(mazes.get_maze("umaze"), CELLS[2], (1, 1))) - 1 == 6
    # Only the rows whose plans are logged are candidates; ties go to the first row.
    assert demo.farthest_episode(logs, PAIRS, "maze2d-umaze", rows=2)["row"] == 1
    same = {"rdm": _log([(3, 3), (3, 3)])}
    assert demo.farthest_episode(same, PAIRS[:2], "maze2d-umaze", rows=2)["row"] == 0


def test_multi2d_goal_is_the_first_plans_end():
    # Multi2D resamples the goal: each episode's goal is where its first plan ends.
    goals = [(3, 1), (3, 3), (1, 1), (1, 1)]
    logs = {"rdm": _log(CELLS, goals)}
    shown = demo.farthest_episode(logs, PAIRS, "multi2d-umaze", rows=4)
    assert (shown["row"], shown["cells"]) == (0, 6)  # (1, 1) -> (3, 1)
    # Without logged plans the goal is unknown: row 0, distance -1.
    unknown = demo.farthest_episode({"rdm": _log(CELLS)}, PAIRS, "multi2d-umaze", rows=4)
    assert (unknown["row"], unknown["cells"], unknown["seed"]) == (0, -1, 100)


def test_no_logs_and_the_printed_line():
    assert demo.farthest_episode({}, PAIRS, "maze2d-umaze", rows=4)["row"] == 0
    shown = {"row": 2, "cells": 6, "seed": 102, "episode": 0, "candidates": 4}
    line = demo.demo_episode_line(shown, 4)
    assert line.startswith("Plots show seed 102, episode 0: its start is 6 cells from the goal")
    assert "the farthest of the 4 evaluated episodes" in line and demo.FULL_TABLES in line
    assert "farthest of 2 of the 4" in demo.demo_episode_line({**shown, "candidates": 2}, 4)
    unknown = demo.demo_episode_line({**shown, "cells": -1}, 4)
    assert unknown == f"Plots show seed 102, episode 0. Full tables: {demo.FULL_TABLES}."
