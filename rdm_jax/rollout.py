"""Episodes as one `lax.scan` over env steps, and batched runners over episodes.

`make_episode_fn(env, planner, T)` returns a pure `run(params, key) -> EpisodeLog`. After
`done`, the remaining steps are skipped with a `lax.cond` (no work, no reward counted).

Batching (DESIGN.md §4): under `vmap`, every `lax.cond`/`lax.switch` whose predicate differs
per episode runs ALL its branches for every episode. So:

* `run_map` (`lax.map` over episodes): executes exactly what the decisions ask for —
  forwards executed == forwards needed — but processes one episode at a time.
* `run_vmap`: processes all episodes in lock-step; per env step every episode pays for the
  likelihood check and every replan branch of its method, including after `done`.

Both return identical episodes for the same keys.

Importing this module installs the unrolled threefry lowering for the CPU
(`rdm_jax.prng_cpu`: the same random bits, faster compiled loops).
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax import planner as planner_lib
from rdm_jax import prng_cpu
from rdm_jax.enums import RunnerMode, parse

prng_cpu.install()


class EpisodeLog(NamedTuple):
    """Per-step logs of one episode ([T, ...]; batched runners add a leading [B]).

    Attributes:
      obs: [T, obs_dim] observation at each step (before acting).
      action: [T, act_dim] executed planner action.
      reward: [T] reward (0 after the episode ended).
      done: [T] env done flag after the step.
      alive: [T] bool, the step was taken (the episode had not ended before it).
      decision: [T] int32 replanning decision (`replan.Decision`).
      kl: [T] plan likelihood L_t (NaN where not computed).
      distance: [T] ‖s̄_t − s_t‖ to the planned state (normalized).
      forwards: [T] per-sample denoiser forwards the decisions asked for.
      plan: [T, H, D] plans after each update (if the planner logs plans, else [T, 0, 0]).
      plan_index: [T] plan position of the current state.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    done: jax.Array
    alive: jax.Array
    decision: jax.Array
    kl: jax.Array
    distance: jax.Array
    forwards: jax.Array
    plan: jax.Array
    plan_index: jax.Array


def step_log(obs, action, reward, done, alive, info: planner_lib.StepInfo) -> EpisodeLog:
    """One step's `EpisodeLog` entry (no [T] axis) from the env step and the planner's info.

    Args:
      obs: [obs_dim] observation before acting; action: [act_dim] executed action;
      reward: [] reward; done: [] env done flag after the step; alive: [] bool, the step
      was taken; info: the planner step's `StepInfo` (decision, kl, distance, forwards,
      plan, index).
    """
    return EpisodeLog(
        obs=obs,
        action=action,
        reward=reward,
        done=done,
        alive=alive,
        decision=info.decision,
        kl=info.kl,
        distance=info.distance,
        forwards=info.forwards,
        plan=info.plan,
        plan_index=info.index,
    )


def maze_goal(env_state) -> jax.Array:
    """Goal state for a Maze2D planner: (goal_x, goal_y, 0, 0) from `state.info["goal"]`."""
    g = env_state.info["goal"]
    return jnp.concatenate([g, jnp.zeros((2,), g.dtype)])


