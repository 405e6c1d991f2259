"""Scale-out with JAX's SPMD machinery: data-parallel training and sharded sweeps.

Everything here runs on a 1-D `jax.sharding.Mesh` with one axis, `"data"` (`DATA_AXIS`),
over all devices. Nothing is launched by hand and nothing uses `pmap`: functions are
`jax.jit`-compiled once with `NamedSharding` annotations, and XLA's SPMD partitioner
inserts the collectives.

* Training (`make_sharded_train_step`): parameters, EMA and optimizer state are
  replicated (`P()`); the batch, which the step samples itself from
  `fold_in(step_root, step)` exactly as `training.make_train_step` does, is constrained to
  `P("data")` with `jax.lax.with_sharding_constraint`. Each device gathers and
  differentiates its `B / n` windows; the batch means of the loss become all-reduces of
  the gradient. JAX's random numbers do not depend on sharding (threefry is
  partitionable by default), so the sharded step computes the same function as the
  unsharded one; only the summation order of the reductions differs (float rounding).
  Gradients agree to ~2e-7. Adam turns the rounding noise of a gradient that is exactly
  zero in exact arithmetic (a conv bias right before a one-channel-per-group GroupNorm)
  into a step of up to ~lr of arbitrary sign, so those few entries differ by O(lr); they
  do not affect the network's output (the norm removes them).
* Sweeps (`run_sharded`): episode keys [B] are split into n contiguous blocks with
  `jax.shard_map`; each device runs `rollout.run_map` (`lax.map`, exact branch skipping)
  or `rollout.run_vmap` over its block, and the out spec `P("data")` concatenates the
  blocks in device order, i.e. the episode order of a one-device run. `shard_map` (not
  `jit` + sharding alone) is what makes `"map"` parallel: GSPMD cannot split the
  iterations of a `lax.map` (a scan) across devices. B not divisible by n is padded with
  copies of the last key and trimmed.

Multi-host notes (not run: every check of this module ran in ONE process on CPU, with 4
host devices forced by `XLA_FLAGS=--xla_force_host_platform_device_count=4`):

* Start: every host runs the same program and first calls
  `jax.distributed.initialize(coordinator_address="host0:port", num_processes=P,
  process_id=i)` (on SLURM / Cloud TPU / Kubernetes-style launchers the arguments are
  detected automatically). Afterwards `jax.devices()` lists the devices of ALL processes,
  `jax.local_devices()` those of this host, `jax.process_count() == P`.
* Mesh: `make_mesh()` builds its mesh from `jax.devices()`, so after `initialize` it is
  the global mesh (`jax.make_mesh((n_global,), ("data",))` orders the devices so that
  neighbours on the mesh axis are close in the interconnect, hosts contiguous). For
  hybrid meshes (ICI within a host, DCN across hosts) `jax.experimental.mesh_utils.
  create_hybrid_device_mesh` gives the device array for the same `Mesh`.
* Data: the training step samples windows from the full `SequenceDataset`, so every host
  holds the whole dataset (D4RL locomotion is ≈ 1M × 17 floats ≈ 70 MB) as a replicated
  global array, e.g. `jax.make_array_from_process_local_data(NamedSharding(mesh, P()),
  local_copy)` leaf by leaf (each host passes the same values). The batch is sampled
  from the global step key, so no per-host data loader or seed offset is needed and the
  result does not depend on the host count; each host computes only the windows of its
  own devices. Datasets too large to replicate would need a per-host shard of episodes
  and per-host sampling, which changes the batch distribution (not implemented).
* Sweeps: keys are a global array sharded over `"data"`; each host's devices run their
  blocks. Outputs are global arrays: read them on every host with
  `jax.experimental.multihost_utils.process_allgather`, or keep the per-host
  `addressable_shards` (e.g. each host writes its own episodes).
* Checkpoints (orbax) save global arrays collectively: every process calls save.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rdm_jax import model as model_lib
from rdm_jax import rollout, training
from rdm_jax.data import sequence

DATA_AXIS = "data"


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis `"data"` over `devices` (default: `jax.devices()`).

    In one process `jax.devices()` are the local devices; after
    `jax.distributed.initialize` they are the devices of all processes (a global mesh).
    The axis type is `Auto` (sharding propagated by XLA), not jax.make_mesh's default
    `Explicit`.
    """
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty; expected at least one jax.Device.")
    return jax.make_mesh(
        (len(devices),), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,), devices=devices
    )


def num_shards(mesh: Mesh) -> int:
    """Number of devices along the mesh's `"data"` axis."""
    if DATA_AXIS not in mesh.shape:
        raise ValueError(f"mesh axes are {tuple(mesh.shape)}; expected an axis {DATA_AXIS!r}.")
    return int(mesh.shape[DATA_AXIS])


def replicated(mesh: Mesh) -> NamedSharding:
    """Sharding of values held whole on every device (params, optimizer state, dataset)."""
    return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    """Sharding that splits the leading (batch / episode) dimension over `"data"`."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places every leaf of `tree` on all devices of `mesh` (do it once, before a loop)."""
    return jax.device_put(tree, replicated(mesh))


