"""Backend "native_ffi": native MuJoCo locomotion physics as an XLA FFI custom call.

`FfiNativeLocomotionEnv` is `native.NativeLocomotionEnv` whose FRAME_SKIP physics steps run
in a small C++ handler (`csrc/native_step.cc`) that XLA calls directly, instead of a
`jax.pure_callback` into Python. The handler loops over the rows of a (vmapped) batch on
the calling XLA thread: it sets qpos, qvel, the warm start and ctrl of an `mjData` from the
row, runs `mj_step` FRAME_SKIP times and writes the state back, as the "native" backend's
Python loop does, so the states, observations, rewards and dones equal that backend's bit
for bit (tested). Rows a batched caller marks unused (`enums.PHYSICS_ACTIVE`) come back
unchanged, as in the other native backends.

Why: a Python callback pays for the GIL, `pure_callback`'s argument conversion and NumPy
work on every call. In a batch-64 scheduler tick on a 2-core AMD EPYC, the physics
callback took ~1.6 ms of which ~0.7 ms was not MuJoCo (docs/performance.md, "Physics as
an XLA FFI call"). With this backend the handler's own code was 0.07 % of such a run's
profile samples; the rest of a call is MuJoCo's.

What it needs and where it runs:
- A C++17 compiler (`$CXX`, else `c++`, `g++` or `clang++` on PATH). The handler is built
  on first use against jaxlib's FFI headers (`jax.ffi.include_dir()`) and the `mujoco`
  wheel's headers and library, and cached under `$RDM_JAX_CACHE` (default
  `~/.cache/rdm_jax`), keyed by the source, the compiler and the jaxlib / MuJoCo versions.
  Without a compiler, building the env raises a RuntimeError that says so; backend
  "native_batched" gives the same results without one.
- CPU programs only: the target is registered for XLA's CPU platform. A planner on a GPU
  with host physics uses "native_batched" (a host callback) instead.
- One thread per call: a call steps its rows on the XLA thread that makes it. To use
  several cores, run one host device per core (`sharding.shard_batched` with
  `XLA_FLAGS=--xla_force_host_platform_device_count=N`); each device calls on its own
  thread with its own `mjData`.
- The handler keeps a copy of the model and one `mjData` per call in flight for the life of
  the process (a compiled program may call it after the env object is gone).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading

import jax
import jaxlib
import mujoco
import numpy as np

from rdm_jax.enums import PhysicsBackend
from rdm_jax.envs import locomotion, native

TARGET = "rdm_jax_native_step"  # the FFI target name registered with XLA (CPU)
SOURCE = os.path.join(os.path.dirname(__file__), "csrc", "native_step.cc")
_FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC", "-w")

_lock = threading.Lock()
_library = None  # the loaded handler library, once built and registered


def _compiler() -> str:
    """The C++ compiler to build with: `$CXX`, else the first of c++ / g++ / clang++."""
    named = os.environ.get("CXX")
    if named:
        found = shutil.which(named)
        if found is None:
            raise RuntimeError(
                f"backend 'native_ffi' builds a C++ handler, but $CXX={named!r} is not an "
                "executable; set CXX to a C++17 compiler or use backend 'native_batched'."
            )
        return found
    for name in ("c++", "g++", "clang++"):
        found = shutil.which(name)
        if found:
            return found
    raise RuntimeError(
        "backend 'native_ffi' builds a C++ handler on first use and needs a C++17 compiler "
        "(c++, g++ or clang++ on PATH, or $CXX); none was found. Install one, or use "
        "backend 'native_batched' (the same results through a host callback)."
    )


def _mujoco_library() -> str:
    """Path of the `mujoco` wheel's shared library (the one the bindings loaded)."""
    path = native.libmujoco_path()
    if path is None:
        folder = os.path.dirname(mujoco.__file__)
        raise RuntimeError(f"no MuJoCo shared library (libmujoco*) found in {folder!r}.")
    return path


def _cache_dir() -> str:
    """Where built handlers are kept: $RDM_JAX_CACHE, else ~/.cache/rdm_jax (`build` falls
    back to a folder under the system's temporary directory if that cannot be made)."""
    return os.environ.get("RDM_JAX_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "rdm_jax"
    )