def make_episode_fn(
    env,
    planner: planner_lib.Planner,
    episode_length: int,
    goal_fn: Callable[[Any], jax.Array] | None = None,
    probe: Callable[..., Any] | None = None,
) -> Callable[[Any, jax.Array], EpisodeLog]:
    """Returns `run(params, key) -> EpisodeLog` for one episode of `episode_length` steps.

    Args:
      env: a brax-style env (reset(rng), step(state, action)); wrap it for stochastic
        actions or interventions first.
      planner: from `planner.make_planner`.
      episode_length: T, env steps of the scan.
      goal_fn: env_state -> goal state [obs_dim] for goal-conditioned planners.
      probe: optional `probe(params, planner_state, obs, goal) -> pytree`, evaluated before
        each planner step (e.g. extra likelihoods for calibration studies; it does not
        change the episode). With a probe, `run` returns `(EpisodeLog, probes)`, the
        probes stacked to [T, ...] (zeros after the episode ended).
    """
    if episode_length < 1:
        raise ValueError(f"episode_length must be >= 1; got {episode_length}.")

    def run(params, key: jax.Array) -> EpisodeLog:
        env_key, plan_key = jax.random.split(key)
        env_state = env.reset(env_key)
        pstate = planner.init(plan_key)

        def live(args):
            env_state, pstate = args
            goal = goal_fn(env_state) if goal_fn is not None else None
            probed = () if probe is None else probe(params, pstate, env_state.obs, goal)
            action, pstate, info = planner.step(params, pstate, env_state.obs, goal)
            return env.step(env_state, action), pstate, info, action, probed

        shapes = jax.eval_shape(live, (env_state, pstate))
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[2:])

        def dead(args):
            env_state, pstate = args
            return (env_state, pstate, *zeros)

        def body(carry, _):
            env_state, pstate, alive = carry
            obs = env_state.obs
            new_env, new_p, info, action, probed = jax.lax.cond(
                alive, live, dead, (env_state, pstate)
            )
            reward = jnp.where(alive, new_env.reward, 0.0)
            log = step_log(obs, action, reward, new_env.done, alive, info)
            return (new_env, new_p, alive & (new_env.done == 0)), (log, probed)

        carry = (env_state, pstate, jnp.ones((), bool))
        _, (log, probed) = jax.lax.scan(body, carry, None, episode_length)
        return log if probe is None else (log, probed)

    return run


def run_map(episode_fn, params, keys: jax.Array) -> EpisodeLog:
    """Runs episodes one after another with `lax.map` (exact branch skipping).

    Args:
      keys: [B] episode keys. Returns EpisodeLog with leading [B].
    """
    return jax.lax.map(lambda k: episode_fn(params, k), keys)


def run_vmap(episode_fn, params, keys: jax.Array) -> EpisodeLog:
    """Runs episodes in lock-step with `vmap` (every branch executes for every episode)."""
    return jax.vmap(episode_fn, in_axes=(None, 0))(params, keys)


def _executed_map(planner, needed: np.ndarray, steps: int) -> np.ndarray:
    # Conds skip untaken branches and ended episodes: the hardware runs what was asked for.
    return needed.copy()


def _executed_vmap(planner, needed: np.ndarray, steps: int) -> np.ndarray:
    # Lock-step: every step of every episode runs the check and all of the method's branches.
    per_step = planner.spec.kl_forwards + int(planner.spec.branch_forwards.sum())
    return np.full_like(needed, steps * per_step)


class Runner(NamedTuple):
    """An episode-function runner: a way to batch `episode_fn` over keys.

    Attributes:
      mode: `RunnerMode.MAP` or `RunnerMode.VMAP`.
      run: `run(episode_fn, params, keys [B]) -> EpisodeLog [B, T, ...]`.
    """

    mode: RunnerMode
    run: Callable


RUNNERS = types.MappingProxyType(
    {
        RunnerMode.MAP: Runner(RunnerMode.MAP, run_map),
        RunnerMode.VMAP: Runner(RunnerMode.VMAP, run_vmap),
    }
)

# Denoiser forwards the hardware runs per episode, by runner: `executed(planner, needed [B],
# steps T) -> [B]`. Per episode the scheduler runs the rows its decisions need; its wasted rows
# (idle slots, narrow-tick padding) belong to the batch, not to an episode, and are not
# attributed here.
EXECUTED = types.MappingProxyType(
    {
        RunnerMode.MAP: _executed_map,
        RunnerMode.VMAP: _executed_vmap,
        RunnerMode.SCHEDULER: _executed_map,
    }
)


def runner_mode(mode: str | RunnerMode) -> RunnerMode:
    """`mode` as a `RunnerMode`, or a ValueError naming it and the known modes."""
    return parse(RunnerMode, mode, "runner mode")


