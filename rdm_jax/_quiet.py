"""Known third-party start-up noise, filtered once when `rdm_jax` is imported.

* `mujoco.mjx` prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to
  stdout when its optional GPU backend (NVIDIA warp) is not installed; rdm_jax never uses it.
  The module is imported here with stdout captured, and every other captured line is
  printed again, so only those two lines disappear.
* jax logs "Unable to initialize backend 'tpu' ..." at INFO on machines without a TPU.
* jaxopt (imported by brax) warns "JAXopt is no longer maintained" (a DeprecationWarning
  about a dependency's dependency, nothing a user can act on).

Nothing else is filtered: real warnings and errors pass.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys
import warnings

KNOWN_STDOUT = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx_quietly() -> None:
    """Imports `mujoco.mjx` (and its warp probe) with the known stdout lines dropped."""
    if "mujoco.mjx.warp" in sys.modules:
        return
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            import mujoco.mjx  # noqa: F401
    except ImportError:
        pass  # the real import, where it is needed, raises with its own message
    finally:
        kept = [ln for ln in buf.getvalue().splitlines() if not ln.startswith(KNOWN_STDOUT)]
        if kept:
            print("\n".join(kept))


class _DropTpuProbe(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "Unable to initialize backend 'tpu'" not in record.getMessage()


def install() -> None:
    """Applies the filters (idempotent)."""
    warnings.filterwarnings(
        "ignore", message="JAXopt is no longer maintained", category=DeprecationWarning
    )
    import_mjx_quietly()
    log = logging.getLogger("jax._src.xla_bridge")
    if not any(isinstance(f, _DropTpuProbe) for f in log.filters):
        log.addFilter(_DropTpuProbe())
