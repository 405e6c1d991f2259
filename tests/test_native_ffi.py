"""Backend "native_ffi" (`envs.native_ffi`): the handler's build and cache, its errors, calls
from two threads at once, and the stage timer. Bit-compatibility with the "native" backend
is tested beside native_batched's in tests/test_native_batched.py."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from threads import run_at_once  # tests/ is on sys.path

from rdm_jax import envs
from rdm_jax.envs import native, native_ffi


@pytest.fixture(scope="module")
def env():
    return envs.make("hopper", backend="native_ffi")


def _states(env, n: int, seed: int):
    """n reset states after 3 random steps (non-zero warm starts), and n actions."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    state = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (n, 3), minval=-1.0, maxval=1.0)
    for _ in range(3):
        state = step(state, actions)
    return state, actions


def test_build_is_cached_and_keyed(tmp_path):
    """A build into an empty folder makes one library; building again reuses it."""
    path = native_ffi.build(str(tmp_path))
    assert os.path.dirname(path) == str(tmp_path) and os.path.getsize(path) > 0
    stamp = os.stat(path).st_mtime_ns
    assert native_ffi.build(str(tmp_path)) == path
    assert os.stat(path).st_mtime_ns == stamp
    assert os.listdir(tmp_path) == [os.path.basename(path)]  # no temporary file left


def test_missing_compiler_names_it_and_the_alternative(tmp_path, monkeypatch):
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    with pytest.raises(RuntimeError, match=r"CXX='/nonexistent/c\+\+'.*native_batched"):
        native_ffi.build(str(tmp_path))
    monkeypatch.delenv("CXX")
    monkeypatch.setattr(native_ffi.shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match=r"needs a C\+\+17 compiler.*native_batched"):
        native_ffi.build(str(tmp_path))
    assert os.listdir(tmp_path) == []


def test_failed_build_shows_the_compiler_output(tmp_path, monkeypatch):
    bad = tmp_path / "bad.cc"
    bad.write_text("this is not C++\n")
    monkeypatch.setattr(native_ffi, "SOURCE", str(bad))
    with pytest.raises(RuntimeError, match=r"building the 'native_ffi' handler failed"):
        native_ffi.build(str(tmp_path / "cache"))
    assert os.listdir(tmp_path / "cache") == []  # the temporary output was removed


def test_threads_other_than_one_are_refused():
    with pytest.raises(ValueError, match="num_threads must be 1 or None; got 4"):
        envs.make("hopper", backend="native_ffi", num_threads=4)
    with pytest.raises(ValueError, match="Unknown locomotion env 'ant'"):
        native_ffi.make_ffi_locomotion("ant")


def test_a_wrong_row_width_is_an_error_not_a_crash(env):
    """The handler checks the packed width against the model (nq + 2 nv + nu + 1)."""
    nq, nv = env.mj_model.nq, env.mj_model.nv
    bad = jnp.zeros((2, nq + 2 * nv + env.mj_model.nu), jnp.float32)  # the flag is missing
    out = jax.ShapeDtypeStruct((2, nq + 2 * nv), jnp.float32)
    with pytest.raises(Exception, match="packed physics state has the wrong minor size"):
        jax.jit(lambda x: env._physics_call(x, out))(bad).block_until_ready()


def test_two_threads_call_at_once_with_the_same_results(env):
    """Two threads run the compiled step at once (as the devices of a sharded run do),
    each call on its own mjData; every result equals the sequential one."""
    states = [_states(env, 4, seed) for seed in (21, 23)]
    step = jax.jit(jax.vmap(env.step))
    sequential = [np.asarray(step(s, a).pipeline_state.qpos) for s, a in states]
    got = [[], []]

    def work(i):
        for _ in range(20):
            got[i].append(np.asarray(step(*states[i]).pipeline_state.qpos))

    run_at_once(work)
    for results, ref in zip(got, sequential, strict=True):
        assert len(results) == 20
        for r in results:
            np.testing.assert_array_equal(r, ref)


def test_the_handler_turns_off_the_bindings_timer(env):
    """A step through the handler sets `mjcb_time` to NULL while it holds the bindings'
    default timer; the state is the same with the timer running or not."""
    timer = native._DEFAULT_TIMER
    if timer._slot is None:
        pytest.fail("libmujoco's mjcb_time was not found next to the mujoco package")
    state, actions = _states(env, 2, 31)
    step = jax.jit(jax.vmap(env.step))
    timer._slot.value = timer._default
    first = np.asarray(step(state, actions).pipeline_state.qpos)
    assert timer._slot.value is None
    np.testing.assert_array_equal(np.asarray(step(state, actions).pipeline_state.qpos), first)


def test_an_unusable_cache_folder_falls_back_to_the_temporary_one(tmp_path, monkeypatch):
    """$RDM_JAX_CACHE under a file cannot be made: the build goes under the temporary
    directory instead; a folder passed explicitly is not replaced."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("RDM_JAX_CACHE", str(blocker / "cache"))
    monkeypatch.setattr(native_ffi.tempfile, "tempdir", str(tmp_path / "tmp"))
    os.makedirs(tmp_path / "tmp")
    path = native_ffi.build()
    assert path.startswith(str(tmp_path / "tmp")) and os.path.getsize(path) > 0
    with pytest.raises(OSError):
        native_ffi.build(str(blocker / "cache"))
