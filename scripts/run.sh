#!/usr/bin/env bash
# The main job: set up the environment, then, on the simulated WB-50's scarce data for one task,
# train DP by imitation (expert part) and with HVD (all data) side by side at the evidence
# preset (2,000 critic + 16,000 policy steps), roll each out on the same 100 perturbed scenes
# and print stage score and success with 95 % intervals and HVD's paired differences: one cell
# of the evidence benchmark (hvd_adapters/sim/demo.py, evidence_cell.py). Its wall time on two
# cores, from a fresh clone: README.md's main-job block (benchmarks/main_job.py measures it).
#   HVD_DEMO_QUICK=1 bash scripts/run.sh   # a smoke run of the path in minutes, labelled as too
#                                          # short to tell the methods apart
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/env.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2} MUJOCO_GL=${MUJOCO_GL:-egl}
out=${1:-runs/demo-$(date +%Y%m%d-%H%M%S)}
quick=()
if [[ "${HVD_DEMO_QUICK:-0}" != 0 ]]; then
  quick=(--critic-steps 200 --policy-steps 1000 --eval-episodes 20)
fi
.venv/bin/hvd-wrap demo --out "$out" "${quick[@]}"
