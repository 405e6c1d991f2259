"""The README's library example runs as written."""

import os
import re

import pytest

pytestmark = pytest.mark.slow  # compiles planners / MJX envs; out of the fast lane

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_api_example_runs(capsys):
    with open(os.path.join(ROOT, "README.md")) as f:
        blocks = re.findall(r"```python\n(.*?)```", f.read(), flags=re.S)
    assert blocks, "README.md has no python example"
    exec(compile(blocks[0], "README.md", "exec"), {})
    # (MJX may print an import notice first: keep the example's own two lines.)
    out = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(("(", "["))]
    assert out[0] == "(4,)"
    assert out[1] == "(2,) 2"  # one action; the first step's decision is SCRATCH
    forwards = [int(v) for v in out[2].strip("[]").split()]
    assert len(forwards) == 8 and min(forwards) >= 20  # at least the first plan from scratch
