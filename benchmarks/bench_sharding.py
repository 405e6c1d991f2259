"""Data-parallel training and sharded sweeps on 1 vs N devices (not a test).

For each device count k in `--devices`, on a mesh of the first k devices:
training steps/s of `sharding.make_sharded_train_step` (global batch `--batch`, split k
ways) and sweep episodes/s of `sharding.make_sharded_runner` (`--episodes` split k ways,
per mode). The unsharded `training.make_train_step` / `rollout.make_runner` are timed as
the baseline row ("k=base"). Compile time is reported separately; the rest is the median
of `--repeats` timed runs. Each row also reports the largest difference of its loss and
episode returns to the baseline's (same keys, so they should agree to float rounding).

The sweep uses the toy `PointEnv` with a randomly initialized planner of the chosen size
(obs = act = `--point_dim`) and the DD fixed-interval rule (scratch every
`--scratch_interval` steps, future-context repair every 2), so the work per episode does
not depend on what the untrained network outputs.

  # CPU functional check (4 forced host devices share this machine's cores: no speedup):
  XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
      python benchmarks/bench_sharding.py --devices=1,2,4 --model=tiny
  # Multi-GPU machine:
  python benchmarks/bench_sharding.py --devices=1,2,4,8 --model=locomotion --batch=64
"""

from __future__ import annotations

import json
import platform
import statistics
import time

import jax
import numpy as np
from absl import app, flags

from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import replan as rp
from rdm_jax import rollout, sharding, training
from rdm_jax.data import LimitsNormalizer, SequenceConfig, TransitionData, make_sequence_dataset
from rdm_jax.envs import toy

MODELS = {
    # The test model: a functional check, far too small to keep a device busy.
    "tiny": dict(horizon=8, n_diffusion_steps=10, dim=8, dim_mults=(1, 2), inv_hidden_dim=16),
    # A Diffuser-size U-Net (dim 32) at a short horizon.
    "small": dict(horizon=32, n_diffusion_steps=20, dim=32, dim_mults=(1, 2, 4)),
    # RDM locomotion: the Decision-Diffuser network at horizon 64, N = 200.
    "locomotion": dict(horizon=64, n_diffusion_steps=200, dim=128, dim_mults=(1, 4, 8)),
}

_DEVICES = flags.DEFINE_list("devices", None, "Device counts to time (default: 1 and all).")
_MODEL = flags.DEFINE_enum("model", "tiny", list(MODELS), "Network size preset.")
_BATCH = flags.DEFINE_integer("batch", 64, "Global training batch (divisible by each k).")
_TRAIN_STEPS = flags.DEFINE_integer("train_steps", 20, "Training steps per timed run.")
_EPISODES = flags.DEFINE_integer("episodes", 32, "Episodes per sweep.")
_LENGTH = flags.DEFINE_integer("episode_length", 16, "Env steps per episode.")
_MODES = flags.DEFINE_list("modes", ["map", "vmap"], "Sweep runner modes.")
_POINT_DIM = flags.DEFINE_integer("point_dim", 2, "PointEnv dimension of the sweep.")
_SCRATCH_INTERVAL = flags.DEFINE_integer("scratch_interval", 8, "DD scratch interval.")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed runs per measurement (median).")
_JSON = flags.DEFINE_string("json", None, "Write results to this JSON file.")


def _model_config(dim: int, condition: str) -> model_lib.ModelConfig:
    return model_lib.ModelConfig(
        env_name="point", obs_dim=dim, act_dim=dim, condition=condition, **MODELS[_MODEL.value]
    )


def _random_walks(dim: int, n_episodes: int = 32, length: int = 100) -> TransitionData:
    """Synthetic trajectories: s_{t+1} = s_t + a_t with a_t ~ U(−0.05, 0.05)."""
    rng = np.random.default_rng(0)
    act = rng.uniform(-0.05, 0.05, (n_episodes, length, dim))
    obs = rng.uniform(-1, 1, (n_episodes, 1, dim)) + np.cumsum(act, axis=1) - act
    timeouts = np.zeros((n_episodes, length), bool)
    timeouts[:, -1] = True
    flat = lambda x: x.reshape(n_episodes * length, *x.shape[2:]).astype(np.float32)
    return TransitionData(
        observations=flat(obs),
        actions=flat(act),
        rewards=flat(act[..., 0]),
        terminals=np.zeros(n_episodes * length, bool),
        timeouts=timeouts.reshape(-1),
    )


