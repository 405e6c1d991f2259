"""Where the time of one closed-loop episode goes, at batch 1 (not a test).

Times each piece of the loop of a trained locomotion planner as its own compiled program,
run `--inner` times inside one `lax.fori_loop` so that dispatch is amortized (median of
`--repeats` calls, per iteration):

- `physics`: one `env.step` of the MJX env (gym settings unless `--physics`);
- `forward`: one guided τ⁰ estimate of one plan (`model_x0`, both guidance passes);
- `likelihood`: the likelihood check L_t over all levels of I (one batched forward);
- `scratch` / `future`: a plan from scratch (N_s steps) / a future-context repair (N_f);
- `step_keep`: one whole planner step that checks and keeps (observe, likelihood, decide,
  the switch's keep branch, inverse dynamics);
- then one whole episode of `--steps` steps with the calibrated thresholds (`lax.map`
  runner, as `experiments.evaluate` runs it), its decisions counted, and the time the
  pieces predict for it beside the time it took.

  python benchmarks/profile_closed_loop.py \
      --checkpoint=rdm_jax/checkpoints/hopper-medium-expert --steps=1000 \
      --json=results/benchmarks/closed_loop/hopper_cpu.json

Decisions per second = env steps of the episode / its wall seconds (after compile).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from planner_configs import device_info

import rdm_jax  # noqa: F401  (quiet start before mujoco.mjx is imported)
from experiments import from_config
from experiments.configs import locomotion
from rdm_jax import checkpoint as ckpt
from rdm_jax import evaluation, phases, provenance, rollout
from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp

_CHECKPOINT = flags.DEFINE_string(
    "checkpoint", "rdm_jax/checkpoints/hopper-medium-expert", "A trained locomotion planner."
)
_STEPS = flags.DEFINE_integer("steps", 1000, "Env steps of the timed episode.")
_METHOD = flags.DEFINE_enum("method", "rdm", ["rdm", "dd", "diffuser"], "Replanning method.")
_EPSILON = flags.DEFINE_float("epsilon", 0.0, "Random-action probability of the episode.")
_PHYSICS = flags.DEFINE_string("physics", None, "Env physics (default: the env's 'gym').")
_CALIBRATION = flags.DEFINE_enum(
    "calibration", "in_use", ["in_use", "fresh"], "How RDM's thresholds are calibrated."
)
_QUANTILES = flags.DEFINE_list("quantiles", ["0.5", "0.9"], "Future, scratch quantiles.")
_THRESHOLDS = flags.DEFINE_list(
    "thresholds", None, "RDM future, scratch thresholds (nats); skips the calibration."
)
_INNER = flags.DEFINE_integer("inner", 50, "Iterations of each piece inside one call.")
_REPEATS = flags.DEFINE_integer("repeats", 5, "Timed calls per piece (median reported).")
_SEED = flags.DEFINE_integer("seed", 100, "Seed of the timed episodes.")
_EPISODES = flags.DEFINE_integer("episodes", 1, "Timed episodes (keys fold_in(seed, i)).")
_MODE = flags.DEFINE_enum(
    "mode", "map", ["map", "vmap"], "Runner: one episode at a time (map) or all at once (vmap)."
)
_JSON = flags.DEFINE_string("json", None, "Write the profile to this JSON file.")


def _median_time(fn, *args) -> float:
    """Median wall seconds of `fn(*args)` over --repeats calls (after one warm-up call)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(_REPEATS.value):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _per_iteration(body, carry, n: int) -> tuple[float, float]:
    """(seconds per iteration of `body(i, c)` run n times in one fori_loop, compile s).

    Each body must depend on the loop index or its carry (fresh PRNG keys per iteration),
    or XLA hoists the loop-invariant work out of the loop and the time is not the piece's.
    """
    fn = jax.jit(lambda c: jax.lax.fori_loop(0, n, body, c))
    t0 = time.perf_counter()
    compiled = fn.lower(carry).compile()
    compile_s = time.perf_counter() - t0
    return _median_time(compiled, carry) / n, compile_s


