"""A batched scheduler: S episode slots, one useful denoiser row per slot per tick.

`vmap` over whole episodes makes every episode pay for every replan branch at every step
(DESIGN.md §4). Here each episode is a small state machine and a *tick* is one batched
network call of S rows (2S with guidance) in which every episode in flight advances by one
unit of its own work:

* `KL`: one level j of its likelihood check (|I| ticks per check);
* `DENOISE`: one reverse step of the plan update it decided on (n ticks per update);
* `IDLE`: nothing to compute this tick (a non-likelihood method keeping its plan); its
  row is wasted;
* `ACT`: its step is decided but no env slot was free this tick (see `env_slots`); it
  acts on a later tick with the step it stored, its row wasted meanwhile.

When an episode's check ends in "keep", or its update finishes, it acts and steps its env
in the same tick, observes, and sets up its next work; the step is written straight into
the output log at (episode, t). The per-episode math and keys are those of `planner.step`
(same `PlannerCore` pieces), so for the same episode keys the episodes equal the
single-episode runner's up to float rounding of differently shaped batches, whichever
slot and tick they run in.

Continuous batching (refill). A run lasts as long as its slowest episode (a scratch plan
is ~N ticks, a kept step ~|I|), and slots whose episode has ended (died or reached T)
still occupy rows. With N episodes and S < N slots, an ended episode's slot is refilled
with the next not-yet-started episode (keys in order), so every row does useful work
until the queue is empty and only the last wave's tail is wasted. The refill (env reset,
planner init, observe, first decision) runs under a batch-level `lax.cond` on "some slot
is free and the queue is not empty", inside the same jitted `while_loop`.

Env slots. MJX physics does not get cheaper per env with the batch on a CPU, and the
physics of all S envs would run on every tick in which any episode acts (vmap computes
every row), although an RDM episode acts once per |I| + n ticks. With `env_slots = P < S`,
each tick steps at most P acting episodes, gathered into a P-row physics call (round robin
over slots, so none waits forever); the others wait in `ACT`.

Narrow ticks. The last wave's tail, and ticks where episodes wait, need fewer than S rows;
with `min_rows`, such a tick gathers the needed rows to the front and runs the network on
S/2, S/4, ... of them (the narrowest that holds them; one compiled network call per width).

Accounting: rows needed = alive episodes in KL/DENOISE; rows executed = the rows the
network ran (S a tick, fewer in narrowed ticks). Both are reported as per-sample forwards
(× passes for guidance). With `ReplanConfig.kl_guidance` off, a likelihood row needs one
pass (the conditional one) though the tick's guided forward runs both for every row.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rdm_jax import diffusion as diff
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import rollout
from rdm_jax.enums import Condition, SchedulerPhase

# The slot phases as the int32 values the traced slot state holds.
KL, DENOISE, IDLE, ACT = (int(SchedulerPhase[n]) for n in ("KL", "DENOISE", "IDLE", "ACT"))


class Slot(NamedTuple):
    """One episode in flight (a leading [S] axis under the scheduler's vmap)."""

    env_state: Any
    pstate: planner_lib.PlannerState
    ob: planner_lib.Observed
    episode: jax.Array  # int32 index of the episode (into keys and the output log)
    alive: jax.Array  # bool
    phase: jax.Array  # int32 `enums.SchedulerPhase` (KL / DENOISE / IDLE / ACT)
    kl_j: jax.Array  # int32 next likelihood level
    kl_acc: jax.Array  # float32 sum of level KLs
    kl: jax.Array  # float32 L_t of the current step
    decision: jax.Array  # int32 decision of the current step
    x: jax.Array  # [1, H, D] denoising iterate (inpainted, as `core.start` returns it)
    remaining: jax.Array  # int32 reverse steps left
    inpaint: diff.Inpaint
    loop_key: jax.Array
    new_index: jax.Array  # int32 plan index once the update is done
    steps: jax.Array  # [L] int32 network indices of the update's steps (`ReplanStart.steps`)
    pending: Any  # (action, PlannerState, StepInfo) of a decided step waiting in ACT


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
    few episodes need a row (the last wave's tail, episodes waiting in ACT or IDLE), the
    network runs on the narrowest of S, S/2, S/4, ... >= min_rows that holds them (one
    compiled network call per width); None: always S rows.
    """
    if slots is not None and slots < 1:
        raise ValueError(f"slots must be >= 1 or None; got {slots}.")
    if env_slots is not None and env_slots < 1:
        raise ValueError(f"env_slots must be >= 1 or None; got {env_slots}.")
    if min_rows is not None and min_rows < 1:
        raise ValueError(f"min_rows must be >= 1 or None; got {min_rows}.")
    core = planner.core
    config = planner.replan_config
    mc = planner.model.config
    n_levels = len(config.kl_steps)
    updates = [b for b in config.branches if b != rp.Decision.KEEP]
    passes = 2 if (mc.condition == Condition.RETURNS and config.guidance_w is not None) else 1
    kl_passes = planner.kl_forwards // n_levels if n_levels else 0  # per likelihood row
    t_max = episode_length
    # Worst case per env step: a full likelihood check, the largest update, one idle tick.
    longest = max(config.update_steps(k) for k in rp.Decision)
    per_episode = t_max * (n_levels + longest + 1)

    def goal_of(env_state):
        return goal_fn(env_state) if goal_fn is not None else None

    def plan_work(slot_fields, pstate, ob, kl, decision):
        """Sets up what follows a decision: an update (DENOISE) or acting next tick (IDLE)."""
        starts = [core.start(k, pstate, ob) for k in updates]
        pick = lambda *xs: _select_by(decision, [int(k) for k in updates], xs)
        rs = jax.tree.map(pick, *starts)
        keep = decision == int(rp.Decision.KEEP)
        return dict(
            slot_fields,
            phase=jnp.where(keep, IDLE, DENOISE).astype(jnp.int32),
            kl=kl,
            decision=decision,
            x=rs.x,
            remaining=rs.n,
            inpaint=rs.inpaint,
            loop_key=rs.loop_key,
            new_index=rs.index,
            steps=rs.steps,
        )

    def after_observe(params, fields, pstate, ob):
        """Either start the likelihood check, or decide right away (no check this step)."""
        nan = jnp.float32(jnp.nan)
        direct = plan_work(fields, pstate, ob, nan, core.decide(params, pstate, ob, nan))
        check = dict(direct, phase=jnp.int32(KL), kl_j=jnp.int32(0), kl_acc=jnp.float32(0))
        return jax.tree.map(lambda a, b: jnp.where(ob.check, a, b), check, direct)

    def init_slot(params, key, episode):
        """Episode `episode` (int32) from its key, set up for its first tick."""
        env_key, plan_key = jax.random.split(key)
        env_state = env.reset(env_key)
        pstate = planner.init(plan_key)
        ob = core.observe(params, pstate, env_state.obs, goal_of(env_state))
        nan = jnp.float32(jnp.nan)
        shapes = jax.eval_shape(
            core.finish, params, pstate, ob, nan, jnp.int32(0), ob.plan, pstate.index
        )
        fields = dict(
            env_state=env_state,
            pstate=pstate,
            ob=ob,
            episode=jnp.asarray(episode, jnp.int32),
            alive=jnp.ones((), bool),
            kl_j=jnp.int32(0),
            kl_acc=jnp.float32(0),
            pending=jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes),
        )
        return Slot(**after_observe(params, fields, pstate, ob))

    def row(slot: Slot):
        """This episode's network row: a likelihood level or a reverse step ([1, H, D], [1])."""
        j = jnp.minimum(slot.kl_j, n_levels - 1)
        xk, tk = core.kl_input(slot.ob, j) if n_levels else (slot.x, jnp.zeros((1,), jnp.int32))
        t_den = planner_lib.step_index(slot.steps, slot.remaining)
        in_kl = slot.phase == KL
        return jnp.where(in_kl, xk, slot.x), jnp.where(in_kl, tk, t_den[None])

    def think(params, slot: Slot, row_x, row_t, x0_hat):
        """Consumes the network's τ⁰ estimate x0_hat [1, H, D] of the row; maybe acts."""
        in_kl = slot.phase == KL
        level_kl = core.kl_value(slot.ob, row_x, row_t, x0_hat)[0]
        kl_acc = slot.kl_acc + jnp.where(in_kl, level_kl, 0.0)
        kl_j = slot.kl_j + in_kl.astype(jnp.int32)
        in_den = slot.phase == DENOISE
        update = planner_lib.ReplanStart(
            slot.x, slot.remaining, slot.inpaint, slot.loop_key, slot.new_index, slot.steps
        )
        x_new = core.reverse(update, x0_hat, slot.x, slot.remaining)
        remaining = slot.remaining - in_den.astype(jnp.int32)
        fields = slot._asdict()
        fields.update(kl_acc=kl_acc, kl_j=kl_j, x=jnp.where(in_den, x_new, slot.x))
        fields.update(remaining=remaining)
        # A finished likelihood check decides.
        kl_done = in_kl & (kl_j == n_levels)
        kl = kl_acc / max(n_levels, 1)
        decision = core.decide(params, slot.pstate, slot.ob, kl)
        decided = plan_work(fields, slot.pstate, slot.ob, kl, decision)
        fields = jax.tree.map(lambda a, b: jnp.where(kl_done, a, b), decided, fields)
        # Act: after "keep" (now or from IDLE) or a finished update.
        keep_now = kl_done & (fields["decision"] == int(rp.Decision.KEEP))
        den_done = in_den & (remaining == 0)
        act = slot.alive & (keep_now | den_done | (slot.phase == IDLE))
        use_new = den_done
        plan_now = jnp.where(use_new, fields["x"][0], slot.ob.plan)
        index_now = jnp.where(use_new, fields["new_index"], slot.pstate.index)
        done = core.finish(
            params, slot.pstate, slot.ob, fields["kl"], fields["decision"], plan_now, index_now
        )
        # A step stored while waiting for an env slot acts now, as it was decided.
        in_act = slot.phase == ACT
        done = jax.tree.map(lambda a, b: jnp.where(in_act, a, b), slot.pending, done)
        act = act | (slot.alive & in_act)
        return fields, act, *done

    def settle(params, slot: Slot, fields, act, action, pstate, info, env_state):
        """Observes after an acted step and sets up the next work; returns (Slot, log entry)."""
        t = slot.pstate.t
        entry = rollout.step_log(
            slot.ob.obs, action, env_state.reward, env_state.done, jnp.ones((), bool), info
        )
        alive = slot.alive & ~(act & ((env_state.done > 0) | (t + 1 >= t_max)))
        ob = core.observe(params, pstate, env_state.obs, goal_of(env_state))
        acted = dict(fields, env_state=env_state, pstate=pstate, ob=ob, alive=alive)
        acted = after_observe(params, acted, pstate, ob)
        fields = dict(fields, alive=alive)
        return Slot(**jax.tree.map(lambda a, b: jnp.where(act, a, b), acted, fields)), entry

    def run(params, keys):
        n = keys.shape[0]
        s = n if slots is None else min(slots, n)
        # List scheduling: while episodes wait, all S rows work, so the last episode starts
        # by tick (N - 1) · per_episode / S and ends at most per_episode ticks later.
        # An episode that waits for an env slot is served within S ticks (round robin).
        per_ep = per_episode + (t_max * s if env_slots is not None and env_slots < s else 0)
        max_ticks = per_ep + (0 if s == n else (n - 1) * per_ep // s)
        init_all = jax.vmap(init_slot, in_axes=(None, 0, 0))
        rows_all = jax.vmap(row)
        think_all = jax.vmap(think, in_axes=(None, 0, 0, 0, 0))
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
            likelihood rows (the likelihood's model, `core.model_x0`).
            """
            if len(widths) == 1:
                return core.model_x0(params, x, t, kl), jnp.int32(s)
            order = jnp.argsort(~need)  # needed rows first, in slot order
            count = need.sum()

            def narrow(w):
                idx = order[:w]
                out = core.model_x0(params, x[idx], t[idx], kl[idx])
                return jnp.zeros_like(x).at[idx].set(out)

            branches = [lambda: core.model_x0(params, x, t, kl)]
            branches += [lambda w=w: narrow(w) for w in widths[1:]]
            level = sum((count <= w).astype(jnp.int32) for w in widths[1:])
            return jax.lax.switch(level, branches), jnp.asarray(widths)[level]

        def step_envs(env_state, action, act, ticks):
            """(acted [S], env states): the acting episodes' envs step, at most P of them."""
            if p == s:  # Envs step only on ticks where some episode acts (batch-level cond).
                return act, jax.lax.cond(
                    jnp.any(act), lambda: step_all(env_state, action), lambda: env_state
                )
            # Round robin: acting slots from (ticks mod S) on come first, the rest after.
            rank = (jnp.arange(s) - ticks) % s
            idx = jnp.argsort(jnp.where(act, rank, s + rank))[:p]  # [P]
            take = act[idx]
            acted = jnp.zeros_like(act).at[idx].set(take)

            def stepped():
                new = step_all(jax.tree.map(lambda a: a[idx], env_state), action[idx])
                put = lambda a, b: a.at[idx].set(jnp.where(_rows(take, b), b, a[idx]))
                return jax.tree.map(put, env_state, new)

            return acted, jax.lax.cond(jnp.any(act), stepped, lambda: env_state)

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
            row_x, row_t = rows_all(c.slots)  # [S, 1, H, D], [S, 1]
            in_kl = c.slots.alive & (c.slots.phase == KL)
            in_den = c.slots.alive & (c.slots.phase == DENOISE)
            busy = in_kl | in_den
            x0_hat, width = network(row_x[:, 0], row_t[:, 0], busy, c.slots.phase == KL)
            fields, want, action, pstate, info = think_all(
                params, c.slots, row_x, row_t, x0_hat[:, None]
            )
            act, env_state = step_envs(c.slots.env_state, action, want, c.ticks)
            # Episodes that got no env slot keep their decided step and wait in ACT.
            wait = want & ~act
            fields = dict(
                fields,
                phase=jnp.where(wait, ACT, fields["phase"]).astype(jnp.int32),
                pending=jax.tree.map(
                    lambda new, old: jnp.where(_rows(wait, new), new, old),
                    (action, pstate, info),
                    fields["pending"],
                ),
            )
            slots, entry = settle_all(params, c.slots, fields, act, action, pstate, info, env_state)
            # Acted steps go to (episode, t); other rows get index N and are dropped.
            row = jnp.where(act, c.slots.episode, n)
            t = c.slots.pstate.t
            log = jax.tree.map(lambda a, v: a.at[row, t].set(v, mode="drop"), c.log, entry)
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
            return _Carry(slots, log, next_episode, c.ticks + 1, needed, executed)

        first = init_all(params, keys[:s], jnp.arange(s, dtype=jnp.int32))
        log = _empty_log(env, planner, params, keys[0], t_max, goal_fn, n)
        c = jax.lax.while_loop(cond, body, _Carry(first, log, jnp.int32(s), *(jnp.int32(0),) * 3))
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


def _rows(mask, a):
    """`mask` [S] reshaped to broadcast against `a` [S, ...]."""
    return mask.reshape(mask.shape + (1,) * (a.ndim - 1))


def _select_by(decision, kinds, values):
    """values[i] where decision == kinds[i] (the first as default)."""
    out = values[0]
    for k, v in zip(kinds[1:], values[1:], strict=True):
        out = jnp.where(decision == k, v, out)
    return out


def _empty_log(env, planner, params, key, t_max, goal_fn, n):
    """A zero EpisodeLog [N, T, ...] with the shapes the single-episode runner produces."""
    episode_fn = rollout.make_episode_fn(env, planner, t_max, goal_fn)
    shapes = jax.eval_shape(episode_fn, params, key)
    return jax.tree.map(lambda s: jnp.zeros((n, *s.shape), s.dtype), shapes)
