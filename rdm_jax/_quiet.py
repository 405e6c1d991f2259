"""Known third-party start-up noise, filtered once when `rdm_jax` is imported.

* `mujoco.mjx` prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to
  stdout when its optional GPU backend (NVIDIA warp) is not installed; rdm_jax never uses it.
  A meta-path finder loads that module (`mujoco.mjx.warp`) with stdout captured whenever
  it is first imported, and prints every other captured line again, so only those two
  lines disappear and `import rdm_jax` itself does not import MuJoCo.
* jax logs "Unable to initialize backend 'tpu' ..." at INFO on machines without a TPU.
* jaxopt (imported by brax) warns "JAXopt is no longer maintained" (a DeprecationWarning
  about a dependency's dependency, nothing a user can act on).

Nothing else is filtered: real warnings and errors pass.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import io
import logging
import sys
import warnings

KNOWN_STDOUT = ("Failed to import warp:", "Failed to import mujoco_warp:")
_MJX_WARP = "mujoco.mjx.warp"


class _QuietLoader(importlib.abc.Loader):
    """Runs a module's loader with stdout captured; re-prints all but the known lines."""

    def __init__(self, loader: importlib.abc.Loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self._loader.exec_module(module)
        finally:
            kept = [ln for ln in buf.getvalue().splitlines() if not ln.startswith(KNOWN_STDOUT)]
            if kept:
                print("\n".join(kept))


class _QuietMjxWarpFinder(importlib.abc.MetaPathFinder):
    """Finds `mujoco.mjx.warp` (the module that prints) the normal way, loads it quietly.

    A finder, not an import here: `import rdm_jax` stays free of MuJoCo, and the lines are
    dropped whoever imports `mujoco.mjx` (and so its warp probe) later.
    """

    def find_spec(self, name, path=None, target=None):
        if name != _MJX_WARP:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None and spec.loader is not None:
                spec.loader = _QuietLoader(spec.loader)
                return spec
        return None


class _DropTpuProbe(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "Unable to initialize backend 'tpu'" not in record.getMessage()


def install() -> None:
    """Applies the filters (idempotent)."""
    warnings.filterwarnings(
        "ignore", message="JAXopt is no longer maintained", category=DeprecationWarning
    )
    if not any(isinstance(f, _QuietMjxWarpFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietMjxWarpFinder())
    log = logging.getLogger("jax._src.xla_bridge")
    if not any(isinstance(f, _DropTpuProbe) for f in log.filters):
        log.addFilter(_DropTpuProbe())
