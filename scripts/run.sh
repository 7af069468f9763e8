#!/usr/bin/env bash
# The main job: set up the environment, then train DP with IL (expert data) and with HVD (all
# data) on the project's embedded dataset and print both runs' summaries.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/env.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2} MUJOCO_GL=${MUJOCO_GL:-egl}
out=${1:-runs/demo-$(date +%Y%m%d-%H%M%S)}
.venv/bin/hvd-wrap demo --out "$out"
