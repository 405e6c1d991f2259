"""Hopper / Walker2d with native MuJoCo physics behind the same brax `Env` (a CPU backend).

`NativeLocomotionEnv` is `locomotion.LocomotionEnv` with one change: the FRAME_SKIP physics
steps run in native MuJoCo (float64, the gym XML as shipped) through `jax.pure_callback`
instead of MJX. Observation, reward, termination and reset are the parent's JAX code, so the
env still jits, vmaps and scans (brax PPO trains on it unchanged); only the physics leaves
XLA. The carried `pipeline_state` is a small `NativeData` (qpos, qvel and the solver's warm
start), so a step is a pure function of the state: the same state and action give the same
next state, and a trajectory equals gymnasium's sequential stepping of the same XML (tested
against `mujoco.mj_step` directly).

Why: on a CPU, MJX runs every solver and line-search iteration for every env (~260
env-steps/s per env with the gym solver settings), while native MuJoCo steps hopper in tens
of microseconds. Use it for CPU training of behavior policies (`behavior.train_ppo(...,
env=...)`) and CPU rollouts; it does not run on an accelerator (the callback returns to the
host every step). Batched calls (under `vmap`) arrive as one callback that steps every env in
a loop split over `num_threads` threads (MuJoCo releases the GIL inside `mj_step`).

`BatchedNativeLocomotionEnv` (backend "native_batched") is the same env whose callback hands
the whole batch to ONE `mujoco.batch.Batch.step` call: MuJoCo's C++ batch stepper loads each
env's state row (mjSTATE_INTEGRATION: qpos, qvel, warm start, ctrl, ...) into an MjData,
runs FRAME_SKIP `mj_step`s on its own threads and writes the rows back, with no Python per
env. Its results are bit-identical to a loop of `mj_step` over one MjData per env, so it
returns the "native" backend's states, observations, rewards and dones bit for bit (tested).
It saves the per-env Python work (~8 us an env on a 2-core AMD EPYC) and, at batch 1, the
hand-off to a worker thread (~20 us); the physics itself (~40 us a hopper env step there)
is the same, so per tick it costs ~B x that / threads (docs/performance_physics.md).
Both backends turn off the stage timer that MuJoCo's Python bindings install for
`mjData.timer` (`_DefaultTimer`: 26-38 % of a hopper step on a 2-core AMD EPYC; a timer
set with `mujoco.set_mjcb_time` is kept). Both skip the rows a batched caller marks unused
(`enums.PHYSICS_ACTIVE` False in the state's info; the scheduler marks its padding rows):
those rows' physics state comes back as it went in.
`mujoco.rollout` cannot do this: it returns mjSTATE_FULLPHYSICS states, which omit the
solver warm start that the next step starts from. `mujoco.batch` ships with recent MuJoCo
(tested with 4.2.0); where it is missing, `make_native_locomotion(..., batched=True)` raises
an ImportError that says so.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import functools
import glob
import os
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from rdm_jax.enums import PhysicsBackend
from rdm_jax.envs import locomotion

_STACK_BYTES = 64 * 1024 * 1024  # C stack of the stepping threads


def libmujoco_path() -> str | None:
    """Path of the MuJoCo library the `mujoco` package loaded (it exports `mjcb_time`), or
    None where none is found next to the package."""
    folder = os.path.dirname(mujoco.__file__)
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        for path in sorted(glob.glob(os.path.join(folder, pattern))):
            try:
                ctypes.c_void_p.in_dll(ctypes.CDLL(path), "mjcb_time")
                return path
            except (OSError, ValueError):
                continue
    return None


class _DefaultTimer:
    """Turns off the per-stage timer that MuJoCo's Python bindings install (see `drop`).

    `mj_step` reads the clock through the global `mjcb_time` callback around every stage of
    the pipeline (for `mjData.timer` profiling). MuJoCo itself leaves `mjcb_time` NULL (no
    timing); the Python bindings set it to their own steady-clock function (MuJoCo 4.2.0 on
    import; newer sources whenever an `MjData` is created while it is NULL). On a 2-core AMD
    EPYC VM those clock reads took 26-38 % of a hopper step inside `mujoco.batch`, with the
    same states bit for bit (docs/performance.md, "Physics as an XLA FFI call"). The native
    backends therefore set `mjcb_time` back to NULL before they step, but only while it
    holds the bindings' own timer: a timer installed with `mujoco.set_mjcb_time` is left
    alone. `mjData.timer` then stays zero.
    """

    def __init__(self):
        self._slot = None  # ctypes view of libmujoco's global `mjcb_time`, or None
        self._default = None  # address of the bindings' timer function
        path = libmujoco_path()
        if path is None:
            return  # no library found where the wheel keeps it: leave timing as it is
        lib = ctypes.CDLL(path)  # the already-loaded copy: the same globals
        slot = ctypes.c_void_p.in_dll(lib, "mjcb_time")
        if mujoco.get_mjcb_time() is not None:
            return  # a user's timer is installed, so the bindings' own address is unknown
        saved = slot.value
        if saved is None:  # bindings that install their timer with the first MjData
            mujoco.MjData(mujoco.MjModel.from_xml_string("<mujoco/>"))
            self._default = slot.value
            slot.value = saved
        else:  # installed on import: NULL unless `set_mjcb_time` is used
            self._default = saved
        if self._default is not None:
            self._slot = slot

    def drop(self) -> None:
        """Sets `mjcb_time` to NULL if it holds the bindings' default timer (~1 us)."""
        if self._slot is not None and self._slot.value == self._default:
            self._slot.value = None

    @property
    def default(self) -> int | None:
        """Address of the bindings' timer function (None where it was not found)."""
        return self._default


