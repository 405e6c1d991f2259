#!/usr/bin/env bash
# The project's test command (README "Quickstart"): lint, format check, then the suite.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
ruff format --check .
ruff check .
python3 -m pytest -q -n 2 --dist loadfile "$@"