def _timed(fn, repeats: int):
    """(first-call seconds, median seconds of `repeats` further calls, last result)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return first, statistics.median(runs), out


def bench_training(ks: list[int | None]) -> list[dict]:
    """Training steps/s per device count (None = the unsharded baseline)."""
    mc = _model_config(dim=11 if _MODEL.value == "locomotion" else 2, condition="returns")
    tc = training.TrainConfig(batch_size=_BATCH.value, ema_start=0)
    planner = model_lib.build_model(mc)
    dataset = make_sequence_dataset(
        _random_walks(mc.obs_dim), SequenceConfig(horizon=mc.horizon, max_path_length=100)
    )
    rows, base_loss = [], None
    for k in ks:
        if k is None:
            step, ds = training.make_train_step(planner, tc), dataset
            place = lambda s: s
        else:
            mesh = sharding.make_mesh(jax.devices()[:k])
            step = sharding.make_sharded_train_step(planner, tc, mesh)
            ds = sharding.replicate(dataset, mesh)
            place = lambda s, mesh=mesh: sharding.replicate(s, mesh)
        holder = {"state": place(training.init_train_state(mc, tc))}

        def run_steps(step=step, ds=ds, holder=holder, n=_TRAIN_STEPS.value):
            metrics = None
            for _ in range(n):
                holder["state"], metrics = step(holder["state"], ds)
            return metrics["loss"]

        # The first run includes compilation; later runs continue training (steps/s only).
        first, med, _ = _timed(run_steps, _REPEATS.value)
        fresh = place(training.init_train_state(mc, tc))
        loss = float(step(fresh, ds)[1]["loss"])  # step 0 loss, comparable across k
        base_loss = loss if k is None else base_loss
        rows.append(
            dict(
                part="train",
                devices="base" if k is None else k,
                batch=tc.batch_size,
                first_run_s=first,
                steps_per_s=_TRAIN_STEPS.value / med,
                samples_per_s=_TRAIN_STEPS.value * tc.batch_size / med,
                step0_loss=loss,
                loss_diff_to_base=abs(loss - base_loss),
            )
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def bench_sweeps(ks: list[int | None]) -> list[dict]:
    """Sweep episodes/s per device count and runner mode."""
    d = _POINT_DIM.value
    mc = _model_config(dim=d, condition="none")
    model = model_lib.build_model(mc)
    params = jax.jit(lambda key: model_lib.init_params(mc, key))(jax.random.PRNGKey(0))
    ident = LimitsNormalizer(mins=-np.ones(d, np.float32), maxs=np.ones(d, np.float32))
    cfg = rp.ReplanConfig(
        method="dd",
        n_scratch=mc.n_diffusion_steps,
        n_future=max(1, mc.n_diffusion_steps // 5),
        n_past=max(1, mc.n_diffusion_steps // 5),
        scratch_interval=_SCRATCH_INTERVAL.value,
        future_interval=2,
        guidance_w=None,
    )
    planner = planner_lib.make_planner(model, {"observations": ident, "actions": ident}, cfg)
    env = toy.PointEnv(dim=d, bound=1e6)
    episode_fn = rollout.make_episode_fn(env, planner, _LENGTH.value)
    keys = jax.random.split(jax.random.PRNGKey(1), _EPISODES.value)
    rows = []
    for mode in _MODES.value:
        base_returns = None
        for k in ks:
            if k is None:
                runner, p = rollout.make_runner(env, planner, _LENGTH.value, mode=mode), params
            else:
                mesh = sharding.make_mesh(jax.devices()[:k])
                runner = sharding.make_sharded_runner(episode_fn, mesh, mode)
                p = sharding.replicate(params, mesh)
            first, med, log = _timed(lambda runner=runner, p=p: runner(p, keys), _REPEATS.value)
            summary = rollout.summarize(log, planner, mode)
            base_returns = summary.returns if k is None else base_returns
            rows.append(
                dict(
                    part="sweep",
                    mode=mode,
                    devices="base" if k is None else k,
                    episodes=_EPISODES.value,
                    first_run_s=first,
                    episodes_per_s=_EPISODES.value / med,
                    env_steps_per_s=_EPISODES.value * _LENGTH.value / med,
                    forwards_needed=int(summary.forwards_needed.sum()),
                    forwards_executed=int(summary.forwards_executed.sum()),
                    returns_diff_to_base=float(np.max(np.abs(summary.returns - base_returns))),
                )
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv):
    del argv  # Unused.
    n = len(jax.devices())
    ks = sorted({int(k) for k in (_DEVICES.value or [1, n])})
    if ks[-1] > n or ks[0] < 1:
        raise ValueError(f"--devices={ks} but {n} devices are visible; expected 1..{n}.")
    ks = [None, *ks]  # None: the unsharded baseline.
    rows = bench_training(ks) + bench_sweeps(ks)
    env = dict(
        jax=jax.__version__,
        backend=jax.default_backend(),
        devices=[str(x) for x in jax.devices()],
        machine=platform.machine(),
        processor=platform.processor(),
        model=_MODEL.value,
    )
    print(f"{'part':6s} {'mode':5s} {'k':>5s} {'first s':>8s} {'rate':>12s} {'diff':>9s}")
    for r in rows:
        rate = r.get("steps_per_s", r.get("episodes_per_s"))
        unit = "steps/s" if r["part"] == "train" else "ep/s"
        diff = r.get("loss_diff_to_base", r.get("returns_diff_to_base"))
        print(
            f"{r['part']:6s} {r.get('mode', ''):5s} {r['devices']!s:>5s} {r['first_run_s']:8.2f} "
            f"{rate:8.1f} {unit:3s} {diff:9.2e}"
        )
    if _JSON.value:
        with open(_JSON.value, "w") as f:
            json.dump(dict(env=env, rows=rows), f, indent=1)


if __name__ == "__main__":
    app.run(main)
