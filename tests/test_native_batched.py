"""Backends "native_batched" (`envs.native.BatchedNativeLocomotionEnv`) and "native_ffi"
(`envs.native_ffi.FfiNativeLocomotionEnv`): bit-compatibility with the "native" backend,
determinism, vmap = single runs, skipped rows, backend selection and its errors. The
FFI handler's own build and errors: tests/test_native_ffi.py."""

import ctypes

import jax
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_wrappers
from threads import run_at_once  # tests/ is on sys.path

from rdm_jax import envs
from rdm_jax.envs import PhysicsBackend, native

STEPS = 30  # random actions topple the hopper within this, so contacts and dones are covered


@pytest.fixture(scope="module", params=["native_batched", "native_ffi"])
def pair(request):
    """(native, the other backend) hoppers; the native one (and native_batched) on 2
    threads, so a batch of 4 is split over threads; native_ffi steps on the caller's."""
    other = envs.make("hopper", backend=request.param, num_threads=_threads(request.param))
    return native.make_native_locomotion("hopper", num_threads=2), other


def _threads(backend: str) -> int:
    """Stepping threads for a backend: 2 where a batch can be split, 1 for native_ffi."""
    return 1 if backend == "native_ffi" else 2


def _episode(env, key):
    """One env, STEPS random actions: (obs, reward, done, qpos, qvel, warm start) [T, ...]."""
    state = env.reset(key)

    def body(s, k):
        s = env.step(s, jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0))
        d = s.pipeline_state
        return s, (s.obs, s.reward, s.done, d.qpos, d.qvel, d.qacc_warmstart)

    return jax.lax.scan(body, state, jax.random.split(jax.random.fold_in(key, 1), STEPS))[1]


def _assert_bits_equal(a, b):
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("batch", [None, 1, 4])
def test_bit_compatible_with_native(pair, batch):
    """Same keys and actions: the same obs, rewards, dones and physics state, bit for bit,
    unbatched and under vmap at B = 1 and B = 4."""
    old, new = pair
    key = jax.random.PRNGKey(3)
    keys = key if batch is None else jax.random.split(key, batch)
    run = _episode if batch is None else jax.vmap(_episode, in_axes=(None, 0))
    ref = jax.jit(lambda k: run(old, k))(keys)
    got = jax.jit(lambda k: run(new, k))(keys)
    _assert_bits_equal(ref, got)
    done = np.asarray(got[2])
    assert done.shape == ((STEPS,) if batch is None else (batch, STEPS))
    assert done.any() and np.all(np.isfinite(np.asarray(got[0])))


def test_bit_compatible_in_brax_training_wrappers(pair):
    """vmap + episode limit + auto-reset (what PPO and the benchmark compile), B = 4."""
    b = 4

    def rollout(env, key):
        wrapped = brax_wrappers.wrap(env, episode_length=12, action_repeat=1)
        state = wrapped.reset(jax.random.split(key, b))

        def body(s, k):
            s = wrapped.step(s, jax.random.uniform(k, (b, 3), minval=-1.0, maxval=1.0))
            return s, (s.obs, s.reward, s.done)

        return jax.lax.scan(body, state, jax.random.split(key, STEPS))[1]

    old, new = pair
    key = jax.random.PRNGKey(5)
    got = jax.jit(lambda k: rollout(new, k))(key)
    _assert_bits_equal(jax.jit(lambda k: rollout(old, k))(key), got)
    assert float(np.asarray(got[2]).sum()) >= b  # episodes ended and were reset


def test_deterministic(pair):
    """Same key, same episodes bit for bit; another key, other episodes."""
    new = pair[1]
    run = jax.jit(jax.vmap(lambda k: _episode(new, k)))
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    first = run(keys)
    _assert_bits_equal(first, run(keys))
    other = run(jax.random.split(jax.random.PRNGKey(8), 4))
    assert not np.array_equal(np.asarray(first[0]), np.asarray(other[0]))


