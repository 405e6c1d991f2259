"""Data-parallel training and sharded sweeps equal their one-device counterparts.

The multi-device checks need 4 devices, which on CPU exist only if
`XLA_FLAGS=--xla_force_host_platform_device_count=4` is set before JAX initializes; the
pytest process has already initialized JAX with one device. So `_child_checks` runs in a
fresh interpreter (the `child` fixture, once per module) and returns its measurements as
JSON; the tests below assert on them. The in-process tests use the single CPU device.
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax import rollout, sharding

pytestmark = pytest.mark.slow  # compiles planners / MJX envs; out of the fast lane

N_DEVICES = 4
TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
TRAIN_STEPS = 3
TOL = 1e-5
GRAD_RTOL = 1e-4  # gradient entries, relative to the largest one (test below)


def _rel_metrics_diff(a, b) -> float:
    """Largest |a[k] − b[k]| / |a[k]| over two training histories (lists of metrics dicts)."""
    return max(
        abs(float(x[k]) - float(y[k])) / max(abs(float(x[k])), 1e-6)
        for x, y in zip(a, b, strict=True)
        for k in x
    )


def _max_diff(a, b) -> float:
    """Largest |a − b| over all leaves (NaNs must sit at the same places; they count as 0)."""
    worst = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        assert x.shape == y.shape, (x.shape, y.shape)
        np.testing.assert_array_equal(np.isnan(x), np.isnan(y))
        if x.size:
            worst = max(worst, float(np.nanmax(np.abs(x - y), initial=0.0)))
    return worst


def _child_train_checks(mesh) -> dict:
    """Sharded vs unsharded training steps of the tiny model (dim 8, H 8, N 10, batch 8).

    Adam, the training default, with one compiled step per side (sharded, unsharded). The
    gradients themselves: after one step from zero moments Adam's first moment is
    mu_1 = (1 − β1) g, so mu_1 / (1 − β1) compares g. Then TRAIN_STEPS steps: Adam divides
    by √v, which turns a gradient that is zero up to rounding (the conv biases right before
    a GroupNorm with one channel per group: the norm subtracts them exactly) into a step of
    up to ~lr whose sign is the rounding noise's. Those entries cannot agree between two
    summation orders, so they are reported apart; everything else must agree to TOL.
    """
    import toys

    from rdm_jax import model as model_lib
    from rdm_jax import training
    from rdm_jax.data import SequenceConfig, make_sequence_dataset

    mc = toys.tiny_model()
    assert (mc.dim, mc.horizon, mc.n_diffusion_steps) == (8, 8, 10)
    tc = training.TrainConfig(batch_size=8, ema_start=1, ema_decay=0.5)
    planner = model_lib.build_model(mc)
    dataset = make_sequence_dataset(
        toys.line_dataset(n_episodes=16, length=24),
        SequenceConfig(horizon=8, max_path_length=24, normalizer="limits"),
    )
    ds = sharding.replicate(dataset, mesh)

    def run(step, n_steps, on_mesh):
        state = training.init_train_state(mc, tc)
        state = sharding.replicate(state, mesh) if on_mesh else state
        history = []
        for _ in range(n_steps):
            state, metrics = step(state, ds if on_mesh else dataset)
            history.append(metrics)
        return state, history

    ref_step = training.make_train_step(planner, tc)
    sharded_step = sharding.make_sharded_train_step(planner, tc, mesh)
    ref_1, ref_1_m = run(ref_step, 1, False)
    sh_1, sh_1_m = run(sharded_step, 1, True)
    b1 = 0.9  # optax.adam's default β1 (training.make_optimizer: no clipping by default)
    assert tc.grad_clip_norm == 0

    def gradient(state):  # opt_state = (ScaleByAdamState(count, mu, nu), EmptyState())
        return jax.tree.map(lambda m: np.asarray(m, np.float64) / (1 - b1), state.opt_state[0].mu)

    grad, sh_grad = gradient(ref_1), gradient(sh_1)
    noise = jax.tree.map(lambda g: np.abs(g) < 1e-6, grad)  # zero up to rounding

    def split_diff(a, b):
        """(max |a − b| off the noise entries, max |a − b| on them)."""
        d = jax.tree.map(lambda x, y: np.abs(np.asarray(x) - np.asarray(y)), a, b)
        off = max(float(np.max(np.where(m, 0, x), initial=0)) for x, m in _pairs(d, noise))
        on = max(float(np.max(np.where(m, x, 0), initial=0)) for x, m in _pairs(d, noise))
        return off, on

    ref_state, ref_hist = run(ref_step, TRAIN_STEPS, False)
    state, hist = run(sharded_step, TRAIN_STEPS, True)
    again, _ = run(sharded_step, TRAIN_STEPS, True)
    # The same initial state at another step count: another batch and noise key.
    moved = training.init_train_state(mc, tc).replace(step=jnp.int32(5))
    _, moved_metrics = sharded_step(sharding.replicate(moved, mesh), ds)
    params_off, params_on = split_diff(ref_state.params, state.params)
    ema_off, ema_on = split_diff(ref_state.ema_params, state.ema_params)
    rel_metrics = _rel_metrics_diff(ref_hist, hist)
    hlo = sharded_step.lower(sharding.replicate(ref_state, mesh), ds).compile().as_text()
    leaf = jax.tree.leaves(state.params)[0]
    try:
        sharding.make_sharded_train_step(planner, training.TrainConfig(batch_size=6), mesh)
        bad_batch_error = ""
    except ValueError as e:
        bad_batch_error = str(e)
    return dict(
        grad_diff=_max_diff(grad, sh_grad),
        first_metrics_rel_diff=_rel_metrics_diff(ref_1_m, sh_1_m),
        grad_max=max(float(np.abs(g).max()) for g in jax.tree.leaves(grad)),
        noise_entries=int(sum(m.sum() for m in jax.tree.leaves(noise))),
        total_entries=int(sum(m.size for m in jax.tree.leaves(noise))),
        adam_params_diff=params_off,
        adam_params_noise_diff=params_on,
        adam_ema_diff=ema_off,
        adam_ema_noise_diff=ema_on,
        adam_opt_diff=_max_diff(ref_state.opt_state, state.opt_state),
        adam_metrics_rel_diff=rel_metrics,
        learning_rate=tc.learning_rate,
        loss_change=abs(float(ref_hist[-1]["loss"]) - float(ref_hist[0]["loss"])),
        train_step=int(state.step),
        train_repeat_diff=_max_diff(state, again),
        train_other_key_loss_rel_diff=abs(float(moved_metrics["loss"]) - float(hist[0]["loss"]))
        / abs(float(hist[0]["loss"])),
        train_params_replicated=bool(leaf.sharding.is_fully_replicated),
        train_params_devices=len(leaf.sharding.device_set),
        train_hlo_all_reduce="all-reduce" in hlo,
        bad_batch_error=bad_batch_error,
    )


def _pairs(a, b):
    return zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)


def _child_sweep_checks(mesh) -> dict:
    """Sharded vs one-device sweeps of the oracle planner (tests/toys.py)."""
    import toys

    from rdm_jax import rollout
    from rdm_jax.envs.wrappers import InterventionWrapper

    env = InterventionWrapper(toys.POINT, random=(0.3, "shift", 0.2))  # varied decisions
    episode_fn = rollout.make_episode_fn(env, toys.make("rdm"), 9)
    traces = []

    def counted(params, key):
        traces.append(1)  # Python side effect: runs once per trace
        return episode_fn(params, key)

    out = {}
    for mode, b in (("map", 8), ("vmap", 6)):  # 6 is padded to 8 and trimmed
        keys = jax.random.split(jax.random.PRNGKey(3), b)
        ref = jax.jit(lambda p, k, m=mode: rollout.RUNNERS[m].run(episode_fn, p, k))(toys.P, keys)
        got = sharding.run_sharded(counted, toys.P, keys, mesh, mode)
        name = f"{mode}{b}"
        out[f"sweep_{name}_diff"] = _max_diff(ref, got)
        out[f"sweep_{name}_batch"] = int(got.obs.shape[0])
        # Episodes differ from each other, so a permutation would show in the diff.
        obs = np.asarray(got.obs)
        out[f"sweep_{name}_distinct"] = len({obs[i].tobytes() for i in range(b)})
        out[f"sweep_{name}_decisions"] = len(set(np.asarray(got.decision).ravel().tolist()))
        if b == 8:  # no padding: the output is sharded, device i holds episodes 2i, 2i+1
            shards = sorted(got.obs.addressable_shards, key=lambda s: s.index[0].start)
            per = b // N_DEVICES
            out["sweep_shard_rows"] = [int(s.data.shape[0]) for s in shards]
            out["sweep_shard_order_diff"] = max(
                _max_diff(s.data, ref.obs[i * per : (i + 1) * per]) for i, s in enumerate(shards)
            )
            out["sweep_shard_devices"] = len({s.device for s in shards})
    before = len(traces)
    sharding.run_sharded(counted, toys.P, jax.random.split(jax.random.PRNGKey(4), 6), mesh, "map")
    out["sweep_retraces"] = len(traces) - before
    out.update(_child_scheduler_checks(mesh, env))
    return out


def _child_scheduler_checks(mesh, env) -> dict:
    """`shard_batched` over the scheduler vs the scheduler run on each device's block."""
    import toys

    from rdm_jax import scheduler

    run = scheduler.make_scheduler(env, toys.make("rdm"), 9)
    keys = jax.random.split(jax.random.PRNGKey(5), 8)
    log, stats = sharding.shard_batched(run, mesh)(toys.P, keys)
    per = 8 // N_DEVICES
    blocks = [run(toys.P, keys[i * per : (i + 1) * per]) for i in range(N_DEVICES)]
    ref_log = jax.tree.map(lambda *x: np.concatenate(x), *[b[0] for b in blocks])
    out = {"sched_diff": _max_diff(ref_log, log)}
    out["sched_rows"] = np.asarray(stats.rows_needed).tolist()
    out["sched_ref_rows"] = [int(b[1].rows_needed) for b in blocks]
    out["sched_distinct"] = len({np.asarray(log.obs)[i].tobytes() for i in range(8)})
    try:
        sharding.shard_batched(run, mesh)(toys.P, keys[:6])
        out["sched_bad_batch"] = ""
    except ValueError as e:
        out["sched_bad_batch"] = str(e)
    return out


