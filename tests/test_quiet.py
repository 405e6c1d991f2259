"""Start-up noise of dependencies is filtered; the first lines a command prints are ours."""

import logging
import subprocess
import sys

from rdm_jax import _quiet


def test_first_lines_are_the_projects_own():
    code = "import rdm_jax, mujoco.mjx, brax.envs, jax; jax.devices(); print('rdm_jax ready')"
    cmd = [sys.executable, "-W", "default", "-c", code]  # -W default: show DeprecationWarnings
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.splitlines()[0] == "rdm_jax ready"
    assert "Failed to import" not in out.stdout + out.stderr
    assert "JAXopt is no longer maintained" not in out.stderr


def test_only_the_tpu_probe_is_dropped():
    log = logging.getLogger("jax._src.xla_bridge")
    _quiet.install()
    _quiet.install()  # idempotent
    assert sum(isinstance(f, _quiet._DropTpuProbe) for f in log.filters) == 1

    def record(msg):
        return logging.LogRecord(log.name, logging.INFO, __file__, 1, msg, None, None)

    assert not log.filter(record("Unable to initialize backend 'tpu': INTERNAL: no libtpu"))
    assert log.filter(record("Unable to initialize backend 'cuda': a real problem"))