_DEFAULT_TIMER = _DefaultTimer()


@struct.dataclass
class NativeData:
    """The physics state carried by `NativeLocomotionEnv` (one env; batch with vmap).

    Attributes:
      qpos: [nq] float32 joint positions.
      qvel: [nv] float32 joint velocities.
      qacc_warmstart: [nv] float32 solver warm start (MuJoCo carries it between steps).
    """

    qpos: jax.Array
    qvel: jax.Array
    qacc_warmstart: jax.Array


class _NativeStepper:
    """Steps batches of (qpos, qvel, warm start, ctrl) in native MuJoCo, thread-parallel."""

    def __init__(self, mj_model: mujoco.MjModel, frame_skip: int, num_threads: int):
        self.model = mj_model
        self.frame_skip = frame_skip
        self.num_threads = max(1, num_threads)
        self._local = threading.local()
        # MuJoCo runs in our own threads with a large C stack: called directly on XLA's
        # callback thread, mj_step crashed (segfault) inside scanned, wrapped envs.
        old = threading.stack_size(_STACK_BYTES)
        try:
            self._pool = concurrent.futures.ThreadPoolExecutor(self.num_threads)
            # Threads start lazily; start them now, while the stack size is set.
            list(self._pool.map(lambda _: self._data(), range(self.num_threads)))
        finally:
            threading.stack_size(old)

    def _data(self) -> mujoco.MjData:
        data = getattr(self._local, "data", None)
        if data is None:
            data = self._local.data = mujoco.MjData(self.model)
        return data

    def _run(self, qpos, qvel, warm, ctrl, out, rows) -> None:
        """Steps `rows` (indices) of the inputs, writing [qpos, qvel, warm start] to `out`."""
        d = self._data()
        nq, nv = self.model.nq, self.model.nv
        for i in rows:
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            d.qacc_warmstart[:] = warm[i]
            d.ctrl[:] = ctrl[i]
            mujoco.mj_step(self.model, d, nstep=self.frame_skip)
            out[i, :nq] = d.qpos
            out[i, nq : nq + nv] = d.qvel
            out[i, nq + nv :] = d.qacc_warmstart

    def __call__(self, qpos, qvel, warm, ctrl, active=None) -> np.ndarray:
        """[..., nq], [..., nv], [..., nv], [..., nu] -> [..., nq + 2 nv] float32.

        `active` [...] bool (or None: all): rows marked False are not stepped; their
        output is their input state.
        """
        args = [np.asarray(x, np.float64) for x in (qpos, qvel, warm, ctrl)]
        lead = np.broadcast_shapes(*(x.shape[:-1] for x in args))
        qpos, qvel, warm, ctrl = (
            np.broadcast_to(x, lead + x.shape[-1:]).reshape(-1, x.shape[-1]) for x in args
        )
        n = qpos.shape[0]
        out = np.concatenate([qpos, qvel, warm], axis=1)
        rows = _active_rows(active, lead, n)
        _DEFAULT_TIMER.drop()  # at every call: some bindings re-install it with an MjData
        if len(rows) < 2 * self.num_threads:
            self._pool.submit(self._run, qpos, qvel, warm, ctrl, out, rows).result()
        else:
            chunks = np.array_split(rows, self.num_threads)
            futures = [self._pool.submit(self._run, qpos, qvel, warm, ctrl, out, c) for c in chunks]
            for f in futures:
                f.result()
        return out.astype(np.float32).reshape(*lead, -1)


