"""D4RL normalized scores: golden values at the reference points."""

import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax.envs.scores import REF_SCORES, normalized_score, ref_score


def test_reference_values_are_d4rls():
    # DESIGN.md §5 / d4rl infos.py and pointmaze/__init__.py (maze2d-*-v1).
    assert REF_SCORES["hopper"] == (-20.272305, 3234.3)
    assert REF_SCORES["walker2d"] == (1.629008, 4592.3)
    assert REF_SCORES["maze2d-umaze"] == (23.85, 161.86)
    assert REF_SCORES["maze2d-medium"] == (13.13, 277.39)
    assert REF_SCORES["maze2d-large"] == (6.7, 273.99)
    for maze in ("umaze", "medium", "large"):
        assert REF_SCORES[f"multi2d-{maze}"] == REF_SCORES[f"maze2d-{maze}"]


@pytest.mark.parametrize("name", sorted(REF_SCORES))
def test_golden_points(name):
    lo, hi = REF_SCORES[name]
    # R = min -> 0, R = max -> 100, R = min + q (max - min) -> 100 q.
    assert normalized_score(name, lo) == pytest.approx(0.0, abs=1e-9)
    assert normalized_score(name, hi) == pytest.approx(100.0)
    assert normalized_score(name, lo + 0.25 * (hi - lo)) == pytest.approx(25.0)
    assert normalized_score(name, lo - (hi - lo)) == pytest.approx(-100.0)


def test_dataset_names_arrays_and_jax():
    # 100 (161.86 - 23.85) / (161.86 - 23.85) = 100; 100 (23.85 - 23.85) / ... = 0.
    np.testing.assert_allclose(
        normalized_score("maze2d-umaze-v1", np.array([23.85, 161.86])), [0.0, 100.0]
    )
    assert normalized_score("hopper-medium-expert", 3234.3) == pytest.approx(100.0)
    assert normalized_score("walker2d-medium-replay-v2", 1.629008) == pytest.approx(0.0)
    assert isinstance(normalized_score("hopper", 100), float)
    # Midpoint of hopper: (-20.272305 + 3234.3) / 2 = 1607.0138475 -> 50.
    out = normalized_score("hopper", jnp.array([[1607.0138475]]))
    assert isinstance(out, jnp.ndarray) and out.shape == (1, 1)
    np.testing.assert_allclose(out, [[50.0]], rtol=1e-5)
    assert ref_score("multi2d-large") == REF_SCORES["maze2d-large"]


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"hopper.*maze2d-umaze"):
        normalized_score("ant-medium", 1.0)
