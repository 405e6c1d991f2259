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

import ctypes.util  # noqa: E402

import pytest  # noqa: E402


def _offscreen_gl_missing() -> str | None:
    """Why MuJoCo cannot render off-screen here, or None if it can (or another GL is set)."""
    if os.environ.get("MUJOCO_GL") == "osmesa" and ctypes.util.find_library("OSMesa") is None:
        return (
            "libOSMesa is missing, so MuJoCo cannot render off-screen "
            "(apt-get install libosmesa6; .ci/run installs it)"
        )
    return None


def pytest_configure(config):
    config.addinivalue_line("markers", "requires_gl: renders frames with MuJoCo (OSMesa on CPU)")


def pytest_collection_modifyitems(config, items):
    """Tests marked `requires_gl` are skipped, with the reason shown, where GL is missing."""
    reason = _offscreen_gl_missing()
    if reason is None:
        return
    for item in items:
        if "requires_gl" in item.keywords:
            item.add_marker(pytest.mark.skip(reason=reason))
