#!/usr/bin/env bash
# The main job: set up the environment, then, on the simulated WB-50's scarce data for one task,
# train DP by imitation (expert part), by %BC and with HVD (all data), roll each out and print
# their success rates with 95 % intervals and HVD's difference from each: one cell of the
# evidence benchmark (hvd_adapters/sim/demo.py, evidence_cell.py).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/env.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2} MUJOCO_GL=${MUJOCO_GL:-egl}
out=${1:-runs/demo-$(date +%Y%m%d-%H%M%S)}
.venv/bin/hvd-wrap demo --out "$out"