def runner_of(mode: str | RunnerMode) -> Runner:
    """The episode-function `Runner` of `mode` ("map" / "vmap").

    Raises:
      ValueError: an unknown mode, or "scheduler", which batches planner pieces rather than
        an `episode_fn` (`scheduler.make_runner`).
    """
    m = runner_mode(mode)
    if m not in RUNNERS:
        raise ValueError(
            f"mode {m.value!r} has no episode_fn runner; it is built by scheduler.make_runner "
            f"(same signature, plus its options); rollout runs {[r.value for r in RUNNERS]}."
        )
    return RUNNERS[m]


def make_runner(env, planner, episode_length, goal_fn=None, mode: str | RunnerMode = "map"):
    """A jitted `runner(params, keys [B]) -> EpisodeLog [B, T, ...]` (compiled once).

    `params.knobs` may be set (`ReplanConfig.knobs()`): the planner's thresholds and
    intervals are then traced, so one compiled runner of a planner built from
    `config.structure()` serves every config of that structure.

    Raises:
      ValueError: mode "scheduler", whose runner is `scheduler.make_runner` (the scheduler
        builds on this module), or an unknown mode.
    """
    batched = runner_of(mode).run
    episode_fn = make_episode_fn(env, planner, episode_length, goal_fn)
    return jax.jit(lambda params, keys: batched(episode_fn, params, keys))


class EpisodeSummary(NamedTuple):
    """Per-episode totals (numpy, [B] unless noted).

    Attributes:
      returns: sum of rewards.
      lengths: steps taken.
      forwards_needed: denoiser forwards the decisions asked for (plans + likelihood).
      plan_forwards: of those, the forwards of plans and repairs (what the paper counts).
      kl_forwards: of those, the forwards of likelihood checks.
      forwards_executed: forwards the hardware ran under the given runner mode.
      counts: [B, 4] decisions of each kind (keep, future, scratch, past).
    """

    returns: np.ndarray
    lengths: np.ndarray
    forwards_needed: np.ndarray
    plan_forwards: np.ndarray
    kl_forwards: np.ndarray
    forwards_executed: np.ndarray
    counts: np.ndarray


def summarize(
    log: EpisodeLog, planner: planner_lib.Planner, mode: str | RunnerMode
) -> EpisodeSummary:
    """Totals of a batched EpisodeLog [B, T, ...] run by the runner `mode` (a `RunnerMode`).

    Executed forwards are the runner's (`EXECUTED[mode]`): under "map" the needed ones
    (conds skip untaken branches and ended episodes); under "vmap" T × (kl + Σ branches)
    per episode, as every step of every episode runs the check and all branches.
    """
    alive = np.asarray(log.alive)
    needed = np.asarray(log.forwards).sum(axis=1)
    executed = EXECUTED[runner_mode(mode)](planner, needed, alive.shape[1])
    decisions = np.asarray(log.decision)
    counts = np.stack([((decisions == d) & alive).sum(axis=1) for d in range(4)], axis=1)
    # A decision's plan forwards are fixed (`branch_forwards`); the rest are likelihood checks.
    per_decision = np.zeros(4, np.int64)
    spec = planner.spec
    for b, fw in zip(spec.config.branches, spec.branch_forwards, strict=True):
        per_decision[int(b)] = fw
    plan = (per_decision[None, :] * counts).sum(axis=1)
    return EpisodeSummary(
        returns=np.asarray(log.reward).sum(axis=1),
        lengths=alive.sum(axis=1),
        forwards_needed=needed,
        plan_forwards=plan,
        kl_forwards=needed - plan,
        forwards_executed=executed,
        counts=counts,
    )


def pad_keys(keys: jax.Array, multiple: int) -> jax.Array:
    """Pads keys [B, ...] to [ceil(B / multiple) · multiple, ...] with copies of the last key."""
    b = keys.shape[0]
    if b < 1:
        raise ValueError(f"keys has {b} episodes; expected at least one.")
    extra = -b % multiple
    if not extra:
        return keys
    return jnp.concatenate([keys, jnp.repeat(keys[-1:], extra, axis=0)], axis=0)