def _unpack(stepper, packed) -> np.ndarray:
    """`stepper(qpos, qvel, warm, ctrl, active)` of one packed operand [..., nq + 2 nv + nu + 1]
    (the last column is 1 for an active row), as `physics_step`'s callback passes it."""
    x = np.asarray(packed)
    nq, nv = stepper.model.nq, stepper.model.nv
    cuts = np.cumsum([nq, nv, nv, stepper.model.nu])
    qpos, qvel, warm, ctrl, active = np.split(x, cuts, axis=-1)
    return stepper(qpos, qvel, warm, ctrl, active[..., 0] != 0)


def _active_rows(active, lead: tuple, n: int) -> np.ndarray:
    """[k] int indices of the rows to step: those `active` marks (None: all n)."""
    if active is None:
        return np.arange(n)
    return np.flatnonzero(np.broadcast_to(np.asarray(active, bool), lead).reshape(n))


class _BatchStepper:
    """Steps batches of (qpos, qvel, warm start, ctrl) with one `mujoco.batch.Batch` call.

    Batches of n simulations are kept per batch size n seen (a jitted program calls with a
    fixed n), one for each call in flight at once: the devices of a sharded run call from
    their own threads and never wait for each other's step. Every call starts each row from
    the model's reset state with the given qpos, qvel, warm start and ctrl, so a step is a
    pure function of its inputs, as in `_NativeStepper` (whose reused MjData differs only in
    `time`, which these models ignore).
    """

    def __init__(self, mj_model: mujoco.MjModel, frame_skip: int, num_threads: int):
        try:
            from mujoco import batch as mj_batch
        except ImportError as e:  # older MuJoCo releases have no batch stepper
            raise ImportError(
                f"backend 'native_batched' needs mujoco.batch, which MuJoCo "
                f"{mujoco.__version__} lacks (tested with 4.2.0); use backend 'native'."
            ) from e
        self._batch_cls = mj_batch.Batch
        self.model = mj_model
        self.frame_skip = frame_skip
        self.num_threads = max(1, num_threads)
        # Idle Batches per size n. A Batch must not be used from two threads at once, but
        # callers on different threads (one per device of a sharded run) must not wait for
        # each other either: each call takes an idle Batch, or builds one, and returns it.
        self._idle: dict[int, list[tuple]] = {}
        self._lock = threading.Lock()  # guards `_idle` only, never a step
        # One small batch now, so that a broken install fails at construction, not mid-jit.
        self._put(self._take(1))

    def _take(self, n: int) -> tuple:
        """An idle (batch, reset rows [n, nstate], qpos, qvel, warm start, ctrl views)."""
        with self._lock:
            idle = self._idle.setdefault(n, [])
            if idle:
                return idle.pop()
        # Threads include the caller's; more threads than envs would idle.
        batch = self._batch_cls(self.model, nsim=n, nthread=min(self.num_threads, n))
        batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)  # the model's default state
        views = [batch.bind(f) for f in ("qpos", "qvel", "qacc_warmstart", "ctrl")]
        return (batch, batch.state.copy(), *views)

    def _put(self, entry: tuple) -> None:
        """Returns a Batch taken with `_take` to the idle ones of its size."""
        with self._lock:
            self._idle[entry[0].nsim].append(entry)

    def __call__(self, qpos, qvel, warm, ctrl, active=None) -> np.ndarray:
        """[..., nq], [..., nv], [..., nv], [..., nu] -> [..., nq + 2 nv] float32.

        `active` [...] bool (or None: all): rows marked False are not stepped; their
        output is their input state.
        """
        args = [np.asarray(x) for x in (qpos, qvel, warm, ctrl)]
        lead = np.broadcast_shapes(*(x.shape[:-1] for x in args))
        args = [np.broadcast_to(x, lead + x.shape[-1:]).reshape(-1, x.shape[-1]) for x in args]
        n = args[0].shape[0]
        rows = _active_rows(active, lead, n)
        entry = self._take(n)
        _DEFAULT_TIMER.drop()
        try:
            batch, reset_rows, *views = entry
            batch.state[:] = reset_rows
            for view, x in zip(views, args, strict=True):
                view[:] = x  # float32 -> float64, as `_NativeStepper`'s np.asarray
            if len(rows):
                batch.step(ids=None if len(rows) == n else rows, nstep=self.frame_skip)
            out = np.concatenate(views[:3], axis=1).astype(np.float32)
        finally:
            self._put(entry)
        return out.reshape(*lead, -1)


