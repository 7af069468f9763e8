"""benchmarks/profile_cell.py at its quick size: every stage of both phases and of a rollout is
measured and reaches the JSON and the doc (speed targets live in the benchmark, not here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PHASE2 = ("batch gather (BatchMaker.policy_batch)", "weight lookup (cached Eq. 7 weights)",
          "noising (DDPM add_noise)", "U-Net forward", "backward", "gradient clip",
          "optimiser step")
PHASE1 = ("batch gather (BatchMaker.critic_batch)", "critic forward: Q",
          "critic forward: Q target", "critic forward: V (s and s')", "backward",
          "optimiser step", "EMA of Q target")
ROLLOUT = ("DDPM sampling: U-Net forward", "DDPM sampling: scheduler step",
           "observation processing (normalise, history)", "MuJoCo mj_step",
           "state vector (env._obs)")


def test_quick_profile_measures_every_stage(tmp_path):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "profile_cell.py"), "--quick",
                    "--out-dir", str(tmp_path)], cwd=tmp_path, env=env, check=True,
                   capture_output=True, text=True)
    result = json.loads((tmp_path / "profile_cpu.json").read_text())
    assert len(result["commit"]) == 40 and "--quick" in result["command"]
    for threads in ("1", "2"):
        p2 = result["phase2"][threads]
        assert set(PHASE2) <= set(p2["stages"])
        # the U-Net ran inside the measured DP forward, once per step
        assert p2["stages"]["U-Net forward"]["mean_ms"] > 0
        assert p2["lerobot_update_policy"]["steps_measured"] > 0
        assert p2["ours_over_lerobot_samples_per_s"] > 0
        assert 0 < result["phase2_reached"][threads]["fraction_of_peak"]
    assert set(PHASE1) <= set(result["phase1"]["stages"])
    assert set(ROLLOUT) <= set(result["rollout"]["stages"])
    for stages in (result["phase2"]["1"]["stages"], result["phase1"]["stages"],
                   result["rollout"]["stages"]):
        assert abs(sum(s["share"] for s in stages.values()) - 1) < 1e-6
    replan = result["rollout"]["per_replan"]
    assert replan["replans"] >= 1 and replan["denoising_steps"] == 20  # the cpu preset's DDPM
    flops = result["flops"]
    assert flops["phase2_per_sample"]["backward"] > flops["phase2_per_sample"]["forward"] > 0
    assert flops["critic_per_sample"]["total"] > 0 and flops["sampling_per_replan"] > 0
    assert set(result["matmul_gflops"]["peak"]) == {"1", "2"}
    assert len(result["load_average"]["start"]) == 3
    doc = (tmp_path / "PERFORMANCE.md").read_text()
    assert result["commit"] in doc and "--quick" in doc
    assert all(stage in doc for stage in PHASE2 + PHASE1 + ROLLOUT)
    # --render rebuilds the same doc from the JSON alone
    (tmp_path / "PERFORMANCE.md").unlink()
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "profile_cell.py"), "--render",
                    "--out-dir", str(tmp_path)], cwd=tmp_path, env=env, check=True)
    assert (tmp_path / "PERFORMANCE.md").read_text() == doc
