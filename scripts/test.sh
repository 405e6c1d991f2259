#!/usr/bin/env bash
# The project's test command (README "Quickstart"): lint, format check, then the suite.
#   bash scripts/test.sh [--fast] [pytest args...]
# --fast: the fast lane, without the tests marked `slow` (MJX env compiles, trainings,
# end-to-end experiment runs); CI runs the full suite.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
lane=()
if [ "${1:-}" = --fast ]; then
  shift
  lane=(-m "not slow")
fi
ruff format --check .
ruff check .
python3 -m pytest -q -n 2 --dist loadfile "${lane[@]}" "$@"