def test_vmap_of_b_envs_equals_b_single_runs(pair):
    """vmap over 4 episodes (one callback per tick) = lax.map over them (one env per
    callback, the "map" runner's shape) = 4 separate unbatched runs; also nested vmap."""
    new = pair[1]
    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    batched = jax.jit(jax.vmap(lambda k: _episode(new, k)))(keys)
    mapped = jax.jit(lambda ks: jax.lax.map(lambda k: _episode(new, k), ks))(keys)
    _assert_bits_equal(batched, mapped)
    single = jax.jit(lambda k: _episode(new, k))
    for i in range(keys.shape[0]):
        _assert_bits_equal(jax.tree.map(lambda x, i=i: x[i], batched), single(keys[i]))
    nested = jax.jit(jax.vmap(jax.vmap(lambda k: _episode(new, k))))(keys.reshape(2, 2, -1))
    _assert_bits_equal(batched, jax.tree.map(lambda x: x.reshape(4, *x.shape[2:]), nested))
    # The episodes differ from each other (each env followed its own trajectory).
    assert np.unique(np.asarray(batched[0][:, -1, 0])).size == keys.shape[0]


def test_make_selects_the_backend():
    env = envs.make("walker2d-medium-expert", backend="native_batched", num_threads=1)
    assert isinstance(env, native.BatchedNativeLocomotionEnv)
    assert env.backend == PhysicsBackend.NATIVE_BATCHED == "native_batched"
    env = envs.make("hopper", backend=PhysicsBackend.NATIVE, num_threads=1)
    assert type(env) is native.NativeLocomotionEnv and env.backend == "native"
    assert envs.make("hopper").backend == "mjx"
    assert envs.parse_backend("native_batched") is PhysicsBackend.NATIVE_BATCHED
    assert envs.BACKENDS == ("mjx", "native", "native_batched", "native_ffi")
    env = envs.make("hopper", backend="native_ffi")
    assert type(env).__name__ == "FfiNativeLocomotionEnv" and env.backend == "native_ffi"


def test_bad_backend_names_the_value_and_the_choices():
    choices = r"'mjx', 'native', 'native_batched', 'native_ffi'"
    with pytest.raises(ValueError, match=rf"backend='warp'.*{choices}"):
        envs.make("hopper", backend="warp")
    with pytest.raises(ValueError, match="native-batched"):
        envs.parse_backend("native-batched")
    with pytest.raises(ValueError, match="backend='native_batched' exists for"):
        envs.make("maze2d-umaze", backend="native_batched")


@pytest.mark.parametrize("backend", ["native_batched", "native_ffi"])
def test_walker2d_bit_compatible(backend):
    """Walker2d (6 actuators) through the native steppers, B = 3."""
    old = native.make_native_locomotion("walker2d", num_threads=2)
    new = envs.make("walker2d", backend=backend, num_threads=_threads(backend))
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    run = lambda env: jax.jit(jax.vmap(lambda k: _episode(env, k)))(keys)
    got = run(new)
    _assert_bits_equal(run(old), got)
    assert np.asarray(got[0]).shape == (3, STEPS, 17)


