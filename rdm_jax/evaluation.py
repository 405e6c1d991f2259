"""Evaluation: checkpoint × replanning settings × seeds × episodes → logs and records.

One *setting* is a labelled `ReplanConfig` (a method with its thresholds or intervals).
`evaluate` builds one planner and one compiled batched runner (`rollout`) per setting
*structure* (`ReplanConfig.structure()`: the config without its thresholds / intervals, which
travel traced as `params.knobs`), runs every (seed, episode) pair of every setting and
turns the logs into one record per episode (`records.RECORD_FIELDS`).

Every setting sees the same episode keys, so methods are compared on identical starts and
noise. Records and their summaries live in `records`, setting labels and sweep grids in
`settings`, threshold calibration in `calibration`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax import checkpoint as ckpt
from rdm_jax import envs, rollout, tasks
from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import progress as progress_lib
from rdm_jax import records as records_lib
from rdm_jax import replan as rp
from rdm_jax import scheduler as scheduler_lib
from rdm_jax import settings as settings_lib
from rdm_jax.enums import RunnerMode
from rdm_jax.envs.wrappers import InterventionWrapper, RandomIntervention, StochasticActionWrapper


class EvalEnv(NamedTuple):
    """An environment set up for evaluation.

    Attributes:
      env: brax-style env (wrapped with `InterventionWrapper` when push_prob > 0, then with
        `StochasticActionWrapper` when epsilon > 0).
      name: env name ("maze2d-umaze", "hopper", ...).
      episode_length: T, steps of the episode scan.
      goal_fn: env_state -> goal [obs_dim] for goal-conditioned planners, else None.
    """

    env: Any
    name: str
    episode_length: int
    goal_fn: Callable[[Any], jax.Array] | None


def make_eval_env(
    name: str,
    *,
    epsilon: float = 0.0,
    episode_length: int | None = None,
    goal_conditioned: bool = False,
    disturbance: str = "none",
    push_prob: float = 0.0,
    push_scale: float = 0.0,
    **env_kwargs: Any,
) -> EvalEnv:
    """Builds env `name` for evaluation.

    Args:
      name: env or dataset name (`envs.make`); unknown names raise ValueError.
      epsilon: probability of a uniform random action per step (paper locomotion: 0.03).
      episode_length: T (default: the env's D4RL length, Maze2D 300/600/800, else 1000).
      goal_conditioned: pass the maze goal (`rollout.maze_goal`) to the planner.
      disturbance: manipulation only: one of `manipulation_disturbance.DISTURBANCES` ("none",
        "grasp", "nudge", "both"; `manipulation_disturbance.DisturbanceWrapper`).
      push_prob: random pushes (mazes and MJX locomotion): per-step probability that
        qvel += push_scale * N(0, I) after the physics (`envs.wrappers.RandomIntervention`,
        kind "push"; the observation the step returns is the pushed state). 0 = none.
      push_scale: standard deviation of a push (qvel units: m/s, rad/s); > 0 iff push_prob > 0.
      **env_kwargs: forwarded to `envs.make` (e.g. physics="gym" for locomotion). NaN checks of
        actions are off (`envs.make`'s default) unless `check_finite_actions=True` is passed;
        records flag non-finite episodes instead.
    """
    env = envs.make(name, **env_kwargs)
    task = tasks.task_of(name)
    if disturbance != "none":
        if disturbance not in task.disturbances:
            where = [t.name for t in tasks.TASKS.values() if disturbance in t.disturbances]
            raise ValueError(
                f"disturbance={disturbance!r} exists for {where}, not {name!r}; expected "
                f"one of {['none', *task.disturbances]} (locomotion uses epsilon, mazes "
                "interventions)."
            )
        from rdm_jax.envs import manipulation_disturbance

        env = manipulation_disturbance.DisturbanceWrapper(env, disturbance)
    if push_prob or push_scale:
        env = _with_pushes(env, name, push_prob, push_scale)
    length = episode_length or getattr(env, "episode_length", None) or 1000
    if int(length) < 1:
        raise ValueError(f"episode_length must be >= 1; got {episode_length}.")
    if epsilon:
        env = StochasticActionWrapper(env, epsilon)
    goal_fn = rollout.maze_goal if goal_conditioned else None
    if goal_conditioned and not task.is_maze:
        raise ValueError(f"A goal-conditioned planner needs a maze env; got {name!r}.")
    return EvalEnv(env=env, name=name, episode_length=int(length), goal_fn=goal_fn)


def _with_pushes(env: Any, name: str, prob: float, scale: float) -> InterventionWrapper:
    """`env` with random pushes (see `make_eval_env`); bad values raise ValueError."""
    prob, scale = float(prob), float(scale)
    if not (np.isfinite(prob) and 0.0 < prob <= 1.0 and np.isfinite(scale) and scale > 0.0):
        raise ValueError(
            f"push_prob={prob}, push_scale={scale}; expected both 0 (no pushes) or a "
            "probability in (0, 1] with a finite scale > 0."
        )
    if not tasks.task_of(name).pushes or env.backend != "mjx":
        raise ValueError(
            f"Random pushes exist for MJX maze and locomotion envs; got {name!r} "
            f"(backend {env.backend!r}). Manipulation tasks use disturbance=..."
        )
    return InterventionWrapper(env, random=RandomIntervention(prob, "push", scale))


def episode_keys(
    seeds: Sequence[int], episodes_per_seed: int, first_episode: int = 0
) -> tuple[jax.Array, np.ndarray]:
    """Keys fold_in(PRNGKey(seed), episode) for every pair, seed-major.

    Episodes are first_episode, ..., first_episode + episodes_per_seed − 1 of each seed, so a
    long table can run in pieces (episodes 0–1, then 2–3, ...) whose keys are the whole's.

    Returns:
      (keys [S*E, 2] uint32, pairs [S*E, 2] int (seed, episode)).
    """
    if not seeds:
        raise ValueError("seeds is empty; expected at least one evaluation seed.")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {list(seeds)} contain duplicates; expected distinct seeds.")
    if episodes_per_seed < 1:
        raise ValueError(f"episodes_per_seed must be >= 1; got {episodes_per_seed}.")
    if first_episode < 0:
        raise ValueError(f"first_episode must be >= 0; got {first_episode}.")
    episodes = range(first_episode, first_episode + episodes_per_seed)
    pairs = np.array([(s, e) for s in seeds for e in episodes], np.int64)
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(int(s)), int(e)) for s, e in pairs])
    return keys, pairs


class EvalResult(NamedTuple):
    """Output of `evaluate`.

    Attributes:
      records: one dict per (setting, seed, episode) with `RECORD_FIELDS`.
      logs: setting label -> numpy `rollout.EpisodeLog` with leading [S*E].
      settings: setting label -> ReplanConfig.
      timing: setting label -> {"compile_s", "run_s", "episodes"}.
      pairs: [S*E, 2] (seed, episode) of the logs' rows.
    """

    records: list[dict[str, Any]]
    logs: dict[str, rollout.EpisodeLog]
    settings: dict[str, rp.ReplanConfig]
    timing: dict[str, dict[str, float]]
    pairs: np.ndarray


def _run_batched(compiled, params, keys, n: int, batch: int, keep_plans: int, progress):
    """Runs padded `keys` [m] in calls of `batch` episodes; the first `n` are real.

    Args:
      compiled: the runner compiled for [batch] keys.
      progress: (label, bar, compile_s) for the progress line; `bar` is a
        `progress.Progress` over all settings' episodes.

    Returns:
      (numpy EpisodeLog [n, ...] whose plans are kept for the first `keep_plans` episodes
      only, wall [n] seconds per episode = its call's time / `batch`).
    """
    parts, wall = [], np.zeros(keys.shape[0])
    for start in range(0, keys.shape[0], batch):
        t0 = time.perf_counter()
        log = jax.block_until_ready(compiled(params, keys[start : start + batch]))
        wall[start : start + batch] = (time.perf_counter() - t0) / batch
        log = jax.tree.map(np.asarray, log)
        parts.append(log._replace(plan=log.plan[: max(0, keep_plans - start)]))
        label, bar, compile_s = progress
        bar.advance(
            min(batch, n - start), f"[{label}: {wall.sum():.1f} s run, {compile_s:.1f} s compile]"
        )
    log = jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *parts)
    return log, wall[:n]


def evaluate(
    loaded: ckpt.Checkpoint,
    settings: Sequence[rp.ReplanConfig],
    eval_env: EvalEnv,
    seeds: Sequence[int],
    episodes_per_seed: int = 1,
    *,
    mode: str = "map",
    batch_size: int = 0,
    log_plans: bool = False,
    plan_episodes: int = 2,
    controller: str | None = None,
    model: model_lib.DiffusionModel | None = None,
    first_episode: int = 0,
    scheduler_options: dict | None = None,
) -> EvalResult:
    """Runs every setting on the same (seed, episode) keys, one compile per structure.

    Settings that differ only in their thresholds / intervals (equal `cfg.structure()`)
    share one planner and one compiled runner: the knobs travel traced in the params
    (`loaded.params.with_knobs(cfg.knobs())`). `timing[label]["compile_s"]` is the
    compile time for the first setting of each structure and 0 for the settings that
    reused its executable.

    Args:
      loaded: a checkpoint (`checkpoint.load_checkpoint`).
      settings: distinct ReplanConfigs (labels from `setting_labels`).
      eval_env: from `make_eval_env`.
      seeds, episodes_per_seed: episode keys are fold_in(PRNGKey(seed), episode).
      first_episode: the first episode index of every seed (`episode_keys`).
      mode: "map" (exact branch skipping), "vmap" (lock-step; all branches execute) or
        "scheduler" (episodes in slots of one batched network call per tick).
      scheduler_options: mode "scheduler" only: `slots`, `env_slots`, `min_rows` of
        `scheduler.make_scheduler` (`scheduler.make_runner`); None: its defaults.
      batch_size: episodes per compiled call (0: all). Progress is logged per call.
      log_plans: keep the plans of the first `plan_episodes` episodes in the logs, in
        observation space: `log.plan` is then [min(B, plan_episodes), T, H, obs_dim]
        (without log_plans it is [0, T, 0, 0]).
      controller: see `planner.make_planner`.
      model: networks to plan with (default `build_model(loaded.config)`; tests pass
        hand-set models).

    Returns:
      EvalResult (records, logs and timing in the order of `settings`).
    """
    if scheduler_options and mode != "scheduler":
        raise ValueError(
            f"scheduler_options {scheduler_options} need mode 'scheduler'; got {mode!r}."
        )
    labels = settings_lib.setting_labels(settings)
    mc = loaded.config
    env = eval_env.env
    model_lib.check_env_dims(mc, env.observation_size, env.action_size)
    keys, pairs = episode_keys(seeds, episodes_per_seed, first_episode)
    n = len(pairs)
    batch = batch_size if 0 < batch_size < n else n
    padded = rollout.pad_keys(keys, batch)
    model = model or model_lib.build_model(mc)
    keep = plan_episodes if log_plans else 0
    last_use = {cfg.structure(): i for i, cfg in enumerate(settings)}
    built = {}  # structure -> (planner, compiled runner), dropped after its last setting
    records, logs, timing = [], {}, {}
    bar = progress_lib.Progress("evaluate", n * len(settings), "episodes")
    for i, (label, cfg) in enumerate(zip(labels, settings, strict=True)):
        structure = cfg.structure()
        # Knobs and normalizers travel traced: one compile per structure, shared by every
        # checkpoint of one architecture (the compilation cache keys on the program).
        params = loaded.params.with_knobs(cfg.knobs()).with_normalizers(loaded.normalizers)
        compile_s = 0.0
        if structure not in built:
            planner = planner_lib.make_planner(
                model, loaded.normalizers, structure, controller=controller, log_plans=log_plans
            )
            args = (env, planner, eval_env.episode_length, eval_env.goal_fn)
            if rollout.runner_mode(mode) is RunnerMode.SCHEDULER:
                runner = scheduler_lib.make_runner(*args, options=scheduler_options)
            else:
                runner = rollout.make_runner(*args, mode=mode)
            t0 = time.perf_counter()
            built[structure] = (planner, runner.lower(params, padded[:batch]).compile())
            compile_s = time.perf_counter() - t0
        planner, compiled = built[structure]
        progress = (label, bar, compile_s)
        log, wall = _run_batched(compiled, params, padded, n, batch, keep, progress)
        if last_use[structure] == i:
            del built[structure]
        if log_plans:
            log = log._replace(plan=plans_in_obs_space(log.plan, loaded))
        logs[label] = log
        timing[label] = {"compile_s": compile_s, "run_s": float(wall.sum()), "episodes": n}
        records += records_lib.episode_records(
            log, planner, mode, eval_env.name, label, pairs, wall
        )
    bar.close()
    return EvalResult(records, logs, dict(zip(labels, settings, strict=True)), timing, pairs)


def plans_in_obs_space(plans: np.ndarray, loaded: ckpt.Checkpoint) -> np.ndarray:
    """Normalized plans [..., H, D] -> unnormalized observation channels [..., H, obs_dim]."""
    mc = loaded.config
    obs = np.asarray(plans)[..., mc.obs_offset : mc.obs_offset + mc.obs_dim]
    return np.asarray(loaded.normalizers["observations"].unnormalize(jnp.asarray(obs)))
