"""Training throughput of a planner configuration on this machine (not a test).

Times the full jitted train step (`training.make_train_step`: batch sampling, diffusion +
inverse-dynamics loss, gradient, Adam, EMA) of a `planner_configs.CONFIGS` entry on a small
synthetic dataset (random episodes of the right obs / act sizes: a speed benchmark, the
data content is irrelevant). Compile time (AOT) is reported apart; the rate is the median
over `--chunks` timed chunks after a warm-up.

  python benchmarks/bench_training.py --config=rdm_locomotion --steps=20
  python benchmarks/bench_training.py --config=diffuser_hopper --json=/tmp/train.json
"""

from __future__ import annotations

import json
import statistics
import time

import jax
import numpy as np
from absl import app, flags
from planner_configs import CONFIGS, device_info

from rdm_jax import model as model_lib
from rdm_jax import training
from rdm_jax.data import SequenceConfig, TransitionData, make_sequence_dataset

# Training batch of each configuration in its paper (Diffuser 32, Decision Diffuser 64).
PAPER_BATCH = {"diffuser_hopper": 32}
DEFAULT_BATCH = 64


def synthetic_data(
    obs_dim: int, act_dim: int, n_episodes: int = 4, length: int = 250, seed: int = 0
) -> TransitionData:
    """Random episodes in the D4RL layout, each ending in a timeout.

    Returns:
      TransitionData with observations [n_episodes * length, obs_dim], actions
      [n_episodes * length, act_dim] in [-1, 1], rewards [n_episodes * length].
    """
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    timeouts = np.zeros(n, bool)
    timeouts[length - 1 :: length] = True
    return TransitionData(
        observations=rng.standard_normal((n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1.0, 1.0, (n, act_dim)).astype(np.float32),
        rewards=rng.uniform(0.0, 3.0, n).astype(np.float32),
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
    )


def benchmark_training(
    model_config: model_lib.ModelConfig,
    batch: int,
    steps: int,
    chunks: int = 5,
    warmup_steps: int = 2,
    name: str = "custom",
    steps_per_call: int = 1,
    inv_pairs: int = 0,
) -> dict:
    """Compile time and median steps/s of the train step of `model_config` at `batch`.

    Args:
      model_config: the planner to train.
      batch: trajectories per step (each [horizon, transition_dim]).
      steps: timed steps in all, split into `chunks` chunks of ceil(steps / chunks).
      chunks: timed chunks; the rate is the median of their steps/s.
      warmup_steps: untimed steps after compiling.
      name: the `config` field of the row.
      steps_per_call: train steps per jitted call (`TrainConfig.steps_per_call`); each
        chunk runs ceil(steps / chunks / steps_per_call) calls.
      inv_pairs: inverse-dynamics pairs per step (`TrainConfig.inv_pairs`; 0 = all).

    Returns:
      A row: config, batch, train_compile_s, train_steps_per_s, train_step_ms, params
      (trained parameters: denoiser + inverse dynamics), chunk_steps_per_s, steps, loss
      (of the last step).

    Raises:
      ValueError: batch, steps or chunks is not positive, or steps < chunks.
    """
    if batch < 1 or chunks < 1 or steps < chunks:
        raise ValueError(
            f"batch={batch}, steps={steps}, chunks={chunks}; expected batch >= 1 and "
            "steps >= chunks >= 1."
        )
    calls = -(-steps // (chunks * steps_per_call))  # calls per chunk
    per_chunk = calls * steps_per_call
    data = synthetic_data(model_config.obs_dim, model_config.act_dim)
    seq = SequenceConfig(
        horizon=model_config.horizon,
        max_path_length=len(data.rewards),
        include_actions=model_config.include_actions,
        goal_conditioned=model_config.condition == "goal",
    )
    dataset = make_sequence_dataset(data, seq)
    tc = training.TrainConfig(batch_size=batch, steps_per_call=steps_per_call, inv_pairs=inv_pairs)
    planner = model_lib.build_model(model_config)
    state = training.init_train_state(model_config, tc)
    n_params = sum(int(a.size) for a in jax.tree.leaves(state.params))
    t0 = time.perf_counter()
    step = training.make_train_step(planner, tc).lower(state, dataset).compile()
    compile_s = time.perf_counter() - t0
    for _ in range(warmup_steps):
        state, metrics = step(state, dataset)
    jax.block_until_ready(state)
    rates = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        for _ in range(calls):
            state, metrics = step(state, dataset)
        jax.block_until_ready(state)
        rates.append(per_chunk / (time.perf_counter() - t0))
    rate = statistics.median(rates)
    return dict(
        config=name,
        batch=batch,
        steps_per_call=steps_per_call,
        train_compile_s=compile_s,
        train_steps_per_s=rate,
        train_step_ms=1e3 / rate,
        params=n_params,
        chunk_steps_per_s=rates,
        steps=per_chunk * chunks,
        loss=float(metrics["loss"]),
    )


def run(
    config_name: str,
    batch: int | None = None,
    steps: int = 20,
    chunks: int = 5,
    overrides: dict | None = None,
    steps_per_call: int = 1,
    inv_pairs: int = 0,
) -> dict:
    """`benchmark_training` of `CONFIGS[config_name]` with model `overrides` (batch None: the
    paper's)."""
    if config_name not in CONFIGS:
        raise ValueError(f"unknown config {config_name!r}; expected one of {sorted(CONFIGS)}.")
    if batch is None:
        batch = PAPER_BATCH.get(config_name, DEFAULT_BATCH)
    mc = model_lib.ModelConfig(**{**CONFIGS[config_name]["model"], **(overrides or {})})
    name = config_name + (json.dumps(overrides, sort_keys=True) if overrides else "")
    return benchmark_training(
        mc, batch, steps, chunks, name=name, steps_per_call=steps_per_call, inv_pairs=inv_pairs
    )


def define_flags() -> None:
    """The script's flags (defined only when run as a script, so the module is importable)."""
    flags.DEFINE_enum("config", "rdm_locomotion", list(CONFIGS), "Planner configuration.")
    flags.DEFINE_integer(
        "batch", None, f"Training batch (default: the paper's, {DEFAULT_BATCH}; Diffuser 32)."
    )
    flags.DEFINE_integer("steps", 20, "Timed train steps in all (split into --chunks).")
    flags.DEFINE_integer("chunks", 5, "Timed chunks; steps/s is their median.")
    flags.DEFINE_string("json", None, "Write the result row to this JSON file.")
    flags.DEFINE_string(
        "model", None, 'JSON of ModelConfig overrides, e.g. \'{"architecture": "mlp"}\'.'
    )
    flags.DEFINE_integer("steps_per_call", 1, "Train steps per jitted call (lax.scan).")
    flags.DEFINE_integer("inv_pairs", 0, "Inverse-dynamics pairs per step (0 = all).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    f = flags.FLAGS
    overrides = json.loads(f.model) if f.model else None
    row = run(f.config, f.batch, f.steps, f.chunks, overrides, f.steps_per_call, f.inv_pairs)
    print(json.dumps(row), flush=True)
    print(
        f"{row['config']}: batch {row['batch']}, {row['train_steps_per_s']:.2f} steps/s "
        f"({row['train_step_ms']:.1f} ms/step), compile {row['train_compile_s']:.1f} s, "
        f"{row['params']:,} params"
    )
    if f.json:
        env = device_info()
        with open(f.json, "w") as fh:
            json.dump(dict(env=env, rows=[row]), fh, indent=1)


if __name__ == "__main__":
    define_flags()
    app.run(main)