class NativeLocomotionEnv(locomotion.LocomotionEnv):
    """`LocomotionEnv` whose physics is native MuJoCo via a host callback (CPU only).

    Attributes (beyond the parent's): num_threads, threads stepping a batch.
    """

    _stepper_cls = _NativeStepper  # steps a batch: [..., nq], [..., nv] x 2, [..., nu]
    _calling_thread_only = False  # True: a call steps on the thread that makes it

    def __init__(
        self,
        name: str,
        physics: str = "gym",
        reset_noise_scale: float = 5e-3,
        num_threads: int | None = None,
    ):
        if self._calling_thread_only and num_threads not in (None, 1):
            raise ValueError(
                f"backend {self.backend.value!r} steps a call's rows on the XLA thread that "
                f"makes it, so num_threads must be 1 or None; got {num_threads!r}. For "
                "several cores, run one host device per core (sharding.shard_batched)."
            )
        super().__init__(name, physics, reset_noise_scale)
        default = 1 if self._calling_thread_only else os.cpu_count() or 1
        self.num_threads = int(num_threads or default)
        self._make_stepper()

    def _make_stepper(self) -> None:
        """Builds what `_physics_call` steps with (here a `_stepper_cls` stepper)."""
        self._stepper = self._stepper_cls(self.mj_model, locomotion.FRAME_SKIP, self.num_threads)

    @property
    def backend(self) -> PhysicsBackend:
        """Always "native" (MuJoCo C library through a host callback)."""
        return PhysicsBackend.NATIVE

    def initial_data(self, qpos: jax.Array, qvel: jax.Array) -> NativeData:
        """The parent's reset draws qpos / qvel; the state starts with a zero warm start."""
        return NativeData(qpos, qvel, jnp.zeros_like(qvel))

    def physics_step(
        self, data: NativeData, ctrl: jax.Array, active: jax.Array | None = None
    ) -> NativeData:
        """FRAME_SKIP native `mj_step`s of `ctrl` [action_size] (`_physics_call`: a callback).

        With `active` False ([] bool, `enums.PHYSICS_ACTIVE`) the row is not stepped
        and `data` comes back unchanged; a batch's callback steps only the active rows.
        """
        nq, nv = self.mj_model.nq, self.mj_model.nv
        out_shape = jax.ShapeDtypeStruct((nq + 2 * nv,), jnp.float32)
        flag = jnp.ones((1,), jnp.float32) if active is None else jnp.asarray(active)[None]
        # One operand, not five: each operand of a callback costs a host transfer (~30 us
        # on a 2-core AMD EPYC), about as much as the Python of a whole batch step.
        parts = (data.qpos, data.qvel, data.qacc_warmstart, ctrl, flag)
        packed = jnp.concatenate([jnp.asarray(x, jnp.float32) for x in parts], axis=-1)
        out = self._physics_call(packed, out_shape)
        return NativeData(out[..., :nq], out[..., nq : nq + nv], out[..., nq + nv :])

    def _physics_call(self, packed: jax.Array, out_shape: jax.ShapeDtypeStruct) -> jax.Array:
        """The host callback: packed [..., nq + 2 nv + nu + 1] -> [..., nq + 2 nv] float32."""
        return jax.pure_callback(
            functools.partial(_unpack, self._stepper),
            out_shape,
            packed,
            vmap_method="broadcast_all",  # the callback gets [batch, ...] arrays
        )


class BatchedNativeLocomotionEnv(NativeLocomotionEnv):
    """`NativeLocomotionEnv` whose batch steps in one `mujoco.batch` call (see the module doc).

    Same states, observations, rewards and dones as `NativeLocomotionEnv`, bit for bit.
    """

    _stepper_cls = _BatchStepper

    @property
    def backend(self) -> PhysicsBackend:
        """Always "native_batched" (MuJoCo's batch stepper through a host callback)."""
        return PhysicsBackend.NATIVE_BATCHED


def check_name(name: str) -> None:
    """Raises ValueError unless `name` is a locomotion env with native physics."""
    if name not in locomotion.SPECS:
        raise ValueError(
            f"Unknown locomotion env {name!r}; expected one of {sorted(locomotion.SPECS)}."
        )


def make_native_locomotion(
    name: str,
    physics: str = "gym",
    reset_noise_scale: float = 5e-3,
    num_threads: int | None = None,
    batched: bool = False,
) -> NativeLocomotionEnv:
    """A native-physics hopper / walker2d (see the module doc).

    Args:
      name: "hopper" or "walker2d".
      physics: XML options, a key of `locomotion.PHYSICS` ("gym" = gymnasium's).
      reset_noise_scale: as `locomotion.make_locomotion`.
      num_threads: threads stepping a batch (default: the CPU count).
      batched: a `BatchedNativeLocomotionEnv` (one `mujoco.batch` call per batched step;
        backend "native_batched") instead of a `NativeLocomotionEnv`.

    Raises:
      ValueError: unknown name or physics.
      ImportError: `batched` on a MuJoCo without `mujoco.batch`.
    """
    check_name(name)
    cls = BatchedNativeLocomotionEnv if batched else NativeLocomotionEnv
    return cls(name, physics, reset_noise_scale, num_threads)
