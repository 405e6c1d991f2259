"""Throughput and fidelity of the MJX locomotion envs (a script, not a test).

For each env × physics it measures
- env-steps/s of one env (a jitted `lax.scan` of T steps) and of a batch (vmap over B envs
  inside one jitted scan); compile time separately; the median of `--repeats` runs;
- drift: max |qpos_mjx − qpos_native| along the unbatched T-step rollout (random actions),
  replayed in native MuJoCo (`mujoco.mj_step`, nstep = FRAME_SKIP) with the env's own
  options and with the "gym" options. Contact dynamics are chaotic, so this grows once the
  robot falls; `native_chaos` is the same number for two native "gym" rollouts whose qpos0
  differ by ±1e-7 (float32 rounding), the floor any float32 simulator can reach;
- one-step error: from every state of the native trajectory, one MJX env step vs one native
  step (same options, and "gym" options): model fidelity without the chaotic amplification;
- native MuJoCo's env-steps/s (a Python loop over `mj_step`), the dataset-collection baseline.

Actions are uniform in [-1, 1]. The envs run without the NaN check (`envs.make`'s
`check_finite_actions`, a host callback per step). Timings on a shared CPU vary with other load.

  python benchmarks/bench_envs.py --json /tmp/bench_envs.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from rdm_jax.envs import locomotion


def _timed(fn, *args) -> float:
    """Seconds for one call of `fn(*args)`, blocking on the result."""
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def bench_rollout(env, steps: int, batch: int | None, repeats: int, seed: int) -> dict:
    """Env-steps/s of one env (`batch=None`) or of `batch` vmapped envs; compile seconds.

    Returns the timing dict plus (unbatched only) "rollout": (state, actions [T, nu],
    qpos [T, nq]) for the drift check.
    """
    key_reset, key_act = jax.random.split(jax.random.PRNGKey(seed))
    step = env.step if batch is None else jax.vmap(env.step)
    reset = env.reset if batch is None else jax.vmap(env.reset)
    keys = key_reset if batch is None else jax.random.split(key_reset, batch)
    shape = (steps, env.action_size) if batch is None else (steps, batch, env.action_size)
    actions = jax.random.uniform(key_act, shape, minval=-1.0, maxval=1.0)
    state = jax.jit(reset)(keys)

    def body(s, a):
        s = step(s, a)
        return s, s.pipeline_state.qpos

    run = jax.jit(lambda s, acts: jax.lax.scan(body, s, acts)[1])
    start = time.perf_counter()
    compiled = run.lower(state, actions).compile()
    compile_s = time.perf_counter() - start
    qpos = compiled(state, actions)  # Warm-up; [T, (B,) nq].
    times = [_timed(compiled, state, actions) for _ in range(repeats)]
    median = statistics.median(times)
    out = {
        "batch": 1 if batch is None else batch,
        "steps": steps,
        "compile_s": compile_s,
        "median_s": median,
        "env_steps_per_s": steps * (1 if batch is None else batch) / median,
    }
    if batch is None:
        out["rollout"] = (state, np.asarray(actions, np.float64), np.asarray(qpos, np.float64))
    return out


def native_rollout(mj_model, qpos, qvel, actions) -> tuple[np.ndarray, np.ndarray]:
    """Replays actions [T, nu] from (qpos, qvel) natively; (qpos before [T, nq] and qvel
    before [T, nv] each step, qpos after [T, nq])."""
    data = mujoco.MjData(mj_model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(mj_model, data)
    low, high = mj_model.actuator_ctrlrange.T
    before, after = [], np.empty((len(actions), mj_model.nq))
    for t, action in enumerate(actions):
        before.append((data.qpos.copy(), data.qvel.copy()))
        data.ctrl[:] = np.clip(action, low, high)
        mujoco.mj_step(mj_model, data, nstep=locomotion.FRAME_SKIP)
        after[t] = data.qpos
    return before, after


def native_one_step(mj_model, qpos, qvel, action) -> np.ndarray:
    """One env step natively from fresh data (zero warm start); qpos after [nq]."""
    data = mujoco.MjData(mj_model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    data.ctrl[:] = np.clip(action, *mj_model.actuator_ctrlrange.T)
    mujoco.mj_step(mj_model, data, nstep=locomotion.FRAME_SKIP)
    return data.qpos.copy()


def bench_fidelity(env, rollout) -> dict:
    """Drift along the rollout and one-step errors from native states (see module doc)."""
    state, actions, qpos_mjx = rollout
    steps = len(actions)
    qpos0 = np.asarray(state.pipeline_state.qpos, np.float64)
    qvel0 = np.asarray(state.pipeline_state.qvel, np.float64)
    gym_model = locomotion.load_mj_model(env.name, "gym")
    models = {"same_options": env.mj_model, "gym": gym_model}
    out = {}
    for label, model in models.items():
        diff = np.abs(qpos_mjx - native_rollout(model, qpos0, qvel0, actions)[1]).max(axis=1)
        out[f"drift_vs_{label}"] = {
            "max_100": float(diff[:100].max()),
            "max_all": float(diff.max()),
        }
    jitter = np.random.default_rng(0).uniform(-1e-7, 1e-7, qpos0.shape)
    _, ref = native_rollout(gym_model, qpos0, qvel0, actions)
    _, perturbed = native_rollout(gym_model, qpos0 + jitter, qvel0, actions)
    diff = np.abs(ref - perturbed).max(axis=1)
    out["native_chaos"] = {"max_100": float(diff[:100].max()), "max_all": float(diff.max())}

    before, _ = native_rollout(env.mj_model, qpos0, qvel0, actions)
    qpos_b = np.array([q for q, _ in before])  # [T, nq]
    qvel_b = np.array([v for _, v in before])  # [T, nv]
    template = state.pipeline_state

    def one_step(qpos, qvel, action):
        data = template.replace(qpos=qpos, qvel=qvel)
        return env.step(state.replace(pipeline_state=data), action).pipeline_state.qpos

    mjx_next = np.asarray(
        jax.jit(jax.vmap(one_step))(
            jnp.asarray(qpos_b, jnp.float32),
            jnp.asarray(qvel_b, jnp.float32),
            jnp.asarray(actions, jnp.float32),
        ),
        np.float64,
    )
    for label, model in models.items():
        native_next = np.array(
            [native_one_step(model, qpos_b[t], qvel_b[t], actions[t]) for t in range(steps)]
        )
        err = np.abs(mjx_next - native_next).max(axis=1)
        out[f"one_step_vs_{label}"] = {"max": float(err.max()), "median": float(np.median(err))}
    return out


def bench_native(mj_model, steps: int, repeats: int, seed: int) -> float:
    """Native env-steps/s: Python loop of ctrl assignment + mj_step(nstep=FRAME_SKIP)."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, (steps, mj_model.nu))
    data = mujoco.MjData(mj_model)
    times = []
    for _ in range(repeats):
        mujoco.mj_resetData(mj_model, data)
        start = time.perf_counter()
        for action in actions:
            data.ctrl[:] = action
            mujoco.mj_step(mj_model, data, nstep=locomotion.FRAME_SKIP)
        times.append(time.perf_counter() - start)
    return steps / statistics.median(times)


