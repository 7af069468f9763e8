#!/usr/bin/env bash
# The test suite (fast tests; slow end-to-end runs are marked and need -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/env.sh
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=1
# Lint first: any ruff error stops the script (set -e) before the tests run.
.venv/bin/ruff check .
.venv/bin/python -m pytest -q "$@"
