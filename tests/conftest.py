"""Shared test setup: CPU only, a persistent compilation cache, float32."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# MuJoCo picks its GL backend at first import: off-screen OSMesa on CPU machines.
os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax

_CACHE = os.environ.get(
    "RDM_JAX_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
)
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