def _child_checks() -> dict:
    """Entry point of the 4-device subprocess; returns JSON-serializable measurements."""
    cache = os.environ.get("RDM_JAX_TEST_CACHE", os.path.join(TESTS_DIR, "..", ".jax_cache"))
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    mesh = sharding.make_mesh()
    out = dict(devices=len(jax.devices()), mesh_shards=sharding.num_shards(mesh))
    out.update(_child_train_checks(mesh))
    out.update(_child_sweep_checks(mesh))
    return out


@pytest.fixture(scope="module")
def child():
    flags = os.environ.get("XLA_FLAGS", "")
    env = dict(
        os.environ,
        XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={N_DEVICES}".strip(),
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([TESTS_DIR, os.environ.get("PYTHONPATH", "")]),
    )
    code = "import json, test_sharding as t; print('RESULT ' + json.dumps(t._child_checks()))"
    proc = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        cwd=TESTS_DIR,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-6000:]
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    assert lines, proc.stdout[-3000:]
    return json.loads(lines[-1][len("RESULT ") :])


def test_child_sees_four_devices(child):
    assert child["devices"] == N_DEVICES
    assert child["mesh_shards"] == N_DEVICES


def test_sharded_gradients_equal_unsharded(child):
    # Adam's first moment after one step, mu_1 / (1 − β1) = g (sharded and unsharded).
    # Relative to the largest gradient entry: the two sides sum the batch in different
    # orders (4 shards of 2 vs 8 rows), and float32 reassociation through the conv backward
    # moved entries by up to 1.2e-5 = 8e-6 × grad_max on an AMD EPYC (AVX2) host, against
    # < 1e-5 on the Xeon (AVX-512) before. A wrong mean (one shard, wrong count) is O(g).
    assert child["grad_diff"] < GRAD_RTOL * child["grad_max"], child
    assert child["first_metrics_rel_diff"] < TOL, child["first_metrics_rel_diff"]
    assert child["grad_max"] > 0.1  # a real gradient, not a trivially zero one


