"""Planner configurations and run metadata shared by the benchmark scripts (no absl flags).

bench_planner.py, bench_training.py and harness.py time these; each entry is a
`ModelConfig` dict plus the repair length N_f and the guidance weight w (None: unguided),
and for variants of another entry its name under "reference".
"""

import json
import statistics
import time

CONFIGS = {
    # Diffuser hopper: x0-prediction over (action, state) transitions, no guidance.
    "diffuser_hopper": dict(
        model=dict(
            env_name="hopper",
            obs_dim=11,
            act_dim=3,
            horizon=32,
            n_diffusion_steps=20,
            predict_epsilon=False,
            include_actions=True,
            dim=32,
            dim_mults=(1, 2, 4, 8),
            condition="none",
            use_inverse_dynamics=False,
        ),
        repair_steps=5,
        guidance_w=None,
    ),
    # Decision Diffuser hopper: states only, returns guidance w = 1.2.
    "dd_hopper": dict(
        model=dict(
            env_name="hopper",
            obs_dim=11,
            act_dim=3,
            horizon=100,
            n_diffusion_steps=200,
            predict_epsilon=True,
            include_actions=False,
            dim=128,
            dim_mults=(1, 4, 8),
            condition="returns",
        ),
        repair_steps=40,
        guidance_w=1.2,
    ),
}


def _with_model(base: str, **model) -> dict:
    """CONFIGS[base] with some of its ModelConfig fields replaced."""
    return {**CONFIGS[base], "model": {**CONFIGS[base]["model"], **model}}


# RDM locomotion: the DD network at horizon 64, N_s = 200, N_f = 40.
CONFIGS["rdm_locomotion"] = _with_model("dd_hopper", horizon=64)
# The shipped locomotion planners (experiments/configs/locomotion.py): the same at dim 32.
CONFIGS["rdm_shipped"] = _with_model("rdm_locomotion", dim=32)
# The three harness configurations with bf16 conv operands and f32 sums
# (`ModelConfig.matmul_dtype`); timed against the float32 reference of their base
# (`reference_config`), which is what a user would otherwise run.
for _base in ("diffuser_hopper", "dd_hopper", "rdm_locomotion"):
    CONFIGS[f"{_base}_bf16"] = {**_with_model(_base, matmul_dtype="bfloat16"), "reference": _base}


def median_after_warmup(fn, repeats: int) -> float:
    """Median seconds of `repeats` calls of `fn()` after one warm-up call.

    A warm-up over 5 s (a batch-64 repair or plan) counts as the first timed run instead, so
    long calls are not run an extra time. bench_planner.py and reference_torch.py both time
    with it, so the two sides of a ratio are timed alike.
    """
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    runs = [first] if first > 5.0 else []
    while len(runs) < max(1, repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def reference_config(config: str) -> str:
    """The configuration whose reference (PyTorch, float32) rows `config` is compared with."""
    return CONFIGS.get(config, {}).get("reference", config)


def device_info() -> dict:
    """jax version, backend, first device and machine, for the `env` of benchmark JSONs."""
    import platform

    import jax

    return dict(
        jax=jax.__version__,
        backend=jax.default_backend(),
        device=str(jax.devices()[0]),
        machine=platform.machine(),
        processor=platform.processor(),
    )


def recorded_setting(spec: str) -> dict:
    """The replanning setting NAME recorded in a sweep's meta.json, as a dict (`META:NAME`).

    Pure Python, so the JAX benchmarks and the torch reference loop read settings alike.

    Raises:
      ValueError: `spec` has no ':', or NAME is not among the file's settings.
    """
    path, sep, name = spec.rpartition(":")
    if not sep:
        raise ValueError(f"--setting={spec!r}; expected META_JSON:SETTING_NAME.")
    with open(path) as f:
        settings = json.load(f)["settings"]
    if name not in settings:
        raise ValueError(f"Setting {name!r} is not in {path}; it has {sorted(settings)}.")
    return dict(settings[name])
