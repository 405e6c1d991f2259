"""The task registry: every env `envs.make` builds has a task, and callers read facts off it."""

import pytest

from rdm_jax import envs, tasks
from rdm_jax.tasks import Domain, Task


def test_every_env_has_a_task_and_the_env_lists_come_from_the_registry():
    assert set(tasks.names()) == set(envs.ENV_NAMES)
    assert envs.LOCOMOTION_ENVS == tasks.names(Domain.LOCOMOTION) == ("hopper", "walker2d")
    assert tasks.names(Domain.MAZE) == envs.MAZE_ENVS
    assert tasks.names(Domain.MANIPULATION) == envs.MANIPULATION_ENVS


def test_dataset_names_map_to_their_env_task():
    assert tasks.task_of("hopper-medium-expert").name == "hopper"
    assert tasks.task_of("maze2d-umaze-v1").name == "maze2d-umaze"
    assert tasks.task_of("multi2d-large").name == "multi2d-large"
    assert tasks.env_name("walker2d-medium-replay") == "walker2d"
    assert tasks.env_name("ant-v4") == "ant-v4"  # unknown: unchanged
    assert tasks.find("ant-v4") is None


def test_facts_per_domain():
    maze, multi = tasks.task_of("maze2d-large"), tasks.task_of("multi2d-umaze")
    assert maze.is_maze and maze.controller_required and not maze.d4rl_normalized
    assert maze.fixed_goal and not multi.fixed_goal
    hopper = tasks.task_of("hopper")
    assert hopper.native_physics and hopper.pushes and not hopper.controller_required
    box = tasks.task_of("close-box")
    assert box.score == "success" and "grasp" in box.disturbances and not box.pushes
    assert hopper.score == maze.score == "normalized_score"


def test_unknown_env_and_duplicate_registration_are_clear_errors():
    with pytest.raises(ValueError, match=r"Unknown env 'ant'; expected one of \['hopper'"):
        tasks.task_of("ant")
    with pytest.raises(ValueError, match="'hopper' is already registered"):
        tasks.register(Task("hopper", Domain.LOCOMOTION))


def test_a_registered_user_task_is_found(monkeypatch):
    monkeypatch.setattr(tasks, "_REGISTRY", dict(tasks._REGISTRY))
    monkeypatch.setattr(tasks, "TASKS", tasks.types.MappingProxyType(tasks._REGISTRY))
    task = tasks.register(Task("pointbot", Domain.MAZE, controller_required=True))
    assert tasks.task_of("pointbot-expert") is task
