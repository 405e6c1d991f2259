"""Shared test setup: CPU only, fast-compile XLA flags, a persistent compilation cache."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# MuJoCo picks its GL backend at first import: off-screen OSMesa on CPU machines.
os.environ.setdefault("MUJOCO_GL", "osmesa")
# Tests check values, not speed: the cheapest code generation. The suite is mostly XLA
# compiles of small programs. LLVM at level 0 made them much cheaper (measured on a Xeon: the
# end-to-end scripts test 152 vs 250 s, the sharding child 104 vs 157 s); XLA:CPU's
# legacy (non-MLIR) fusion emitters cut them again by 2-3x and keep MJX fast at level 0
# (BUILD_NOTES "Test suite": the tiny train step compiles in 6.9 vs 17.0 s, an MJX hopper
# step in 25 vs 31-47 s and runs at 14 vs 104 ms).
# Set before JAX initializes; subprocesses (the sharding child, the experiment scripts)
# inherit it, so their compiled programs stay shareable through the persistent cache.
_FAST_COMPILE = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
    "--xla_cpu_use_fusion_emitters=false"
)
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()

import jax  # noqa: E402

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


LINEAR_CHANNELS = 4  # D of the linear toy denoiser in the sampler and likelihood tests


@pytest.fixture(scope="module")
def linear_params():
    """`toys.linear_params` for D = 4 channels: w [4, 4], b [4], c scalar."""
    import toys  # tests/ is on sys.path (pytest's rootdir-relative import)

    return toys.linear_params(LINEAR_CHANNELS)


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
