"""Batched evaluation benchmark: vmap vs lax.map vs scheduler on stochastic Hopper (not a test).

B RDM episodes of T steps on MJX Hopper with ε-random actions, the planner's thresholds
calibrated from fresh plans (so the keep / repair / scratch mix is realistic even with
untrained weights). For each runner: compile time, wall time, env steps/s, denoiser
forwards needed vs executed.

  python benchmarks/bench_runners.py --net=tiny --batch=8 --steps=20
  python benchmarks/bench_runners.py --net=rdm_locomotion --batch=64 --steps=200   # GPU
  # A trained planner (its env, normalizers and experiments/configs/locomotion.py settings):
  python benchmarks/bench_runners.py --checkpoint=rdm_jax/checkpoints/hopper-medium-expert \
      --batch=64 --steps=100
  # CPU physics: native MuJoCo, a batch stepped in one mujoco.batch call per tick.
  python benchmarks/bench_runners.py --backend=native_batched --batch=64 --steps=20

Each row also records the process's peak resident memory so far (`peak_rss_mb`, Linux
ru_maxrss), and on GPU the device's peak bytes in use (`gpu_peak_mb`) where JAX reports it.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from brax.envs.base import Wrapper
from planner_configs import device_info, recorded_setting

from experiments import from_config, quiet_logs
from experiments.configs import locomotion
from rdm_jax import checkpoint as ckpt
from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import provenance, rollout, scheduler, sharding
from rdm_jax import replan as rp
from rdm_jax.data import LimitsNormalizer
from rdm_jax.envs import BACKENDS, PhysicsBackend, make
from rdm_jax.envs.wrappers import StochasticActionWrapper

NETS = {
    "tiny": dict(horizon=16, n_diffusion_steps=20, dim=16, dim_mults=(1, 2), n_future=5),
    "rdm_locomotion": dict(
        horizon=64, n_diffusion_steps=200, dim=128, dim_mults=(1, 4, 8), n_future=40
    ),
    # The shipped locomotion planners: DD's U-Net at a quarter of its width (<= 16 MiB).
    "shipped": dict(horizon=64, n_diffusion_steps=200, dim=32, dim_mults=(1, 4, 8), n_future=40),
}

_NET = flags.DEFINE_enum("net", "tiny", list(NETS), "Planner network size.")
_BATCH = flags.DEFINE_integer("batch", 8, "Episodes in flight (B).")
_STEPS = flags.DEFINE_integer("steps", 20, "Env steps per episode (T).")
_SLOTS = flags.DEFINE_integer(
    "slots", None, "Scheduler slots S (episodes in flight, refilled); default all --batch."
)
_ENV_SLOTS = flags.DEFINE_integer(
    "env_slots", None, "Scheduler env slots P (env steps per tick); default all S."
)
_MIN_ROWS = flags.DEFINE_integer(
    "min_rows", None, "Scheduler: narrowest network call in the tail (S/2, S/4, ...); default S."
)
_RUNNERS = flags.DEFINE_list("runners", ["scheduler", "map", "vmap"], "Runners to time.")
_PHYSICS = flags.DEFINE_enum("physics", "gym", ["gym", "gym_lite", "fast"], "Hopper physics.")
_BACKEND = flags.DEFINE_enum(
    "backend",
    "mjx",
    list(BACKENDS),
    "Physics backend (envs.make): mjx, native, native_batched, native_ffi.",
)
_THREADS = flags.DEFINE_integer(
    "threads", None, "Native backends: stepping threads (default: the CPU count)."
)
_EPSILON = flags.DEFINE_float("epsilon", 0.03, "Random-action probability.")
_QUANTILES = flags.DEFINE_list("quantiles", ["0.5", "0.9"], "Calibration quantiles.")
_CHECKPOINT = flags.DEFINE_string(
    "checkpoint", None, "A trained locomotion planner (overrides --net; its env and weights)."
)
_IGNORE_DONE = flags.DEFINE_bool(
    "ignore_done",
    False,
    "Never end an episode on a fall (every episode runs all --steps; for memory checks).",
)
_REPEATS = flags.DEFINE_integer(
    "repeats", 1, "Timed runs per runner (wall_s is their median; the first run is timed too)."
)
_SETTING = flags.DEFINE_string(
    "setting",
    None,
    "With --checkpoint: META:NAME, the replanning setting NAME of a sweep's meta.json (its "
    "thresholds included, so no calibration), e.g. results/hopper-medium-expert/sweep/"
    "stochastic_table/meta.json:rdm-f0.122-s0.282.",
)
_SHARD = flags.DEFINE_bool(
    "shard",
    False,
    "Split the batch over all devices (sharding.shard_batched): on a CPU with "
    "XLA_FLAGS=--xla_force_host_platform_device_count=<cores>, one runner per core.",
)
_MATMUL_DTYPE = flags.DEFINE_enum(
    "matmul_dtype",
    None,
    ["float32", "bfloat16"],
    "With --checkpoint: the denoiser's matmul operands (default: the checkpoint's, float32).",
)
_JSON = flags.DEFINE_string("json", None, "Write results to this JSON file.")


class IgnoreDone(Wrapper):
    """Reports done = 0 on every step, so an episode runs its full length (a fallen hopper
    keeps planning). Used to check memory over long episodes, not for scores."""

    def step(self, state, action):
        state = self.env.step(state, action)
        return state.replace(done=jnp.zeros_like(state.done))


def make_env(name: str, physics: str, backend: str = "mjx", threads: int | None = None):
    """`envs.make(name, backend, physics=...)`; native backends get `threads` threads."""
    native = PhysicsBackend(backend).is_native
    return make(name, backend, physics=physics, **(dict(num_threads=threads) if native else {}))


def setting_from_meta(spec: str) -> rp.ReplanConfig:
    """`ReplanConfig` of `META:NAME`: the setting NAME recorded in a sweep's meta.json.

    Raises:
      ValueError: `spec` has no ':', or NAME is not among the file's settings.
    """
    setting = recorded_setting(spec)
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in setting.items()}
    return rp.ReplanConfig(**fields)


def build_trained(
    path: str,
    physics: str,
    epsilon: float,
    quantiles: tuple[float, float],
    backend: str = "mjx",
    threads: int | None = None,
    setting: str | None = None,
    matmul_dtype: str | None = None,
):
    """Env, RDM planner and params of a trained locomotion checkpoint.

    Without `setting`, the replanning settings are experiments/configs/locomotion.py's RDM
    settings (N_s, N_f, I, guidance, target return) and the thresholds are `quantiles` of
    fresh-plan KL; with `setting` (META:NAME), a sweep's recorded setting as it ran.
    `matmul_dtype` ("float32" / "bfloat16"): the denoiser's matmul operands at run time
    (`ModelConfig.matmul_dtype`; None: the checkpoint's).
    """
    loaded = ckpt.load_checkpoint(path)
    mc = loaded.config
    if matmul_dtype:
        mc = dataclasses.replace(mc, matmul_dtype=matmul_dtype)
    env = StochasticActionWrapper(make_env(mc.env_name, physics, backend, threads), epsilon)
    model = model_lib.build_model(mc)
    if setting:
        cfg = setting_from_meta(setting)
        planner = planner_lib.make_planner(model, loaded.normalizers, cfg)
        return env, planner, loaded.params, (cfg.future_threshold, cfg.scratch_threshold)
    cfg = locomotion.get_config()
    base = from_config.replan_config(cfg, "rdm")
    return _calibrated(env, model, loaded.normalizers, loaded.params, base, quantiles)


def build(
    net: str,
    physics: str,
    epsilon: float,
    quantiles: tuple[float, float],
    backend: str = "mjx",
    threads: int | None = None,
):
    """Env, calibrated RDM planner and untrained params of network preset `net`."""
    spec = dict(NETS[net])
    n_future = spec.pop("n_future")
    env = StochasticActionWrapper(make_env("hopper", physics, backend, threads), epsilon)
    mc = model_lib.ModelConfig(
        env_name="hopper", obs_dim=11, act_dim=3, condition="returns", **spec
    )
    model = model_lib.build_model(mc)
    params = jax.jit(lambda k: model_lib.init_params(mc, k))(jax.random.PRNGKey(0))
    # Hopper-like ranges; the weights are untrained, so the scale only needs to be sane.
    norms = {
        "observations": LimitsNormalizer(mins=-jnp.full(11, 3.0), maxs=jnp.full(11, 3.0)),
        "actions": LimitsNormalizer(mins=-jnp.ones(3), maxs=jnp.ones(3)),
    }
    base = rp.ReplanConfig(
        method="rdm",
        n_scratch=mc.n_diffusion_steps,
        n_future=n_future,
        n_past=n_future,
        guidance_w=1.2,
    )
    return _calibrated(env, model, norms, params, base, quantiles)


def _calibrated(env, model, norms, params, base: rp.ReplanConfig, quantiles):
    """(env, RDM planner with thresholds at `quantiles` of fresh-plan KL, params, thresholds).

    The KL comes from 8 fresh plans at env resets (PRNG keys 1 and 2).
    """
    probe = planner_lib.make_planner(model, norms, base)
    starts = jax.vmap(lambda k: env.reset(k).obs)(jax.random.split(jax.random.PRNGKey(1), 8))
    kl = planner_lib.fresh_plan_kl(probe, params, starts, jax.random.PRNGKey(2))
    future, scratch = rp.thresholds_from_kl(np.asarray(kl), *quantiles)
    cfg = dataclasses.replace(base, future_threshold=future, scratch_threshold=scratch)
    return env, planner_lib.make_planner(model, norms, cfg), params, (future, scratch)


def time_runner(
    name, env, planner, params, keys, steps, slots=None, repeats=1, shard=False, **scheduler_kw
):
    """AOT-compiles one runner, then times `repeats` runs of it (median); returns a result row.

    shard: split the batch over all devices (`sharding.shard_batched`).
    scheduler_kw: `env_slots` / `min_rows` of `scheduler.make_scheduler`.
    """
    if name == "scheduler":
        fn = scheduler.make_scheduler(env, planner, steps, slots=slots, **scheduler_kw)
    else:
        fn = rollout.make_runner(env, planner, steps, mode=name)
    if shard:
        fn = sharding.shard_batched(fn, sharding.make_mesh())
    t0 = time.perf_counter()
    compiled = fn.lower(params, keys).compile()  # AOT: compile apart from the timed run
    compile_s = time.perf_counter() - t0
    runs, cpu = [], []
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(compiled(params, keys))
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    wall = statistics.median(runs)
    if name == "scheduler":
        log, stats = out
        needed, executed = int(np.sum(stats.rows_needed)), int(np.sum(stats.rows_executed))
    else:
        log = out
        s = rollout.summarize(jax.tree.map(np.asarray, log), planner, name)
        needed, executed = int(s.forwards_needed.sum()), int(s.forwards_executed.sum())
    env_steps = int(np.asarray(log.alive).sum())
    return dict(
        runner=name,
        compile_s=compile_s,
        wall_s=wall,
        runs_s=runs,
        cpu_s=cpu,  # process CPU time of each run; below its wall time the core was shared
        env_steps=env_steps,
        env_steps_per_s=env_steps / wall,
        forwards_needed=needed,
        forwards_executed=executed,
        executed_over_needed=executed / max(needed, 1),
        mean_return=float(np.asarray(log.reward).sum(axis=1).mean()),
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        gpu_peak_mb=_device_peak_mb(),
    )


def _device_peak_mb() -> float | None:
    """Peak bytes in use on device 0 (MB), where the backend reports it (GPU), else None."""
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def main(argv):
    del argv  # Unused.
    quiet_logs.quiet_library_logs()
    q = tuple(float(x) for x in _QUANTILES.value)
    physics = (_BACKEND.value, _THREADS.value)
    if _MATMUL_DTYPE.value and not _CHECKPOINT.value:
        raise app.UsageError(
            f"--matmul_dtype={_MATMUL_DTYPE.value} applies to a trained planner; expected "
            "--checkpoint as well (the --net planners are float32)."
        )
    if _CHECKPOINT.value:
        built = build_trained(
            _CHECKPOINT.value,
            _PHYSICS.value,
            _EPSILON.value,
            q,
            *physics,
            _SETTING.value,
            _MATMUL_DTYPE.value,
        )
        net = _CHECKPOINT.value.rstrip("/")
    else:
        built = build(_NET.value, _PHYSICS.value, _EPSILON.value, q, *physics)
        net = _NET.value
    env, planner, params, thresholds = built
    if _IGNORE_DONE.value:
        env = IgnoreDone(env)
    keys = jax.random.split(jax.random.PRNGKey(0), _BATCH.value)
    rows = []
    for name in _RUNNERS.value:
        kw = dict(env_slots=_ENV_SLOTS.value, min_rows=_MIN_ROWS.value)
        row = time_runner(
            name,
            env,
            planner,
            params,
            keys,
            _STEPS.value,
            _SLOTS.value,
            _REPEATS.value,
            _SHARD.value,
            **kw,
        )
        row.update(net=net, batch=_BATCH.value, steps=_STEPS.value, physics=_PHYSICS.value)
        row.update(backend=_BACKEND.value, threads=_THREADS.value)
        row.update(slots=_SLOTS.value if name == "scheduler" else None)
        row.update(kw if name == "scheduler" else dict(env_slots=None, min_rows=None))
        row.update(ignore_done=_IGNORE_DONE.value, setting=_SETTING.value)
        row.update(shard=_SHARD.value, devices=jax.device_count())
        row.update(matmul_dtype=_MATMUL_DTYPE.value)  # None: the checkpoint's
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = {r["runner"]: r for r in rows}
    print(f"thresholds (future, scratch) = {thresholds}")
    print(
        f"{'runner':10s} {'wall s':>8s} {'steps/s':>8s} {'needed':>9s} "
        f"{'executed':>9s} {'ratio':>6s}"
    )
    for r in rows:
        print(
            f"{r['runner']:10s} {r['wall_s']:8.2f} {r['env_steps_per_s']:8.1f} "
            f"{r['forwards_needed']:9d} {r['forwards_executed']:9d} "
            f"{r['executed_over_needed']:6.2f}"
        )
    if "vmap" in base and "scheduler" in base:
        print(
            "scheduler speed-up over vmap: "
            f"{base['vmap']['wall_s'] / base['scheduler']['wall_s']:.2f}x"
        )
    if _JSON.value:
        env_info = device_info()
        with open(_JSON.value, "w") as f:
            meta = provenance.provenance(sys.argv)
            json.dump(dict(env=env_info, meta=meta, thresholds=thresholds, rows=rows), f, indent=1)


if __name__ == "__main__":
    app.run(main)
