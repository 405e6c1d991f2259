"""The phase machine of a planner step (`rdm_jax.step`), ticked one unit at a time.

The oracle planner of toys.py: a step ticked one network row at a time (`row`, a
one-row `model_x0`, `advance`) must visit the phases in order (KL levels, then the
update's reverse steps) and finish as `planner.step` does.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toys import KL_STEPS, X_STAR, H, P, make

from rdm_jax import likelihood, phases
from rdm_jax import replan as rp
from rdm_jax import step as step_lib
from rdm_jax.enums import StepPhase


def _ticked(planner, state, obs):
    """The step run one unit at a time; returns (action, state, info, phases visited)."""
    spec = planner.spec
    ob = phases.observe(spec, P, state, obs, None)
    work = step_lib.begin(spec, P, state, ob)
    visited = []
    for _ in range(len(KL_STEPS) + 20):
        if int(work.phase) == StepPhase.DONE:
            break
        visited.append(int(work.phase))
        x, t, kl_row = step_lib.row(spec, work)
        x0 = phases.model_x0(spec, P, x, t, kl_row[None])
        work = step_lib.advance(spec, P, work, x, t, x0)
    return (*step_lib.finish(spec, P, work), visited)


def _plan_state(planner, plan, index):
    state = planner.init(jax.random.PRNGKey(0))
    return state.replace(
        plan=plan,
        index=jnp.int32(index),
        has_plan=jnp.ones((), bool),
        since_scratch=jnp.int32(index),
        since_replan=jnp.int32(index),
    )


@pytest.mark.parametrize(
    "offset,want",
    [(0.0, rp.Decision.KEEP), (0.3, rp.Decision.FUTURE)],
    ids=["keep", "future"],
)
def test_ticked_step_equals_planner_step(offset, want):
    planner = make("rdm")
    state = _plan_state(planner, X_STAR, 3)
    obs = X_STAR[3] + offset
    action, new_state, info, visited = _ticked(planner, state, obs)
    ref_action, ref_state, ref_info = jax.jit(planner.step)(P, state, obs)
    assert int(info.decision) == int(ref_info.decision) == want
    n_updates = planner.spec.config.update_steps(want)
    # |I| likelihood levels, then the update's reverse steps, one unit per tick.
    assert visited == [StepPhase.KL] * len(KL_STEPS) + [StepPhase.DENOISE] * n_updates
    np.testing.assert_allclose(info.kl, ref_info.kl, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(action, ref_action, atol=1e-6)
    np.testing.assert_allclose(new_state.plan, ref_state.plan, atol=1e-6)
    for field in ("index", "since_replan", "forwards", "counts", "goal_index"):
        np.testing.assert_array_equal(getattr(new_state, field), getattr(ref_state, field))


def test_first_step_decides_without_a_check_and_plans_from_scratch():
    planner = make("rdm")
    state = planner.init(jax.random.PRNGKey(1))
    _, new_state, info, visited = _ticked(planner, state, X_STAR[0])
    assert visited == [StepPhase.DENOISE] * planner.spec.config.n_scratch
    assert int(info.decision) == rp.Decision.SCRATCH and np.isnan(info.kl)
    _, ref_state, _ = jax.jit(planner.step)(P, state, X_STAR[0])
    np.testing.assert_allclose(new_state.plan, ref_state.plan, atol=1e-6)


def test_context_likelihood_is_nan_without_a_next_state_and_ignores_the_method():
    rdm, dd = make("rdm"), make("dd")
    obs = X_STAR[3] + 0.1
    state = _plan_state(rdm, X_STAR, 3)
    ob = phases.observe(rdm.spec, P, state, obs, None)
    own = float(phases.likelihood(rdm.spec, P, ob))
    assert own > 0  # the deviation is visible
    # Any method's spec gives the same L_t (a check it would not make itself).
    got = step_lib.context_likelihood(dd.spec, P, state, obs, None, "observed_prefix")
    assert float(got) == pytest.approx(own, rel=1e-6)
    exhausted = state.replace(index=jnp.int32(H - 1))
    assert np.isnan(step_lib.context_likelihood(rdm.spec, P, exhausted, obs))
    assert np.isnan(step_lib.context_likelihood(rdm.spec, P, rdm.init(jax.random.PRNGKey(0)), obs))


def test_the_planners_check_is_plan_kl_of_the_scored_plan():
    # `phases.likelihood` (the step's check, one plan) and `likelihood.plan_kl` (any batch
    # of plans) compose the same pieces: `kl_level`'s noised levels, one `model_x0` forward,
    # `step_kl`. Given the check's key, inpainting and element weights, they agree.
    rdm = make("rdm")
    spec = rdm.spec
    state = _plan_state(rdm, X_STAR, 3)
    ob = phases.observe(spec, P, state, X_STAR[3] + 0.1, None)
    want = float(phases.likelihood(spec, P, ob))
    assert want > 0  # the deviation is visible, so agreement is not 0 == 0
    got = likelihood.plan_kl(
        spec.model.diffusion,
        P.denoiser,
        ob.kl_key,
        ob.scored[None],
        spec.config.kl_steps,
        cond=spec.arrays.cond,
        inpaint=phases.inpaint_for(spec, ob.scored, 0, ob.g, ob.goal_index),
        guidance_w=spec.config.guidance_w if spec.guided and spec.kl_guided else None,
        mask=~spec.arrays.cmask,
    )
    assert float(got.mean[0]) == pytest.approx(want, rel=1e-6)
    # A plan that differs gets another KL: the comparison can fail.
    other = likelihood.plan_kl(
        spec.model.diffusion, P.denoiser, ob.kl_key, ob.scored[None] + 0.2, spec.config.kl_steps
    )
    assert float(other.mean[0]) != pytest.approx(want, rel=1e-3)


def test_a_flat_row_holds_the_same_values():
    """`row(flat=True)` (the scheduler's layout) is `row`'s x as [H·D], in both phases."""
    planner = make("rdm")
    spec = planner.spec
    state = _plan_state(planner, X_STAR, 3)
    ob = phases.observe(spec, P, state, X_STAR[3] + 0.3, None)
    work = step_lib.begin(spec, P, state, ob)
    assert int(work.phase) == StepPhase.KL
    for phase in (StepPhase.KL, StepPhase.DENOISE):
        w = work._replace(phase=jnp.int32(phase))
        x, t, kl = jax.jit(lambda w: step_lib.row(spec, w))(w)
        xf, tf, klf = jax.jit(lambda w: step_lib.row(spec, w, flat=True))(w)
        assert x.shape == (1, H, X_STAR.shape[-1]) and xf.shape == (x.size,)
        np.testing.assert_array_equal(np.asarray(xf), np.asarray(x).reshape(-1))
        np.testing.assert_array_equal(np.asarray(tf), np.asarray(t))
        assert bool(klf) == bool(kl) == (phase == StepPhase.KL)
