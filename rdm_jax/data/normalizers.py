"""Per-dimension normalizers as pytrees (usable as `jit` arguments and inside `jit`).

Each normalizer is fitted on host data `x [N, D]` and maps `[..., D]` arrays:

- `GaussianNormalizer`: (x - mean) / std, with std floored at fit time.
- `LimitsNormalizer`: [min, max] -> [-1, 1] per dim; a constant dim maps to 0.
- `CDFNormalizer`: x -> 2 F(x) - 1 with F the piecewise-linear empirical CDF through K
  stored quantiles per dim; values outside the fitted range clip to -1 / 1. Diffuser
  interpolates through every unique sample value; storing K quantiles keeps the
  checkpoint small and the shape fixed (an approximation of that CDF, exact at the
  quantiles).

`to_dict()` gives `{"kind": str, <name>: np.ndarray}` for checkpoints;
`normalizer_from_dict` inverts it.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

_RANGE_EPS = 1e-6  # A dim whose max - min is below this counts as constant.


def _check_fit_input(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"{name}.fit: x has shape {x.shape}; expected a non-empty [N, D].")
    if not np.all(np.isfinite(x)):
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(x))[0])
        raise ValueError(f"{name}.fit: x has {x[index]} at index {index}; expected finite.")
    return x


def _check_dim(x: jax.Array, dim: int, name: str) -> jax.Array:
    x = jnp.asarray(x, dtype=jnp.float32)
    if x.ndim == 0 or x.shape[-1] != dim:
        raise ValueError(f"{name}: input has shape {x.shape}; expected [..., {dim}].")
    return x


@struct.dataclass
class GaussianNormalizer:
    """(x - mean) / std per dim."""

    mean: jax.Array  # [D]
    std: jax.Array  # [D], > 0
    kind: ClassVar[str] = "gaussian"

    @classmethod
    def fit(cls, x: np.ndarray, std_floor: float = 1e-6) -> GaussianNormalizer:
        """Fits on x [N, D]; std = max(std(x), std_floor) so constant dims stay finite."""
        x = _check_fit_input(x, cls.__name__)
        std = np.maximum(x.std(axis=0), std_floor)
        return cls(mean=jnp.asarray(x.mean(axis=0), jnp.float32), std=jnp.asarray(std, jnp.float32))

    def normalize(self, x: jax.Array) -> jax.Array:
        """[..., D] -> [..., D]."""
        return (_check_dim(x, self.mean.shape[0], "normalize") - self.mean) / self.std

    def unnormalize(self, x: jax.Array) -> jax.Array:
        """[..., D] -> [..., D]."""
        return _check_dim(x, self.mean.shape[0], "unnormalize") * self.std + self.mean

    def to_dict(self) -> dict:
        """{"kind", "mean", "std"} with numpy arrays."""
        return {"kind": self.kind, "mean": np.asarray(self.mean), "std": np.asarray(self.std)}


@struct.dataclass
class LimitsNormalizer:
    """[mins, maxs] -> [-1, 1] per dim: (x - center) / half_range; constant dims -> 0."""

    mins: jax.Array  # [D]
    maxs: jax.Array  # [D]
    kind: ClassVar[str] = "limits"

    @classmethod
    def fit(cls, x: np.ndarray) -> LimitsNormalizer:
        """Fits on x [N, D]."""
        x = _check_fit_input(x, cls.__name__)
        return cls(
            mins=jnp.asarray(x.min(axis=0), jnp.float32),
            maxs=jnp.asarray(x.max(axis=0), jnp.float32),
        )

    def _center_scale(self) -> tuple[jax.Array, jax.Array]:
        half = (self.maxs - self.mins) / 2
        return (self.maxs + self.mins) / 2, jnp.where(half > _RANGE_EPS / 2, half, 1.0)

    def normalize(self, x: jax.Array) -> jax.Array:
        """[..., D] -> [..., D]; data inside the fitted range lands in [-1, 1]."""
        center, scale = self._center_scale()
        return (_check_dim(x, self.mins.shape[0], "normalize") - center) / scale

    def unnormalize(self, x: jax.Array) -> jax.Array:
        """[..., D] -> [..., D]; affine, not clipped (Diffuser clips to [-1, 1] first)."""
        center, scale = self._center_scale()
        return _check_dim(x, self.mins.shape[0], "unnormalize") * scale + center

    def to_dict(self) -> dict:
        """{"kind", "mins", "maxs"} with numpy arrays."""
        return {"kind": self.kind, "mins": np.asarray(self.mins), "maxs": np.asarray(self.maxs)}


def _cdf_side(q: jax.Array, x: jax.Array, side: str) -> jax.Array:
    """Piecewise-linear CDF through (q_k, k/(K-1)), reading a tie block at its `side` end.

    q [K] non-decreasing, x [M] -> [M] in [0, 1]. `side='left'` gives the CDF value at the
    first quantile >= x (lowest probability of a block of repeated quantiles), 'right' the
    highest. Within a strictly increasing segment both agree.
    """
    num = q.shape[0]
    probs = jnp.linspace(0.0, 1.0, num)
    i = jnp.searchsorted(q, x, side=side)  # left: #{q < x}; right: #{q <= x}.
    k = jnp.clip(i - 1, 0, num - 2)  # Segment [q_k, q_{k+1}] with q_k < q_{k+1} inside.
    lo, hi = q[k], q[k + 1]
    t = jnp.clip((x - lo) / jnp.where(hi > lo, hi - lo, 1.0), 0.0, 1.0)
    cdf = probs[k] + t * (probs[k + 1] - probs[k])
    return jnp.where(i == 0, 0.0, jnp.where(i == num, 1.0, cdf))


def _cdf_1d(x: jax.Array, q: jax.Array) -> jax.Array:
    """x [M], q [K] -> F(x) [M]; at a repeated quantile value: the middle of its jump."""
    return 0.5 * (_cdf_side(q, x, "left") + _cdf_side(q, x, "right"))


def _inverse_cdf_1d(p: jax.Array, q: jax.Array) -> jax.Array:
    """p [M] in [0, 1], q [K] -> x [M] (linear interpolation; ties give flat pieces)."""
    return jnp.interp(p, jnp.linspace(0.0, 1.0, q.shape[0]), q)


# Column-wise maps x [M, D], q [K, D] -> [M, D]. Jitted so that eager calls compile once per
# shape instead of dispatching the searchsorted loop op by op.
_cdf_columns = jax.jit(jax.vmap(_cdf_1d, in_axes=(1, 1), out_axes=1))
_inverse_cdf_columns = jax.jit(jax.vmap(_inverse_cdf_1d, in_axes=(1, 1), out_axes=1))


@struct.dataclass
class CDFNormalizer:
    """x -> 2 F(x) - 1 per dim, F the empirical CDF through stored quantiles."""

    quantiles: jax.Array  # [K, D], column d non-decreasing; probability levels k / (K-1).
    kind: ClassVar[str] = "cdf"

    @classmethod
    def fit(cls, x: np.ndarray, num_quantiles: int = 1001) -> CDFNormalizer:
        """Fits on x [N, D] with `num_quantiles` (>= 2) evenly spaced probability levels."""
        x = _check_fit_input(x, cls.__name__)
        if num_quantiles < 2:
            raise ValueError(f"CDFNormalizer.fit: num_quantiles={num_quantiles}; expected >= 2.")
        q = np.quantile(x, np.linspace(0.0, 1.0, num_quantiles), axis=0)  # [K, D]
        return cls(quantiles=jnp.asarray(q, jnp.float32))

    def _map(self, fn, x: jax.Array) -> jax.Array:
        flat = x.reshape(-1, x.shape[-1])  # [M, D]
        return fn(flat, self.quantiles).reshape(x.shape)

    def normalize(self, x: jax.Array) -> jax.Array:
        """[..., D] -> [..., D] in [-1, 1]."""
        x = _check_dim(x, self.quantiles.shape[1], "normalize")
        return 2.0 * self._map(_cdf_columns, x) - 1.0

    def unnormalize(self, x: jax.Array) -> jax.Array:
        """[..., D] -> [..., D]; inputs are clipped to [-1, 1] first."""
        x = _check_dim(x, self.quantiles.shape[1], "unnormalize")
        return self._map(_inverse_cdf_columns, jnp.clip((x + 1.0) / 2.0, 0.0, 1.0))

    def to_dict(self) -> dict:
        """{"kind", "quantiles"} with numpy arrays."""
        return {"kind": self.kind, "quantiles": np.asarray(self.quantiles)}


Normalizer = GaussianNormalizer | LimitsNormalizer | CDFNormalizer
NORMALIZERS: dict[str, type] = {
    cls.kind: cls for cls in (GaussianNormalizer, LimitsNormalizer, CDFNormalizer)
}


def _lookup(kind: str) -> type:
    if kind not in NORMALIZERS:
        raise ValueError(
            f"unknown normalizer kind {kind!r}; expected one of {sorted(NORMALIZERS)}."
        )
    return NORMALIZERS[kind]


def fit_normalizer(kind: str, x: np.ndarray, **kwargs) -> Normalizer:
    """Fits the normalizer named `kind` ("gaussian", "limits", "cdf") on x [N, D]."""
    return _lookup(kind).fit(x, **kwargs)


def normalizer_from_dict(d: dict) -> Normalizer:
    """Inverse of `to_dict()`; checks the kind, the keys and the array shapes."""
    if "kind" not in d:
        raise ValueError(f"normalizer dict has keys {sorted(d)}; expected a 'kind' entry.")
    kind = str(np.asarray(d["kind"]).item()) if not isinstance(d["kind"], str) else d["kind"]
    cls = _lookup(kind)
    names = [f.name for f in dataclasses.fields(cls)]
    missing = [n for n in names if n not in d]
    if missing:
        raise ValueError(f"{kind} normalizer dict lacks {missing}; has {sorted(d)}.")
    arrays = {n: jnp.asarray(np.asarray(d[n], dtype=np.float32)) for n in names}
    dims = {n: a.shape[-1] if a.ndim else None for n, a in arrays.items()}
    if len(set(dims.values())) != 1 or None in dims.values():
        raise ValueError(f"{kind} normalizer dict: arrays have last dims {dims}; expected equal.")
    if kind == "gaussian" and not bool(jnp.all(arrays["std"] > 0)):
        raise ValueError("gaussian normalizer dict: 'std' has entries <= 0; expected > 0.")
    return cls(**arrays)