def _table(rows: list[dict], batch: int, steps: int) -> str:
    lines = [
        f"| env | physics | 1 env steps/s | {batch} envs steps/s | compile 1 / {batch} (s) "
        f"| drift same-opt @100 / @{steps} | drift vs gym @{steps} | native chaos @{steps} "
        "| 1-step err same-opt / vs gym | native steps/s |",
        "|---" * 10 + "|",
    ]
    for r in rows:
        f = r["fidelity"]
        lines.append(
            f"| {r['env']} | {r['physics']} | {r['single']['env_steps_per_s']:.0f} "
            f"| {r['batched']['env_steps_per_s']:.0f} "
            f"| {r['single']['compile_s']:.0f} / {r['batched']['compile_s']:.0f} "
            f"| {f['drift_vs_same_options']['max_100']:.1e} / "
            f"{f['drift_vs_same_options']['max_all']:.1e} "
            f"| {f['drift_vs_gym']['max_all']:.1e} | {f['native_chaos']['max_all']:.1e} "
            f"| {f['one_step_vs_same_options']['max']:.1e} / {f['one_step_vs_gym']['max']:.1e} "
            f"| {r['native_env_steps_per_s']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", default="hopper,walker2d")
    parser.add_argument("--physics", default="gym,gym_lite,fast")
    parser.add_argument("--steps", type=int, default=300, help="T of the unbatched rollout.")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--batch-steps", type=int, default=20, help="T of the batched scan.")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--native-steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="Write the results to this path.")
    args = parser.parse_args()

    rows = []
    for name in args.envs.split(","):
        for physics in args.physics.split(","):
            env = locomotion.make_locomotion(name, physics=physics)
            single = bench_rollout(env, args.steps, None, args.repeats, args.seed)
            rollout = single.pop("rollout")
            row = {
                "env": name,
                "physics": physics,
                "single": single,
                "batched": bench_rollout(
                    env, args.batch_steps, args.batch, args.repeats, args.seed
                ),
                "fidelity": bench_fidelity(env, rollout),
                "native_env_steps_per_s": bench_native(
                    env.mj_model, args.native_steps, args.repeats, args.seed
                ),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n" + _table(rows, args.batch, args.steps))
    if args.json:
        meta = {
            "args": vars(args),
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
            "device": str(jax.devices()[0]),
            "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(),
            "platform": platform.platform(),
        }
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
