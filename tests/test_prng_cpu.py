"""The unrolled CPU threefry lowering draws the same bits as JAX's rolled loop."""

import os
import subprocess
import sys

import jax
import numpy as np

from rdm_jax import prng_cpu, rollout  # noqa: F401 (rollout installs it on import)

# Draws of every kind the planner makes, as one compiled program: split, fold_in, bits,
# uniform and normal, at the scheduler's shapes (a batch of [1, H, D] plan noises).
_PROGRAM = """
import jax, jax.numpy as jnp, numpy as np
from rdm_jax import rollout  # noqa: F401
def draws(key):
    keys = jax.random.split(key, 32)
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, 7)
    normal = jax.vmap(lambda k: jax.random.normal(k, (1, 32, 11)))(keys)
    uniform = jax.vmap(lambda k: jax.random.uniform(k, (3,)))(keys)
    bits = jax.random.bits(key, (5,))
    return jax.random.key_data(keys), normal, uniform, bits
out = jax.jit(draws)(jax.random.PRNGKey(3))
np.savez(OUT, *[np.asarray(x) for x in out])
"""


def _draws(tmp_path, rolled: bool) -> list[np.ndarray]:
    out = str(tmp_path / f"rolled{int(rolled)}.npz")
    env = dict(os.environ, JAX_PLATFORMS="cpu", RDM_JAX_ROLLED_THREEFRY="1" if rolled else "0")
    code = f"OUT = {out!r}\n" + _PROGRAM
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    with np.load(out) as f:
        return [f[k] for k in sorted(f.files, key=lambda k: int(k.split("_")[1]))]


def test_unrolled_lowering_draws_the_rolled_loops_bits(tmp_path):
    rolled, unrolled = _draws(tmp_path, True), _draws(tmp_path, False)
    for a, b in zip(rolled, unrolled, strict=True):
        np.testing.assert_array_equal(a, b)  # bit for bit, NaN-free integers and floats


def test_threefry_known_answer_after_install():
    # Random123's known-answer vector for threefry2x32 with 20 rounds (the one JAX's own
    # tests use): key (0x13198a2e, 0x03707344), counter (0x243f6a88, 0x85a308d3)
    # -> (0xc4923a9c, 0x483df7a0).
    assert prng_cpu.install()
    from jax._src.random import threefry2x32 as threefry

    words = [np.array([w], np.uint32) for w in (0x13198A2E, 0x03707344, 0x243F6A88, 0x85A308D3)]
    got = jax.jit(lambda *w: threefry.threefry2x32_p.bind(*w))(*words)
    np.testing.assert_array_equal(
        np.concatenate(got), np.array([0xC4923A9C, 0x483DF7A0], np.uint32)
    )