def test_sharded_adam_steps_equal_unsharded(child):
    assert child["train_step"] == TRAIN_STEPS
    assert child["loss_change"] > 0  # the steps did change something
    assert child["adam_metrics_rel_diff"] < TOL
    assert child["adam_opt_diff"] < TOL
    assert child["adam_params_diff"] < TOL, child["adam_params_diff"]
    assert child["adam_ema_diff"] < TOL
    # Entries whose gradient is zero up to rounding (|g| < 1e-6) get sign-of-noise Adam
    # steps: a small fraction, each bounded by Adam's step bound lr·(1−β1)/√(1−β2)
    # = 3.16·lr per step (Kingma & Ba 2015, §2.1; β1 = 0.9, β2 = 0.999) and the EMA (a
    # convex combination of iterates) by the same.
    assert child["noise_entries"] < 0.05 * child["total_entries"]
    bound = TRAIN_STEPS * 3.17 * child["learning_rate"]
    assert child["adam_params_noise_diff"] <= bound
    assert child["adam_ema_noise_diff"] <= bound


def test_sharded_train_step_is_deterministic_and_data_parallel(child):
    assert child["train_repeat_diff"] == 0.0  # same key => bit-identical
    # Another key (the first step's state at step 5): another batch and noise, another loss.
    assert child["train_other_key_loss_rel_diff"] > 1e-3
    # State stays replicated on all 4 devices; the gradient mean became an all-reduce.
    assert child["train_params_replicated"]
    assert child["train_params_devices"] == N_DEVICES
    assert child["train_hlo_all_reduce"]


