"""Compatibility shims for third-party code that lags behind JAX.

brax 0.14.2 (`training/agents/{ppo,sac,apg}/train.py`, `training/pmap.py`) still calls
`jax.device_put_replicated`, which JAX deprecated in 0.8.1 and removed by 0.10 (accessing it
raises AttributeError, so `brax.training.agents.ppo.train.train` fails right after
initialisation). `install_brax_compat()` defines faithful replacements, only where JAX no
longer has them, built from public APIs as JAX's pmap migration guide suggests:

- `device_put_replicated(x, devices)`: every leaf gets a new leading axis of size
  `len(devices)` holding identical copies, laid out one copy per device (a `NamedSharding`
  over a 1-D mesh of `devices`, split along that axis) — the layout the new, shard_map-based
  `jax.pmap` consumes, and what brax's `_unpmap` (`addressable_shards[0]`) expects.
- `device_put_sharded(shards, devices)`: the same layout with `shards[i]` on `devices[i]`.

Call it once before brax training. It never replaces a function JAX still provides.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

_AXIS = "i"  # brax's pmap axis name: arrays from both then share one mesh


def _leading_axis_sharding(devices: Sequence[Any], fn_name: str) -> NamedSharding:
    devices = list(devices)
    if not devices:
        raise ValueError(f"{fn_name}: got an empty device list; expected at least one device.")
    return NamedSharding(Mesh(np.array(devices), (_AXIS,)), PartitionSpec(_AXIS))


def device_put_replicated(x: Any, devices: Sequence[Any]) -> Any:
    """Replacement for the removed `jax.device_put_replicated`.

    Args:
      x: a pytree of array-likes, leaf shapes [...].
      devices: the devices to replicate onto (n of them).

    Returns:
      The pytree with leaves [n, ...]: n identical copies, copy i on devices[i].
    """
    sharding = _leading_axis_sharding(devices, "device_put_replicated")
    n = len(devices)
    stacked = jax.tree.map(lambda leaf: jnp.stack([jnp.asarray(leaf)] * n), x)
    return jax.device_put(stacked, sharding)


def device_put_sharded(shards: Sequence[Any], devices: Sequence[Any]) -> Any:
    """Replacement for the removed `jax.device_put_sharded`.

    Args:
      shards: n pytrees of the same structure, leaf shapes [...].
      devices: n devices.

    Returns:
      One pytree with leaves [n, ...]; slice i comes from shards[i] and lives on devices[i].

    Raises:
      ValueError: `len(shards) != len(devices)`.
    """
    if len(shards) != len(devices):
        raise ValueError(
            f"device_put_sharded: got {len(shards)} shards for {len(devices)} devices; "
            "expected one shard per device."
        )
    sharding = _leading_axis_sharding(devices, "device_put_sharded")
    stacked = jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(v) for v in leaves]), *shards)
    return jax.device_put(stacked, sharding)


def _jax_has(name: str) -> bool:
    try:
        getattr(jax, name)
    except AttributeError:  # JAX's deprecation module raises on access once removed.
        return False
    return True


def install_brax_compat() -> list[str]:
    """Defines the JAX functions brax 0.14.2 needs where this JAX lacks them.

    Idempotent. Returns the names it installed on the `jax` module ([] if none were missing).
    """
    installed = []
    for name, fn in (
        ("device_put_replicated", device_put_replicated),
        ("device_put_sharded", device_put_sharded),
    ):
        if not _jax_has(name):
            setattr(jax, name, fn)
            installed.append(name)
    return installed