@pytest.mark.parametrize("which", [0, 1], ids=["native", "other"])
def test_inactive_rows_are_not_stepped(pair, which):
    """`enums.PHYSICS_ACTIVE` False in a row's info: that row's physics state comes back
    unchanged; the active rows' next states equal an unmarked step bit for bit."""
    env = pair[which]
    keys = jax.random.split(jax.random.PRNGKey(13), 5)
    state = jax.jit(jax.vmap(env.reset))(keys)
    actions = jax.random.uniform(jax.random.PRNGKey(14), (5, 3), minval=-1.0, maxval=1.0)
    step = jax.jit(jax.vmap(env.step))
    # A few steps first, so the warm starts are not zero.
    for _ in range(3):
        state = step(state, actions)
    active = np.array([True, False, True, False, False])
    marked = state.replace(info={**state.info, envs.PHYSICS_ACTIVE: jax.numpy.asarray(active)})
    got, ref = step(marked, actions), step(state, actions)
    for field in ("qpos", "qvel", "qacc_warmstart"):
        g, r, before = (np.asarray(getattr(s.pipeline_state, field)) for s in (got, ref, state))
        np.testing.assert_array_equal(g[active], r[active])
        np.testing.assert_array_equal(g[~active], before[~active])
        assert not np.array_equal(r[~active], before[~active])  # unmarked, they moved
    np.testing.assert_array_equal(np.asarray(got.obs)[active], np.asarray(ref.obs)[active])
    # No row active: nothing steps; every row active: the unmarked step.
    none = state.replace(info={**state.info, envs.PHYSICS_ACTIVE: jax.numpy.zeros(5, bool)})
    np.testing.assert_array_equal(
        np.asarray(step(none, actions).pipeline_state.qpos), np.asarray(state.pipeline_state.qpos)
    )
    every = state.replace(info={**state.info, envs.PHYSICS_ACTIVE: jax.numpy.ones(5, bool)})
    np.testing.assert_array_equal(
        np.asarray(step(every, actions).pipeline_state.qpos), np.asarray(ref.pipeline_state.qpos)
    )


def test_two_threads_step_at_once_with_the_same_results():
    """Callers on two threads (the devices of a sharded run) step batches of the same size
    concurrently, each on its own `mujoco.batch.Batch`; results equal sequential calls."""
    env = native.make_native_locomotion("hopper", num_threads=2, batched=True)
    stepper = env._stepper
    model = env.mj_model
    rng = np.random.default_rng(0)
    rows = 4
    args = [
        (
            rng.normal(0, 0.01, (rows, model.nq)).astype(np.float32) + model.qpos0,
            rng.normal(0, 0.1, (rows, model.nv)).astype(np.float32),
            np.zeros((rows, model.nv), np.float32),
            rng.uniform(-1, 1, (rows, model.nu)).astype(np.float32),
        )
        for _ in range(2)
    ]
    sequential = [stepper(*a) for a in args]
    got = [None, None]

    def work(i):
        for _ in range(20):
            got[i] = stepper(*args[i])

    run_at_once(work)
    for g, s in zip(got, sequential, strict=True):
        np.testing.assert_array_equal(g, s)
    # A call while another holds a Batch of the size (a step in flight) gets a Batch of its
    # own instead of waiting, and both go back to the idle ones.
    held = stepper._take(rows)
    np.testing.assert_array_equal(stepper(*args[0]), sequential[0])
    stepper._put(held)
    assert len(stepper._idle[rows]) >= 2


@pytest.mark.parametrize("batched", [False, True], ids=["native", "native_batched"])
def test_steps_turn_off_the_bindings_timer_and_keep_a_users(batched):
    """A native step sets `mjcb_time` back to NULL while it holds the Python bindings' own
    timer, and leaves a timer set with `set_mjcb_time` alone."""
    timer = native._DEFAULT_TIMER
    if timer._slot is None:
        pytest.fail("libmujoco's mjcb_time was not found next to the mujoco package")
    env = native.make_native_locomotion("hopper", num_threads=1, batched=batched)
    stepper = env._stepper
    model = env.mj_model
    args = (
        model.qpos0[None].astype(np.float32),
        np.zeros((1, model.nv), np.float32),
        np.zeros((1, model.nv), np.float32),
        np.zeros((1, model.nu), np.float32),
    )
    import mujoco

    timer._slot.value = timer._default  # as the bindings leave it
    before = stepper(*args)
    assert timer._slot.value is None
    # A C function, as `mujoco.batch` accepts no Python callbacks (ctypes keeps it alive).
    users_timer = ctypes.CFUNCTYPE(ctypes.c_double)(lambda: 0.0)
    mujoco.set_mjcb_time(users_timer)
    try:
        users = timer._slot.value
        assert users not in (None, timer._default)
        np.testing.assert_array_equal(stepper(*args), before)  # timing never changes a state
        assert timer._slot.value == users
    finally:
        mujoco.set_mjcb_time(None)
        timer._slot.value = None
