"""The planner step, written once: a phase machine over `plan_state.StepWork`.

A step is observe → likelihood levels → decide → reverse steps → finish:

1. `begin`: observe; with a likelihood check due (`Observed.check`) the step is in phase
   `KL`, else it decides at once (L_t NaN);
2. `KL`: one network row per likelihood level (`kl_row`, `take_kl`); after the last
   level it decides (`conclude`) from L_t = the mean level KL;
3. the decision: KEEP → `DONE`; an update → `prepare` sets up its start → `DENOISE`;
4. `DENOISE`: one network row per reverse step (`denoise_row`, `take_denoise`) until
   none are left → `DONE`;
5. `finish`: the action, the next `PlannerState` and the `StepInfo`.

`run` runs a step to completion for one environment (what `planner.step` is): the
likelihood levels as one batched forward under a `lax.cond`, and the update in a
`lax.switch` over the method's branches, so only the branch taken costs. The batched
scheduler ticks the same machine one unit at a time (`row`, `advance`), many episodes per
network call. The per-phase math is `rdm_jax.phases`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax import phases
from rdm_jax import replan as rp
from rdm_jax import schedule as schedule_lib
from rdm_jax.enums import StepPhase
from rdm_jax.plan_spec import PlannerSpec
from rdm_jax.plan_state import Observed, PlannerState, ReplanStart, StepInfo, StepWork, step_index

KL, DENOISE, DONE = (int(p) for p in (StepPhase.KL, StepPhase.DENOISE, StepPhase.DONE))


def _where(pred: jax.Array, a, b):
    """The pytree a where pred ([] bool) else b, leaf by leaf."""
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _select_by(decision: jax.Array, kinds, values):
    """values[i] where decision == kinds[i] (the first as default)."""
    out = values[0]
    for k, v in zip(kinds[1:], values[1:], strict=True):
        out = jnp.where(decision == int(k), v, out)
    return out


def _no_update(spec: PlannerSpec, ob: Observed) -> ReplanStart:
    """A placeholder update of the right shapes (no steps), before one is prepared."""
    h, d = spec.horizon, spec.model.config.transition_dim
    zeros = jnp.zeros((1, h, d), jnp.float32)
    table = jnp.zeros_like(spec.arrays.tables[int(rp.Decision.SCRATCH)])
    inpaint = schedule_lib.Inpaint(values=zeros, mask=jnp.zeros((1, h, d), bool))
    return ReplanStart(
        zeros, jnp.int32(0), inpaint, ob.plan_key, jnp.int32(0), table, phases.history(spec)
    )


def with_decision(spec: PlannerSpec, work: StepWork, kl: jax.Array, decision) -> StepWork:
    """The step after its decision: `DONE` after KEEP, else `DENOISE` (update unprepared)."""
    keep = decision == int(rp.Decision.KEEP)
    phase = jnp.where(keep, DONE, DENOISE).astype(jnp.int32)
    return work._replace(kl=kl, decision=jnp.asarray(decision, jnp.int32), phase=phase)


def prepare(spec: PlannerSpec, work: StepWork, kinds=None) -> StepWork:
    """Sets up the decided update's start (`phases.start`) for the reverse steps.

    Args:
      kinds: the updates the decision may be (default: the method's, `spec.updates`); each
        one's start is computed and the decided one's kept. A single kind computes only it.
    """
    kinds = spec.updates if kinds is None else tuple(kinds)
    if not kinds:
        return work
    starts = [phases.start(spec, k, work.state, work.ob) for k in kinds]
    rs = jax.tree.map(lambda *xs: _select_by(work.decision, kinds, xs), *starts)
    return work._replace(update=rs)


def begin(spec: PlannerSpec, params, state: PlannerState, ob: Observed, kinds=None) -> StepWork:
    """A step from its observation: in phase `KL` if a check is due, else decided.

    `kinds`: the updates whose starts `prepare` sets up for a decision made here (default
    the method's; () leaves the update unprepared, for a caller that prepares it).
    """
    nan = jnp.float32(jnp.nan)
    work = StepWork(
        state=state,
        ob=ob,
        phase=jnp.int32(KL),
        kl_j=jnp.int32(0),
        kl_acc=jnp.float32(0),
        kl=nan,
        decision=jnp.int32(rp.Decision.KEEP),
        update=_no_update(spec, ob),
    )
    direct = prepare(
        spec, with_decision(spec, work, nan, phases.decide(spec, params, state, ob, nan)), kinds
    )
    return _where(ob.check, work._replace(update=direct.update), direct)


def conclude(spec: PlannerSpec, params, work: StepWork, kinds=None) -> StepWork:
    """The decision after a finished check (L_t = the mean of the levels' KLs)."""
    kl = phases.mean_kl(spec, work.kl_acc)
    decision = phases.decide(spec, params, work.state, work.ob, kl)
    return prepare(spec, with_decision(spec, work, kl, decision), kinds)


def kl_row(spec: PlannerSpec, work: StepWork) -> tuple[jax.Array, jax.Array]:
    """The network row of the next likelihood level: (x [1, H, D], t [1])."""
    j = jnp.minimum(work.kl_j, spec.n_levels - 1)
    return phases.kl_input(spec, work.ob, j)


def take_kl(
    spec: PlannerSpec, params, work: StepWork, x: jax.Array, t: jax.Array, x0_hat, kinds=None
):
    """Adds the KLs of likelihood rows x [R, H, D] at t [R] (the next R levels) from the
    network's τ⁰ estimates x0_hat [R, H, D]; after the last level the step decides."""
    kl_acc = work.kl_acc + phases.kl_value(spec, work.ob, x, t, x0_hat).sum()
    work = work._replace(kl_acc=kl_acc, kl_j=work.kl_j + x.shape[0])
    return _where(work.kl_j == spec.n_levels, conclude(spec, params, work, kinds), work)


def denoise_row(work: StepWork) -> tuple[jax.Array, jax.Array]:
    """The network row of the next reverse step: (x [1, H, D], t [1])."""
    return work.update.x, step_index(work.update.steps, work.update.n)[None]


def take_denoise(spec: PlannerSpec, work: StepWork, x0_hat: jax.Array) -> StepWork:
    """One reverse step from the network's τ⁰ estimate x0_hat [1, H, D] of `denoise_row`."""
    rs = work.update
    n = rs.n - 1
    x = phases.reverse(spec, rs, x0_hat, rs.x, rs.n)
    phase = jnp.where(n == 0, DONE, DENOISE).astype(jnp.int32)
    x0_last = x0_hat if spec.config.sampler.multistep else rs.x0_last
    return work._replace(update=rs._replace(x=x, n=n, x0_last=x0_last), phase=phase)


def row(
    spec: PlannerSpec, work: StepWork, flat: bool = False
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """This step's next network row: (x [1, H, D], t [1], a likelihood row [] bool).

    A likelihood level in phase `KL`, else a reverse step (meaningful in `DENOISE` only).
    `flat`: x comes as [H·D], the same values. XLA:CPU vectorizes a fused loop along its
    output's minor dimension only, so a batch of rows selected flat runs over H·D-long
    vectors instead of D-long ones (the likelihood row's noise draw is fused in).
    """
    x, t = denoise_row(work)
    shape = (-1,) if flat else x.shape
    x = x.reshape(shape)
    in_kl = work.phase == KL
    if spec.n_levels:
        xk, tk = kl_row(spec, work)
        x, t = jnp.where(in_kl, xk.reshape(shape), x), jnp.where(in_kl, tk, t)
    return x, t, in_kl


def advance(spec: PlannerSpec, params, work: StepWork, x, t, x0_hat) -> StepWork:
    """One unit of work: consumes x0_hat [1, H, D], the τ⁰ estimate of `row(work)`'s
    (x [1, H, D], t [1]): a likelihood level in `KL`, a reverse step in `DENOISE`
    (`take_denoise`); a `DONE` step is unchanged."""
    in_kl, in_den = work.phase == KL, work.phase == DENOISE
    out = _where(in_den, take_denoise(spec, work, x0_hat), work)
    if not spec.n_levels:
        return out
    # `take_kl` for one row, masked to the steps in `KL` (this form, not `take_kl` under a
    # select, keeps the rounding of the level sums that the fused XLA code had).
    level = phases.kl_value(spec, work.ob, x, t, x0_hat)[0]
    out = out._replace(
        kl_acc=work.kl_acc + jnp.where(in_kl, level, 0.0),
        kl_j=work.kl_j + in_kl.astype(jnp.int32),
    )
    return _where(in_kl & (out.kl_j == spec.n_levels), conclude(spec, params, out), out)


def finish(spec: PlannerSpec, params, work: StepWork):
    """A `DONE` step's (action [act_dim], next PlannerState, StepInfo)."""
    keep = work.decision == int(rp.Decision.KEEP)
    plan = jnp.where(keep, work.ob.plan, work.update.x[0])
    index = jnp.where(keep, work.state.index, work.update.index)
    return phases.finish(spec, params, work.state, work.ob, work.kl, work.decision, plan, index)


def check(spec: PlannerSpec, params, work: StepWork, kinds=None) -> StepWork:
    """All likelihood levels of a `KL` step as one batched forward, then the decision."""
    levels = jnp.arange(spec.n_levels)
    xs, ts = jax.vmap(lambda j: phases.kl_input(spec, work.ob, j))(levels)  # [K, 1, H, D]
    xs, ts = xs[:, 0], ts[:, 0]
    x0 = phases.model_x0(spec, params, xs, ts, kl=True)
    return take_kl(spec, params, work, xs, ts, x0, kinds)


def denoise(spec: PlannerSpec, params, work: StepWork) -> StepWork:
    """All reverse steps of a `DENOISE` step's update (`update.n` of them)."""

    def body(_, w: StepWork) -> StepWork:
        x, t = denoise_row(w)
        return take_denoise(spec, w, phases.model_x0(spec, params, x, t))

    return jax.lax.fori_loop(0, work.update.n, body, work)


def run(
    spec: PlannerSpec, params, state: PlannerState, obs: jax.Array, goal: jax.Array | None = None
) -> tuple[jax.Array, PlannerState, StepInfo]:
    """One whole planner step for one environment: (action [act_dim], state, StepInfo).

    Args:
      params: a `model.PlannerParams` (its optional `knobs`: traced thresholds/intervals).
      state: the `PlannerState`; obs: [obs_dim] observation; goal: [obs_dim] or None.
    """
    ob = phases.observe(spec, params, state, obs, goal)
    work = begin(spec, params, state, ob, kinds=())
    if spec.config.uses_likelihood:
        work = jax.lax.cond(
            work.phase == KL, lambda: check(spec, params, work, kinds=()), lambda: work
        )
    branches = spec.config.branches
    branch_of = np.zeros(len(rp.Decision), np.int32)
    for i, b in enumerate(branches):
        branch_of[int(b)] = i

    def update(kind):
        return lambda w: denoise(spec, params, prepare(spec, w, (kind,)))

    fns = [(lambda w: w) if b == rp.Decision.KEEP else update(b) for b in branches]
    work = jax.lax.switch(jnp.asarray(branch_of)[work.decision], fns, work)
    return finish(spec, params, work)


def context_likelihood(
    spec: PlannerSpec,
    params,
    state: PlannerState,
    obs: jax.Array,
    goal: jax.Array | None = None,
    context=None,
) -> jax.Array:
    """[] L_t a check of `context` would compute for `state`'s plan at obs [obs_dim].

    As the step's own check (`phases.likelihood`, the step's likelihood key) of the plan
    `context` names (default `config.kl_context`), for any method and whatever the
    periodic-scratch rule: NaN only where no check is possible (no plan yet, or the plan
    has no next state). `params.knobs` are not read.
    """
    ob = phases.observe(spec, params, state, obs, goal)
    ob = ob._replace(scored=phases.scored_plan(spec, ob.plan, state.index, ob.s, context))
    return jax.lax.cond(
        state.has_plan & ~ob.exhausted,
        lambda: phases.likelihood(spec, params, ob),
        lambda: jnp.float32(jnp.nan),
    )