def test_batch_not_divisible_is_a_clear_error(child):
    msg = child["bad_batch_error"]
    assert "batch_size=6" in msg and "expected a multiple of 4" in msg, msg


@pytest.mark.parametrize("name", ["map8", "vmap6"])
def test_sharded_sweep_equals_one_device(child, name):
    b = int(name[-1])
    assert child[f"sweep_{name}_batch"] == b  # padding trimmed
    assert child[f"sweep_{name}_diff"] < TOL
    assert child[f"sweep_{name}_distinct"] == b  # order is checked by distinct episodes
    assert child[f"sweep_{name}_decisions"] > 1  # replans happened


def test_sharded_sweep_places_blocks_in_device_order(child):
    assert child["sweep_shard_rows"] == [2] * N_DEVICES
    assert child["sweep_shard_devices"] == N_DEVICES
    assert child["sweep_shard_order_diff"] < TOL
    # A second call (6 keys, padded to the same 8) reuses the compiled runner.
    assert child["sweep_retraces"] == 0


def test_sharded_scheduler_equals_the_scheduler_on_each_block(child):
    assert child["sched_diff"] < TOL
    assert child["sched_distinct"] == 8  # episodes differ, so a permutation would show
    assert child["sched_rows"] == child["sched_ref_rows"]  # one total per device, in order
    assert child["sched_rows"][0] > 0
    assert "keys has 6 episodes; expected a multiple of the 4 devices" in child["sched_bad_batch"]


def test_make_mesh_single_device_and_errors():
    mesh = sharding.make_mesh()
    assert dict(mesh.shape) == {sharding.DATA_AXIS: len(jax.devices())}
    assert mesh.axis_types == (jax.sharding.AxisType.Auto,)
    with pytest.raises(ValueError, match="devices is empty"):
        sharding.make_mesh([])
    with pytest.raises(ValueError, match=r"Unknown runner mode 'pmap'"):
        sharding.make_sharded_runner(lambda p, k: None, mesh, mode="pmap")
    other = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
    with pytest.raises(ValueError, match="expected an axis 'data'"):
        sharding.num_shards(other)


def test_pad_keys():
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    padded = rollout.pad_keys(keys, 4)
    assert padded.shape == (8, *keys.shape[1:])
    np.testing.assert_array_equal(padded[:6], keys)
    np.testing.assert_array_equal(padded[6:], jnp.stack([keys[-1], keys[-1]]))
    assert rollout.pad_keys(keys, 3) is keys
    with pytest.raises(ValueError, match="at least one"):
        rollout.pad_keys(keys[:0], 4)
