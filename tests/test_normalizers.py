"""Tests for rdm_jax.data.normalizers: golden values, round trips, jit, dicts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax.data.normalizers import (
    CDFNormalizer,
    GaussianNormalizer,
    LimitsNormalizer,
    fit_normalizer,
    normalizer_from_dict,
)

KINDS = ["gaussian", "limits", "cdf"]


def _sample(n=500, d=3, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack(
        [rng.normal(2.0, 3.0, n), rng.exponential(1.0, n), rng.uniform(-5, 5, n)][:d], axis=1
    ).astype(np.float32)


def test_gaussian_golden():
    # Column 0 = [1, 3]: mean 2, population std 1. Column 1 constant 5: std 0 -> floor 1e-6.
    x = np.array([[1.0, 5.0], [3.0, 5.0]])
    norm = GaussianNormalizer.fit(x)
    np.testing.assert_allclose(norm.mean, [2.0, 5.0])
    np.testing.assert_allclose(norm.std, [1.0, 1e-6])
    # (4 - 2) / 1 = 2; (5 - 5) / 1e-6 = 0.
    np.testing.assert_allclose(norm.normalize(jnp.array([4.0, 5.0])), [2.0, 0.0])


def test_limits_golden():
    # Column 0 in [0, 4]: center 2, half range 2, so 1 -> (1 - 2) / 2 = -0.5, 4 -> 1, 0 -> -1.
    # Column 1 constant 10: half range 0 -> scale 1, so 10 -> 0 and 11 -> 1.
    x = np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 10.0]])
    norm = LimitsNormalizer.fit(x)
    got = norm.normalize(jnp.array([[1.0, 10.0], [4.0, 11.0], [0.0, 10.0]]))
    np.testing.assert_allclose(got, [[-0.5, 0.0], [1.0, 1.0], [-1.0, 0.0]])
    np.testing.assert_allclose(norm.unnormalize(jnp.array([0.5, 0.0])), [3.0, 10.0])


def test_cdf_golden():
    # 5 quantiles at probability levels 0, .25, .5, .75, 1.
    # Column 0 = 0..4: quantiles 0,1,2,3,4 (np.quantile, linear). F(2.5) = .5 + .5 * .25
    #   = .625 -> 2 * .625 - 1 = 0.25. F(0) = 0 -> -1; F(-3) clips to 0 -> -1; F(9) -> 1.
    # Column 1 = [0,0,0,0,4]: quantiles 0,0,0,0,4 (positions 0..4 of the sorted data).
    #   x = 0 is a repeated quantile: F jumps from 0 (first tie) to .75 (last tie); the
    #   middle .375 -> 2 * .375 - 1 = -0.25. x = 2: on segment [0 @ .75, 4 @ 1],
    #   F = .75 + .5 * .25 = .875 -> 0.75.
    x = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [4, 4]], np.float32)
    norm = CDFNormalizer.fit(x, num_quantiles=5)
    np.testing.assert_allclose(norm.quantiles, [[0, 0], [1, 0], [2, 0], [3, 0], [4, 4]])
    got = norm.normalize(jnp.array([[2.5, 0.0], [0.0, 2.0], [-3.0, 9.0]]))
    np.testing.assert_allclose(got, [[0.25, -0.25], [-1.0, 0.75], [-1.0, 1.0]], atol=1e-6)
    # Inverse: y = .25 -> p = .625 -> 2.5 on column 0. Column 1: y = .75 -> p = .875 -> 2;
    # y = -.25 -> p = .375, inside the flat piece of the tie -> 0.
    back = norm.unnormalize(jnp.array([[0.25, 0.75], [0.0, -0.25]]))
    np.testing.assert_allclose(back, [[2.5, 2.0], [2.0, 0.0]], atol=1e-6)


def test_cdf_constant_dim():
    # All quantiles equal: F(c) is the middle of a 0 -> 1 jump = .5 -> 0; inverse gives c.
    norm = CDFNormalizer.fit(np.full((10, 1), 7.0), num_quantiles=11)
    np.testing.assert_allclose(norm.normalize(jnp.array([7.0])), [0.0])
    np.testing.assert_allclose(norm.unnormalize(jnp.array([0.3])), [7.0])


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip(kind):
    x = _sample()
    norm = fit_normalizer(kind, x)
    # Points strictly inside the data range (CDF clips outside), shaped [2, 50, 3].
    y = jnp.asarray(np.clip(_sample(100, seed=1), x.min(0), x.max(0)).reshape(2, 50, 3))
    z = norm.normalize(y)
    assert z.shape == y.shape and z.dtype == jnp.float32
    np.testing.assert_allclose(norm.unnormalize(z), y, atol=2e-4, rtol=1e-4)
    if kind != "gaussian":
        assert float(jnp.abs(norm.normalize(jnp.asarray(x))).max()) <= 1.0 + 1e-6


@pytest.mark.parametrize("kind", KINDS)
def test_jit_matches_eager(kind):
    norm = fit_normalizer(kind, _sample())
    y = jnp.asarray(_sample(64, seed=2))

    @jax.jit
    def both(n, v):
        z = n.normalize(v)
        return z, n.unnormalize(z)

    z, back = both(norm, y)  # The normalizer is a pytree argument.
    np.testing.assert_allclose(z, norm.normalize(y), atol=1e-6)
    np.testing.assert_allclose(back, norm.unnormalize(norm.normalize(y)), atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_dict_round_trip(kind):
    norm = fit_normalizer(kind, _sample())
    d = norm.to_dict()
    assert d["kind"] == kind
    assert all(isinstance(v, np.ndarray) for k, v in d.items() if k != "kind")
    restored = normalizer_from_dict(d)
    assert type(restored) is type(norm)
    for a, b in zip(jax.tree.leaves(norm), jax.tree.leaves(restored), strict=True):
        np.testing.assert_array_equal(a, b)


def test_errors():
    with pytest.raises(ValueError, match=r"unknown normalizer kind 'minmax'.*'cdf'.*'limits'"):
        fit_normalizer("minmax", _sample())
    with pytest.raises(ValueError, match="expected a 'kind' entry"):
        normalizer_from_dict({"mins": np.zeros(2)})
    with pytest.raises(ValueError, match=r"lacks \['maxs'\]"):
        normalizer_from_dict({"kind": "limits", "mins": np.zeros(2)})
    with pytest.raises(ValueError, match=r"expected \[\.\.\., 3\]"):
        fit_normalizer("limits", _sample()).normalize(jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"expected a non-empty \[N, D\]"):
        fit_normalizer("gaussian", np.zeros(5))
    with pytest.raises(ValueError, match="expected finite"):
        fit_normalizer("cdf", np.array([[0.0], [np.nan]]))
