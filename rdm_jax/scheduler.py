"""A batched scheduler: S episode slots, one useful denoiser row per slot per tick.

`vmap` over whole episodes makes every episode pay for every replan branch at every step
(DESIGN.md §4). Here each episode is a small state machine and a *tick* is one batched
network call of S rows (2S with guidance) in which every episode in flight advances its
planner step by one unit of work, in the phase machine of `rdm_jax.step` that
`planner.step` runs to completion (`step.row`, `step.advance`):

* `StepPhase.KL`: one level j of its likelihood check (|I| ticks per check);
* `StepPhase.DENOISE`: one reverse step of the plan update it decided on (n ticks per
  update);
* `StepPhase.DONE`: nothing to compute: the step acts. An episode whose step was DONE
  before the tick (a non-likelihood method keeping its plan), or that got no env slot on
  an earlier tick (see `env_slots`), wastes its row.

When an episode's check ends in "keep", or its update finishes, it acts and steps its env
in the same tick, observes, and begins its next step (`step.begin`); the step is written
straight into the output log at (episode, t). The per-episode math, keys and sequencing
are `planner.step`'s, so for the same episode keys the episodes equal the single-episode
runner's up to float rounding of differently shaped batches, whichever slot and tick they
run in.

Continuous batching (refill). A run lasts as long as its slowest episode (a scratch plan
is ~N ticks, a kept step ~|I|), and slots whose episode has ended (died or reached T)
still occupy rows. With N episodes and S < N slots, an ended episode's slot is refilled
with the next not-yet-started episode (keys in order), so every row does useful work
until the queue is empty and only the last wave's tail is wasted. The refill (env reset,
planner init, observe, first decision) runs under a batch-level `lax.cond` on "some slot
is free and the queue is not empty", inside the same jitted `while_loop`.

Acting rows. Only the episodes that act in a tick (an RDM episode acts once per |I| + n
ticks, about a third of the slots per tick on the shipped hopper planner) need the action,
the env step and the next observation and decision. They are gathered to the front and
run on P/2 rows when they fit there, else on P (`act_envs`; P = S unless `env_slots` is
set), so a tick's physics host callback steps about as many envs as act, not all S. The
padding rows of a width (slots that do not act) are marked in their env state's info
(`enums.PHYSICS_ACTIVE`), so host physics skips them; their results are discarded. Every
row's math is the same at either width: the 5 × 10 stochastic hopper table's 300 episodes
came out bit for bit as when every slot stepped (docs/performance.md).

Layout. The while_loop carries every slot leaf flat (1-D), and the acting rows are gathered
and written back as [S, K] rows. XLA:CPU vectorizes a fused elementwise loop along its
output's minor dimension only, and plans are [.., H, D] with D the state size (11 for
hopper): carried in that shape, the fusions that write them (the reverse step with its
normal draw, the plan starts) ran element by element. The values are the same bit for bit.

Env slots. MJX physics does not get cheaper per env with the batch on a CPU. With
`env_slots = P < S`, each tick steps at most P acting episodes (round robin over slots,
so none waits forever); the others wait in `DONE`.

Narrow ticks. The last wave's tail, and ticks where episodes wait, need fewer than S rows;
with `min_rows`, such a tick gathers the needed rows to the front and runs the network on
S/2, S/4, ... of them (the narrowest that holds them; one compiled network call per width).

Accounting: rows needed = alive episodes in KL/DENOISE; rows executed = the rows the
network ran (S a tick, fewer in narrowed ticks). Both are reported as per-sample forwards
(× passes for guidance). With `ReplanConfig.kl_guidance` off, a likelihood row needs one
pass (the conditional one) though the tick's guided forward runs both for every row.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rdm_jax import phases, rollout
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import step as step_lib
from rdm_jax.enums import PHYSICS_ACTIVE, StepPhase
from rdm_jax.plan_state import StepWork

KL, DENOISE, DONE = (int(p) for p in (StepPhase.KL, StepPhase.DENOISE, StepPhase.DONE))


class Slot(NamedTuple):
    """One episode in flight (a leading [S] axis under the scheduler's vmap).

    Attributes:
      env_state: the episode's env state.
      work: its planner step in progress (`plan_state.StepWork`; `work.state` is the
        `PlannerState` the step started from).
      episode: int32 index of the episode (into keys and the output log).
      alive: bool, the episode has not ended.
    """

    env_state: Any
    work: StepWork
    episode: jax.Array
    alive: jax.Array


class ScheduleStats(NamedTuple):
    """Totals of a scheduler run (int32 scalars).

    Attributes:
      ticks: batched network calls made.
      rows_needed: per-sample forwards of the rows that did useful work (a denoising row ×
        passes, a likelihood row × its passes: 1 with `kl_guidance` off).
      rows_executed: rows the network ran (× passes): S a tick, fewer in narrowed ticks.
      episodes_started: episodes that got a slot (N unless the tick bound was hit).
    """

    ticks: jax.Array
    rows_needed: jax.Array
    rows_executed: jax.Array
    episodes_started: jax.Array


class _Carry(NamedTuple):
    """The scheduler's while_loop state."""

    slots: Slot  # [S, ...]
    log: rollout.EpisodeLog  # [N, T, ...]
    next_episode: jax.Array  # int32 first episode not started yet
    ticks: jax.Array  # int32
    needed: jax.Array  # int32 useful rows so far
    executed: jax.Array  # int32 rows the network ran so far


def make_scheduler(
    env,
    planner: planner_lib.Planner,
    episode_length: int,
    goal_fn=None,
    slots=None,
    env_slots=None,
    min_rows=None,
):
    """Returns a jitted `run(params, keys [N]) -> (EpisodeLog [N, T, ...], ScheduleStats)`.

    Episode keys are used exactly as `rollout.make_episode_fn` uses them; `params` may carry
    `knobs` (`PlannerParams.knobs`) as in `planner.step`. `slots` = S episodes in
    flight (None or >= N: all N at once); with S < N, ended episodes' slots are refilled.
    `env_slots` = P: at most P episodes step their env per tick, in one P-row physics call
    (None or >= S: all S rows, on ticks where any episode acts). `min_rows`: on ticks where
    few episodes need a row (the last wave's tail, episodes whose steps are done), the
    network runs on the narrowest of S, S/2, S/4, ... >= min_rows that holds them (one
    compiled network call per width); None: always S rows.
    """
    if slots is not None and slots < 1:
        raise ValueError(f"slots must be >= 1 or None; got {slots}.")
    if env_slots is not None and env_slots < 1:
        raise ValueError(f"env_slots must be >= 1 or None; got {env_slots}.")
    if min_rows is not None and min_rows < 1:
        raise ValueError(f"min_rows must be >= 1 or None; got {min_rows}.")
    spec = planner.spec
    config = spec.config
    n_levels = spec.n_levels
    passes = spec.passes
    kl_passes = spec.kl_forwards // n_levels if n_levels else 0  # per likelihood row
    t_max = episode_length
    # Worst case per env step: a full likelihood check, the largest update, one idle tick.
    longest = max(config.update_steps(k) for k in rp.Decision)
    per_episode = t_max * (n_levels + longest + 1)

    def goal_of(env_state):
        return goal_fn(env_state) if goal_fn is not None else None

    def begin(params, pstate, env_state) -> StepWork:
        """The episode's next step from its env state: observed, in its first phase."""
        ob = phases.observe(spec, params, pstate, env_state.obs, goal_of(env_state))
        return step_lib.begin(spec, params, pstate, ob)

    def init_slot(params, key, episode):
        """Episode `episode` (int32) from its key, set up for its first tick."""
        env_key, plan_key = jax.random.split(key)
        env_state = env.reset(env_key)
        work = begin(params, planner.init(plan_key), env_state)
        return Slot(env_state, work, jnp.asarray(episode, jnp.int32), jnp.ones((), bool))

    def settle(params, slot: Slot, work, act, action, pstate, info, env_state):
        """Observes after an acted step and begins the next; returns (Slot, log entry)."""
        t = slot.work.state.t
        entry = rollout.step_log(
            work.ob.obs, action, env_state.reward, env_state.done, jnp.ones((), bool), info
        )
        alive = slot.alive & ~(act & ((env_state.done > 0) | (t + 1 >= t_max)))
        acted = Slot(env_state, begin(params, pstate, env_state), slot.episode, alive)
        waited = Slot(slot.env_state, work, slot.episode, alive)
        return jax.tree.map(lambda a, b: jnp.where(act, a, b), acted, waited), entry

    def run(params, keys):
        n = keys.shape[0]
        s = n if slots is None else min(slots, n)
        # List scheduling: while episodes wait, all S rows work, so the last episode starts
        # by tick (N - 1) · per_episode / S and ends at most per_episode ticks later.
        # An episode that waits for an env slot is served within S ticks (round robin).
        per_ep = per_episode + (t_max * s if env_slots is not None and env_slots < s else 0)
        max_ticks = per_ep + (0 if s == n else (n - 1) * per_ep // s)
        init_all = jax.vmap(init_slot, in_axes=(None, 0, 0))
        rows_all = jax.vmap(lambda w: step_lib.row(spec, w, flat=True))
        advance_all = jax.vmap(lambda w, x, t, x0: step_lib.advance(spec, params, w, x, t, x0))
        finish_all = jax.vmap(lambda w: step_lib.finish(spec, params, w))
        settle_all = jax.vmap(settle, in_axes=(None,) + (0,) * 7)
        step_all = jax.vmap(env.step)
        p = s if env_slots is None else min(env_slots, s)
        # Network widths: S, S/2, S/4, ... down to min_rows (one compiled call each).
        widths = [s]
        while min_rows is not None and widths[-1] // 2 >= max(min_rows, 1):
            widths.append(widths[-1] // 2)

        def network(x, t, need, kl):
            """τ⁰ estimates [S, H, D] of the rows x [S, H, D], t [S]; and the width run.

            Only rows with `need` matter: the narrowest width that holds them all runs, on
            those rows gathered to the front (the others get zeros). Rows with `kl` [S] are
            likelihood rows (the likelihood's model, `phases.model_x0`).
            """
            model_x0 = lambda x, t, kl: phases.model_x0(spec, params, x, t, kl)
            if len(widths) == 1:
                return model_x0(x, t, kl), jnp.int32(s)
            order = jnp.argsort(~need)  # needed rows first, in slot order
            count = need.sum()

            def narrow(w):
                idx = order[:w]
                out = model_x0(x[idx], t[idx], kl[idx])
                return jnp.zeros_like(x).at[idx].set(out)

            branches = [lambda: model_x0(x, t, kl)]
            branches += [lambda w=w: narrow(w) for w in widths[1:]]
            level = sum((count <= w).astype(jnp.int32) for w in widths[1:])
            return jax.lax.switch(level, branches), jnp.asarray(widths)[level]

        # Acting widths: P and P/2 (one compiled finish-step-observe call each). More
        # (P/4, P/8) ran no faster on the shipped hopper planner and doubled its compile.
        act_widths = [p] + ([p // 2] if p >= 2 else [])

        def act_envs(slots: Slot, work, want, log, ticks):
            """The done steps act: (slots [S], log [N, T, ...]), at most P of them.

            The acting slots (`want` [S]) are gathered to the front, in slot order, or with
            P < S round robin from slot (ticks mod S) on, so none waits forever; the
            narrowest of `act_widths` that holds them (at most P) runs `finish`, the env step
            and `settle` on those rows alone, and writes them back. Slots that do not act
            keep their env state and the `work` of this tick. Each row's math is the
            same whatever the width, so episodes do not depend on it.
            """
            # Every leaf as [S, K] rows (`_rows`), gathered and written back row-wise.
            waited = _rows(Slot(slots.env_state, work, slots.episode, slots.alive))
            rank = jnp.arange(s) if p == s else (jnp.arange(s) - ticks) % s
            order = jnp.argsort(jnp.where(want, rank, s + rank))  # acting slots first
            count = jnp.minimum(want.sum(), p)

            def acted(w):
                idx = order[:w]  # [W]
                take = want[idx]
                mine = _unflat(jax.tree.map(lambda a: a[idx], waited), slot_shapes, w)
                action, pstate, info = finish_all(mine.work)
                # Padding rows (not acting) are marked: host physics skips them.
                env_state = _unmark(step_all(_mark(mine.env_state, take), action))
                new, entry = settle_all(
                    params, mine, mine.work, take, action, pstate, info, env_state
                )
                out = jax.tree.map(lambda a, b: a.at[idx].set(b), waited, _rows(new))
                # Acted steps go to (episode, t); other rows get index N and are dropped.
                row = jnp.where(take, mine.episode, n)
                t = mine.work.state.t
                return out, jax.tree.map(lambda a, v: a.at[row, t].set(v, mode="drop"), log, entry)

            branches = [lambda: (waited, log)] + [lambda w=w: acted(w) for w in act_widths]
            # 0: nobody acts; else the narrowest width that holds `count` rows.
            level = jnp.where(
                count == 0, 0, 1 + sum((count <= w).astype(jnp.int32) for w in act_widths[1:])
            )
            slots, log = jax.lax.switch(level, branches)
            return _unflat(slots, slot_shapes), log

        def refill(slots, next_episode):
            """Free slots (in slot order) take the next episodes of the queue."""
            free = ~slots.alive
            episode = next_episode + jnp.cumsum(free) - 1  # [S]
            take = free & (episode < n)
            fresh = init_all(params, keys[jnp.minimum(episode, n - 1)], episode)
            pick = lambda m, a, b: jax.tree.map(lambda x, y: jnp.where(m, x, y), a, b)
            return jax.vmap(pick)(take, fresh, slots), next_episode + take.sum(dtype=jnp.int32)

        def cond(c: _Carry):
            return jnp.any(c.slots.alive) & (c.ticks < max_ticks)

        def body(c: _Carry):
            c = c._replace(slots=_unflat(c.slots, slot_shapes))
            work = c.slots.work
            row_x, row_t, kl_row = rows_all(work)  # [S, H·D], [S, 1], [S]
            row_x = row_x.reshape(s, 1, *spec_shape)  # [S, 1, H, D]
            in_kl = c.slots.alive & (work.phase == KL)
            in_den = c.slots.alive & (work.phase == DENOISE)
            busy = in_kl | in_den
            x0_hat, width = network(row_x[:, 0], row_t[:, 0], busy, kl_row)
            work = advance_all(work, row_x, row_t, x0_hat[:, None])
            # Done steps act; those that get no env slot stay done and act on a later tick.
            want = c.slots.alive & (work.phase == DONE)
            slots, log = act_envs(c.slots, work, want, c.log, c.ticks)
            # Refill only on ticks where a slot is free and episodes wait (batch-level cond).
            next_episode = c.next_episode
            if s < n:
                slots, next_episode = jax.lax.cond(
                    jnp.any(~slots.alive) & (next_episode < n),
                    refill,
                    lambda sl, ne: (sl, ne),
                    slots,
                    next_episode,
                )
            # Forwards of the rows that did useful work.
            needed = c.needed + kl_passes * in_kl.sum(dtype=jnp.int32)
            needed = needed + passes * in_den.sum(dtype=jnp.int32)
            executed = c.executed + width
            return _Carry(_flat(slots), log, next_episode, c.ticks + 1, needed, executed)

        first = init_all(params, keys[:s], jnp.arange(s, dtype=jnp.int32))
        spec_shape = first.work.update.x.shape[2:]  # (H, D)
        slot_shapes = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), first)
        log = _empty_log(env, planner, params, keys[0], t_max, goal_fn, n)
        carry = _Carry(_flat(first), log, jnp.int32(s), *(jnp.int32(0),) * 3)
        c = jax.lax.while_loop(cond, body, carry)
        stats = ScheduleStats(
            ticks=c.ticks,
            rows_needed=c.needed,
            rows_executed=c.executed * passes,
            episodes_started=c.next_episode,
        )
        return c.log, stats

    return jax.jit(run)


# `make_scheduler`'s keyword options that `make_runner` (and `config.eval`) pass through.
OPTIONS = ("slots", "env_slots", "min_rows")


def make_runner(env, planner, episode_length, goal_fn=None, options=None):
    """`rollout.make_runner` for mode "scheduler": a jitted `runner(params, keys [B]) ->
    EpisodeLog [B, T, ...]` that runs the B episodes through `make_scheduler`.

    `options`: a mapping of `make_scheduler`'s `slots`, `env_slots`, `min_rows` (default:
    all B in flight, every slot steps, full-width ticks). On a GPU this is the fast batched
    runner (`vmap` pays for every branch at every step); on a CPU, `env_slots` and
    `min_rows` make it so (README, batched evaluation).

    Raises:
      ValueError: an unknown option (the message lists the known ones).
    """
    options = dict(options or {})
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"Unknown scheduler options {unknown}; expected {', '.join(OPTIONS)}.")
    run = make_scheduler(env, planner, episode_length, goal_fn, **options)
    return jax.jit(lambda params, keys: run(params, keys)[0])


def _flat(tree):
    """Every array leaf of `tree` as one flat 1-D array (the while_loop carry's layout).

    XLA:CPU vectorizes an elementwise loop along its output's minor dimension only, and a
    slot's plans are [.., H, D] with D the state size (11 for hopper). Carried flat, the
    fusions that write them (the reverse step with its normal draw, the starts, the
    selects) run over long vectors; the values are the same, only the layout differs.
    """
    return jax.tree.map(lambda a: a.reshape(-1), tree)


def _mark(env_state, active):
    """`env_state` with `enums.PHYSICS_ACTIVE` = active [W] in its info (brax States)."""
    info = getattr(env_state, "info", None)
    if not isinstance(info, dict):
        return env_state
    return env_state.replace(info={**info, PHYSICS_ACTIVE: active})


def _unmark(env_state):
    """`env_state` without the `_mark` key, so its structure is the slots' again."""
    info = getattr(env_state, "info", None)
    if not isinstance(info, dict) or PHYSICS_ACTIVE not in info:
        return env_state
    return env_state.replace(info={k: v for k, v in info.items() if k != PHYSICS_ACTIVE})


def _rows(tree):
    """Every array leaf of `tree` [R, ...] as [R, K] rows (K the product of the rest)."""
    return jax.tree.map(lambda a: a.reshape(a.shape[0], math.prod(a.shape[1:])), tree)


def _unflat(tree, like, lead=None):
    """`_flat` / `_rows`' inverse: the leaves of `tree` reshaped as those of `like` (the
    same structure; shapes or arrays), with the leading axis `lead` if given."""
    shape = lambda b: b.shape if lead is None else (lead, *b.shape[1:])
    return jax.tree.map(lambda a, b: a.reshape(shape(b)), tree, like)


def _empty_log(env, planner, params, key, t_max, goal_fn, n):
    """A zero EpisodeLog [N, T, ...] with the shapes the single-episode runner produces."""
    episode_fn = rollout.make_episode_fn(env, planner, t_max, goal_fn)
    shapes = jax.eval_shape(episode_fn, params, key)
    return jax.tree.map(lambda s: jnp.zeros((n, *s.shape), s.dtype), shapes)
