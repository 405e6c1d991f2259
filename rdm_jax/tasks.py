"""Per-domain tasks: what the planner and the experiments may know about an environment.

Every env name the library makes (`envs.make`) is registered here with its `Task`: its
domain and the facts that code outside `rdm_jax/envs/` used to read off the name (which
controller it needs, which score the tables lead with, whether it has a fixed goal, which
disturbances it allows). Callers ask `task_of(name)` (env or dataset name) and branch on the
task's fields, never on name strings. Pure data with no library imports, so the planner's
layer can use it as well as the experiments'.
"""

from __future__ import annotations

import dataclasses
import enum
import types


class Domain(enum.StrEnum):
    """The three families of environments (`Task.domain`)."""

    LOCOMOTION = "locomotion"  # MJX / native MuJoCo Hopper and Walker2d (D4RL's tasks).
    MAZE = "maze"  # Maze2D / Multi2D point mass (D4RL's maze2d-*, Diffuser's multi2d).
    MANIPULATION = "manipulation"  # MJX stand-ins for the paper's RLBench tasks.


@dataclasses.dataclass(frozen=True)
class Task:
    """What the library knows about one environment, apart from its dynamics.

    Attributes:
      name: the env name (`envs.make(name)`).
      domain: its `Domain`.
      controller_required: a planner for it must name its controller (mazes: Diffuser's PD
        tracker of the next waypoint; there is no model-implied default).
      score: the per-episode column tables lead with: "normalized_score" (D4RL's
        normalization) or "success" (manipulation: the task's success test at the last step).
      d4rl_normalized: whether D4RL's normalized score applies to its datasets' episodes
        (mazes: no; the score is defined for fixed-length evaluation episodes to the goal,
        not for the data's goal-to-goal segments).
      fixed_goal: the evaluation goal is the layout's fixed goal cell (D4RL's maze2d-*-v1),
        rather than a random one per episode (Diffuser's multi2d).
      disturbances: the `eval.disturbance` values it allows besides "none" (manipulation's
        mid-episode grasp and hinge disturbances).
      pushes: random qvel pushes (`eval.push_prob`) exist for it (MJX mazes and locomotion).
      native_physics: the native MuJoCo backends (`native`, `native_batched`, `native_ffi`) exist
        for it.
      goal_dims: the observation dims on which arrival at a goal is judged (mazes: the
        position (0, 1), as D4RL's reward tests ‖xy − goal‖ <= 0.5); () = every dim.
    """

    name: str
    domain: Domain
    controller_required: bool = False
    score: str = "normalized_score"
    d4rl_normalized: bool = True
    fixed_goal: bool = False
    disturbances: tuple[str, ...] = ()
    pushes: bool = False
    native_physics: bool = False
    goal_dims: tuple[int, ...] = ()

    @property
    def is_maze(self) -> bool:
        """Whether the task is a Maze2D / Multi2D layout."""
        return self.domain is Domain.MAZE


def _locomotion(name: str) -> Task:
    return Task(name, Domain.LOCOMOTION, pushes=True, native_physics=True)


def _maze(name: str) -> Task:
    return Task(
        name,
        Domain.MAZE,
        controller_required=True,
        d4rl_normalized=False,
        fixed_goal=name.startswith("maze2d-"),
        pushes=True,
        goal_dims=(0, 1),
    )


def _manipulation(name: str) -> Task:
    disturbances = ("grasp", "nudge", "both")
    return Task(name, Domain.MANIPULATION, score="success", disturbances=disturbances)


_MAZES = ("umaze", "medium", "large")
_REGISTRY: dict[str, Task] = {
    t.name: t
    for t in (
        *(_locomotion(n) for n in ("hopper", "walker2d")),
        *(_maze(f"{kind}-{m}") for kind in ("maze2d", "multi2d") for m in _MAZES),
        *(_manipulation(n) for n in ("open-box", "close-box", "close-fridge")),
    )
}
TASKS = types.MappingProxyType(_REGISTRY)  # name -> Task, read-only; `register` adds to it.


def register(task: Task) -> Task:
    """Adds a user environment's `Task` (e.g. a maze-like env that needs a named controller).

    Raises:
      ValueError: `task.name` is already registered.
    """
    if task.name in _REGISTRY:
        raise ValueError(f"Task {task.name!r} is already registered: {_REGISTRY[task.name]}.")
    _REGISTRY[task.name] = task
    return task


def names(domain: Domain | None = None) -> tuple[str, ...]:
    """The registered env names, in registration order; only `domain`'s if given."""
    return tuple(n for n, t in TASKS.items() if domain is None or t.domain is domain)


def env_name(name: str) -> str:
    """The env name of an env or dataset name ("hopper-medium-expert" -> "hopper",
    "maze2d-umaze-v1" -> "maze2d-umaze"); unknown names come back unchanged."""
    if name in TASKS:
        return name
    for env in sorted(TASKS, key=len, reverse=True):
        if name.startswith(env + "-"):
            return env
    return name


def find(name: str) -> Task | None:
    """The `Task` of an env or dataset name, or None for an unregistered env (a user env
    built outside `envs.make` has no task and gets every default)."""
    return TASKS.get(env_name(name))


def task_of(name: str) -> Task:
    """The `Task` of an env or dataset name.

    Raises:
      ValueError: `name` is no registered env and no dataset of one (the message lists the
        registered envs).
    """
    task = find(name)
    if task is None:
        raise ValueError(
            f"Unknown env {name!r}; expected one of {list(TASKS)} (or a dataset of one)."
        )
    return task