def build(cache_dir: str | None = None) -> str:
    """Builds the handler library if it is not cached yet; returns its path.

    The file name hashes the source, the compiler, the flags and the jaxlib / MuJoCo
    versions, so a new install builds its own. The library is written to a temporary name
    and renamed, so processes building at once never load a half-written file.

    Raises:
      RuntimeError: no compiler (see `_compiler`), or the build failed (with its output).
    """
    cxx = _compiler()
    mj_lib = _mujoco_library()
    includes = (jax.ffi.include_dir(), os.path.join(os.path.dirname(mujoco.__file__), "include"))
    with open(SOURCE, "rb") as f:
        source = f.read()
    key = hashlib.sha256(
        b"\0".join(
            [source, cxx.encode(), " ".join(_FLAGS).encode(), mj_lib.encode()]
            + [v.encode() for v in (jaxlib.__version__, mujoco.__version__, sys.platform)]
        )
    ).hexdigest()[:16]
    folder = cache_dir or _cache_dir()
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        if cache_dir:  # a folder the caller asked for: say so rather than build elsewhere
            raise
        folder = os.path.join(tempfile.gettempdir(), f"rdm_jax-{os.getuid()}")
        os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"native_step-{key}.so")
    if os.path.exists(path):
        return path
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    cmd = [cxx, *_FLAGS, *(f"-I{d}" for d in includes), SOURCE, "-o", tmp, mj_lib]
    cmd.append(f"-Wl,-rpath,{os.path.dirname(mj_lib)}")
    try:
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(
                f"building the 'native_ffi' handler failed (exit {done.returncode}):\n"
                f"{' '.join(cmd)}\n{done.stderr[-4000:]}"
            )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load() -> ctypes.CDLL:
    """The handler library, built if needed and registered as XLA's CPU target `TARGET`."""
    global _library
    with _lock:
        if _library is None:
            lib = ctypes.CDLL(build())
            lib.rdm_native_stepper_new.restype = ctypes.c_void_p
            lib.rdm_native_stepper_new.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
            jax.ffi.register_ffi_target(
                TARGET, jax.ffi.pycapsule(lib.RdmNativeStep), platform="cpu"
            )
            _library = lib
        return _library


class FfiNativeLocomotionEnv(native.NativeLocomotionEnv):
    """`NativeLocomotionEnv` whose physics is an XLA FFI call into C++ (see the module doc).

    Same states, observations, rewards and dones as `NativeLocomotionEnv`, bit for bit.
    Attributes (beyond the parent's): num_threads, always 1 (the calling thread steps).
    """

    _calling_thread_only = True

    def _make_stepper(self) -> None:
        """The handler's stepper: a copy of the model and its mjData, kept by the library."""
        # The handler drops the bindings' default timer itself before every call.
        timer = native._DEFAULT_TIMER.default
        self._handle = int(
            load().rdm_native_stepper_new(self.mj_model._address, locomotion.FRAME_SKIP, timer)
        )

    @property
    def backend(self) -> PhysicsBackend:
        """Always "native_ffi" (MuJoCo's C library through an XLA FFI call)."""
        return PhysicsBackend.NATIVE_FFI

    def _physics_call(self, packed: jax.Array, out_shape: jax.ShapeDtypeStruct) -> jax.Array:
        """The FFI call: packed [..., nq + 2 nv + nu + 1] -> [..., nq + 2 nv] float32."""
        call = jax.ffi.ffi_call(TARGET, out_shape, vmap_method="broadcast_all")
        return call(packed, stepper=np.int64(self._handle))


def make_ffi_locomotion(
    name: str,
    physics: str = "gym",
    reset_noise_scale: float = 5e-3,
    num_threads: int | None = None,
) -> FfiNativeLocomotionEnv:
    """A native-physics hopper / walker2d stepped by the FFI handler (backend "native_ffi").

    Args: as `native.make_native_locomotion`; num_threads must be 1 or None.

    Raises:
      ValueError: unknown name or physics, or num_threads other than 1 / None.
      RuntimeError: no C++ compiler, or the handler's build failed.
    """
    native.check_name(name)
    return FfiNativeLocomotionEnv(name, physics, reset_noise_scale, num_threads)