def make_sharded_train_step(
    planner: model_lib.DiffusionModel,
    train_config: training.TrainConfig,
    mesh: Mesh,
    optimizer: optax.GradientTransformation | None = None,
) -> Callable[
    [training.TrainState, sequence.SequenceDataset],
    tuple[training.TrainState, dict[str, jax.Array]],
]:
    """Data-parallel `train_step(state, dataset) -> (state, metrics)` over `mesh`.

    Same signature, keys, batch and math as `training.make_train_step`: batch [B, H, D]
    sampled from `fold_in(step_root, state.step)`, here split into n blocks [B / n, H, D]
    along `"data"`. Inputs and outputs are replicated over the mesh (pass the state and
    dataset through `replicate` once; arrays on one device are copied at every call). The
    input state's buffers are donated.

    Raises:
      ValueError: `train_config.batch_size` is not a multiple of the mesh's device count.
    """
    n = num_shards(mesh)
    if train_config.batch_size % n:
        raise ValueError(
            f"batch_size={train_config.batch_size} is not divisible by the {n} devices of "
            f"mesh axis {DATA_AXIS!r}; expected a multiple of {n}."
        )
    train_step = training.train_step_fn(
        planner, train_config, optimizer, batch_sharding=batch_sharded(mesh)
    )
    rep = replicated(mesh)
    return jax.jit(train_step, in_shardings=(rep, rep), out_shardings=(rep, rep), donate_argnums=0)


def make_sharded_runner(
    episode_fn: Callable[[Any, jax.Array], rollout.EpisodeLog], mesh: Mesh, mode: str = "map"
) -> Callable[[Any, jax.Array], rollout.EpisodeLog]:
    """`runner(params, keys [B]) -> EpisodeLog [B, T, ...]`, episodes split over `mesh`.

    Compiled once per padded batch size. Each device runs `rollout.RUNNERS[mode].run` over its
    contiguous block of keys; the result is in the order of `keys` and equals
    `rollout.RUNNERS[mode].run(episode_fn, params, keys)` on one device. B not divisible by
    the device count is padded (`rollout.pad_keys`) and the padding's episodes are dropped.

    Args:
      episode_fn: `run(params, key) -> EpisodeLog` from `rollout.make_episode_fn`.
      mesh: from `make_mesh`.
      mode: "map" (`lax.map` per device: branches skipped exactly) or "vmap".
    """
    batched = rollout.runner_of(mode).run  # raises for an unknown mode
    n = num_shards(mesh)

    def local(params, keys):  # keys [B / n] of this device
        return batched(episode_fn, params, keys)

    # check_vma=False: the planner's lax.cond branches mix per-device values (from the
    # keys) with constants (e.g. the NaN of a skipped likelihood check), which the
    # varying-manual-axes type check rejects. Each device's block is independent, and the
    # out spec P("data") is exact, so there is no replication claim to check.
    per_device = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(P(), P(DATA_AXIS)),
        out_specs=P(DATA_AXIS),
        check_vma=False,
    )
    data = batch_sharded(mesh)
    jitted = jax.jit(per_device, in_shardings=(replicated(mesh), data), out_shardings=data)

    def runner(params, keys: jax.Array) -> rollout.EpisodeLog:
        b = keys.shape[0]
        out = jitted(params, rollout.pad_keys(keys, n))
        if out.obs.shape[0] == b:
            return out
        return jax.tree.map(lambda x: x[:b], out)

    return runner


@functools.lru_cache(maxsize=32)
def _cached_runner(episode_fn, mesh: Mesh, mode: str):
    return make_sharded_runner(episode_fn, mesh, mode)


def run_sharded(
    episode_fn: Callable[[Any, jax.Array], rollout.EpisodeLog],
    params: Any,
    keys: jax.Array,
    mesh: Mesh,
    mode: str = "map",
) -> rollout.EpisodeLog:
    """Runs episodes `keys` [B] split across `mesh`; returns EpisodeLog [B, T, ...].

    The sharded counterpart of `rollout.run_map` / `run_vmap`: same episodes, same order.
    The compiled runner is cached per (episode_fn, mesh, mode), so repeated calls with the
    same episode_fn and batch size do not retrace (the cache keeps episode_fn alive).
    """
    return _cached_runner(episode_fn, mesh, mode)(params, keys)


def shard_batched(
    run: Callable[[Any, jax.Array], Any], mesh: Mesh
) -> Callable[[Any, jax.Array], Any]:
    """Splits any batched runner `run(params, keys [B]) -> outputs` over `mesh`.

    For runners that batch episodes themselves, such as the scheduler
    (`scheduler.make_scheduler`: `(EpisodeLog [B, T, ...], ScheduleStats)`): each device
    runs `run` on its contiguous block of B / n keys, so a CPU with n host devices
    (`XLA_FLAGS=--xla_force_host_platform_device_count=n`) steps n schedulers in parallel,
    one per core. Outputs with a leading axis are taken as batch-major and concatenated in
    device order (the order of `keys`); scalar outputs (the scheduler's totals) come back
    as [n], one per device. Each device's block is its own batch, so its network calls are
    B / n rows wide: results equal those of `run` on each block alone, not of one run over
    all B (float32 sums depend on the batch width).

    Args:
      run: a batched runner of (params, keys [B / n]); it is traced once per block size.
      mesh: from `make_mesh`.

    Returns:
      `runner(params, keys [B])`, jitted; B must be a multiple of the device count.

    Raises:
      ValueError: B is not a multiple of the device count (raised when called).
    """
    n = num_shards(mesh)

    def local(params, keys):
        out = run(params, keys)
        return jax.tree.map(lambda x: x[None] if x.ndim == 0 else x, out)

    per_device = jax.shard_map(
        local, mesh=mesh, in_specs=(P(), P(DATA_AXIS)), out_specs=P(DATA_AXIS), check_vma=False
    )
    jitted = jax.jit(per_device, in_shardings=(replicated(mesh), batch_sharded(mesh)))

    def runner(params, keys: jax.Array):
        if keys.shape[0] % n:
            raise ValueError(
                f"keys has {keys.shape[0]} episodes; expected a multiple of the {n} devices."
            )
        return jitted(params, keys)

    runner.lower = jitted.lower  # AOT compile, as for the unsharded runners
    return runner