def main(argv):
    del argv
    loaded = ckpt.load_checkpoint(_CHECKPOINT.value)
    mc = loaded.config
    config = locomotion.get_config()
    config.env_name = mc.env_name
    config.eval.epsilon = _EPSILON.value
    config.eval.calibration_source = _CALIBRATION.value
    config.eval.future_quantile, config.eval.scratch_quantile = map(float, _QUANTILES.value)
    config.eval.scratch_margin = 1.0
    if _PHYSICS.value:
        config.env_kwargs.physics = _PHYSICS.value
    _, eval_env = from_config.load_for_eval(config, _CHECKPOINT.value)
    env = eval_env.env
    model = model_lib.build_model(mc)
    cfg = from_config.replan_config(config, _METHOD.value)
    thresholds = None
    if cfg.uses_likelihood and _THRESHOLDS.value:
        thresholds = [float(v) for v in _THRESHOLDS.value]
    elif cfg.uses_likelihood:
        cal = from_config.calibrate(config, loaded, eval_env, (_SEED.value,))
        thresholds = [cal.future_threshold, cal.scratch_threshold]
    if thresholds is not None:
        cfg = dataclasses.replace(
            cfg, future_threshold=thresholds[0], scratch_threshold=thresholds[1]
        )
    planner = planner_lib.make_planner(model, loaded.normalizers, cfg)
    spec = planner.spec
    params = loaded.params
    n = _INNER.value
    rows: dict[str, dict] = {}

    def record(name, per_s, compile_s, **extra):
        rows[name] = dict(ms=1e3 * per_s, compile_s=compile_s, **extra)
        print(f"{name:12s} {1e3 * per_s:9.3f} ms   (compile {compile_s:.1f} s)", flush=True)

    # Physics: env.step with a zero action, carrying the env state.
    env_state = env.reset(jax.random.PRNGKey(0))
    zero_a = jnp.zeros((mc.act_dim,), jnp.float32)
    record("physics", *_per_iteration(lambda i, s: env.step(s, zero_a), env_state, n))

    # A planner state holding a fresh plan, and the observation it is checked against.
    obs = env_state.obs
    pstate = planner.init(jax.random.PRNGKey(1))
    _, pstate, _ = jax.jit(planner.step)(params, pstate, obs)
    ob = phases.observe(spec, params, pstate, obs, None)
    x = ob.plan[None]
    t = jnp.zeros((1,), jnp.int32)

    def forward(i, x):
        return phases.model_x0(spec, params, x, t)

    record("forward", *_per_iteration(forward, x, n), rows=1, passes=2 if cfg.guidance_w else 1)

    def likelihood(i, c):
        kl, ob = c
        fresh = ob._replace(kl_key=jax.random.fold_in(ob.kl_key, i))
        return kl + phases.likelihood(spec, params, fresh), ob

    record(
        "likelihood",
        *_per_iteration(likelihood, (jnp.float32(0), ob), n),
        levels=len(cfg.kl_steps),
    )

    def update(kind, steps):
        def body(j, c):
            acc, ob = c
            fresh = ob._replace(plan_key=jax.random.fold_in(ob.plan_key, j))
            rs = phases.start(spec, kind, pstate, fresh)

            def inner(i, x):
                r = rs.n - i
                tt = planner_lib.step_index(rs.steps, r)
                return phases.reverse(spec, rs, phases.model_x0(spec, params, x, tt[None]), x, r)

            out = jax.lax.fori_loop(0, rs.n, inner, rs.x)
            return acc + out[0, 0, 0], ob

        return body, steps

    for name, kind, steps in (
        ("scratch", rp.Decision.SCRATCH, cfg.n_scratch),
        ("future", rp.Decision.FUTURE, cfg.n_future),
    ):
        body, steps = update(kind, steps)
        record(name, *_per_iteration(body, (jnp.float32(0), ob), max(1, n // 5)), steps=steps)

    # A whole planner step that checks and keeps (thresholds out of reach; the plan is
    # fresh, so neither periodic scratch nor exhaustion fires within n < H − 1 steps).
    keep_cfg = dataclasses.replace(cfg, future_threshold=1e9, scratch_threshold=1e9)
    keep_params = params.with_knobs(keep_cfg.knobs())

    def step_keep(i, c):
        ps, acc = c
        a, ps2, _ = planner.step(keep_params, ps, obs)
        return ps2.replace(index=ps.index, since_scratch=ps.since_scratch), acc + a.sum()

    record("step_keep", *_per_iteration(step_keep, (pstate, jnp.float32(0)), n))

    # One episode as experiments.evaluate runs it.
    episode = rollout.make_runner(env, planner, _STEPS.value, eval_env.goal_fn, mode=_MODE.value)
    keys, _ = evaluation.episode_keys((_SEED.value,), _EPISODES.value)
    t0 = time.perf_counter()
    compiled = episode.lower(params, keys).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()  # One timed run (an episode is long; compiled already).
    log = jax.block_until_ready(compiled(params, keys))
    wall = time.perf_counter() - t0
    log = jax.tree.map(np.asarray, log)
    alive = int(log.alive.sum())
    decisions = {
        d.name.lower(): int(((log.decision == int(d)) & log.alive).sum()) for d in rp.Decision
    }
    checks = alive - decisions["scratch"] if cfg.uses_likelihood else 0
    # Physics of the episode's own actions (contacts as in the episode, unlike the zero
    # action above): episode 0's alive steps replayed open loop from its reset.
    n0 = int(log.alive[0].sum())
    reset_state = env.reset(jax.random.split(keys[0])[0])
    actions = jnp.asarray(log.action[0, :n0])

    def replay(state):
        return jax.lax.scan(lambda s, a: (env.step(s, a), None), state, actions)[0].obs

    replay_fn = jax.jit(replay).lower(reset_state).compile()
    record("physics_episode", _median_time(replay_fn, reset_state) / n0, 0.0, steps=n0)

    # step_keep holds a check; a scratch step has none, so its step is scratch + the rest.
    rest = rows["step_keep"]["ms"] - (rows["likelihood"]["ms"] if cfg.uses_likelihood else 0)
    predicted = 1e-3 * (
        alive * (rows["physics_episode"]["ms"] + rest)
        + checks * rows["likelihood"]["ms"]
        + decisions["scratch"] * rows["scratch"]["ms"]
        + decisions["future"] * rows["future"]["ms"]
    )
    print(
        f"{_EPISODES.value} episode(s), {_MODE.value}: {alive} steps in {wall:.2f} s = "
        f"{alive / wall:.1f} decisions/s "
        f"(compile {compile_s:.1f} s); decisions {decisions}; pieces predict {predicted:.2f} s",
        flush=True,
    )
    out = dict(
        checkpoint=provenance.repo_path(_CHECKPOINT.value),
        method=_METHOD.value,
        epsilon=_EPSILON.value,
        physics=_PHYSICS.value or "gym",
        steps=_STEPS.value,
        inner=n,
        repeats=_REPEATS.value,
        thresholds=thresholds,
        calibration=None if thresholds is None or _THRESHOLDS.value else _CALIBRATION.value,
        pieces=rows,
        episode=dict(
            episodes=_EPISODES.value,
            mode=_MODE.value,
            alive_steps=alive,
            wall_s=wall,
            compile_s=compile_s,
            decisions_per_s=alive / wall,
            decisions=decisions,
            forwards=int(log.forwards.sum()),
            predicted_s=predicted,
            mean_return=float(log.reward.sum() / _EPISODES.value),
        ),
        env=device_info(),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
    )
    if _JSON.value:
        os.makedirs(os.path.dirname(_JSON.value) or ".", exist_ok=True)
        with open(_JSON.value, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    app.run(main)
