"""One cell of the evidence benchmark, in the one place both of its users read:
benchmarks/tables.py (preset PRESET, run by `benchmarks/evidence.py`) and `hvd-wrap demo`
(hvd_adapters/sim/demo.py), so that the demo's figures are that cell of the evidence table.

A cell: one WB-Sim task's dataset (generated with DATA_SEED whatever the training seed), DP
trained with TRAIN_SETTINGS + DP_SETTINGS + BUDGET's steps and one method's settings, then
EVAL_EPISODES rollouts under PERTURBATIONS with evaluation seed eval_seed(training seed).
"""

from __future__ import annotations

# benchmarks/evidence.py's scarce regime: episodes per source (0 expert, 1 imperfect
# teleoperation, 2 policy rollouts); the plentiful one follows WB-50's composition instead
SCARCE_EPISODES = {0: 10, 1: 30, 2: 40}
DATA_SEED = 0
# every backbone's training settings in the benchmarks (tables.COMMON)
TRAIN_SETTINGS = {"critic_preset": "cpu", "critic_chunk_size": 16, "critic_lr": 0.0003,
                  "critic_batch_size": 64, "policy_batch_size": 32, "policy_lr": 0.001}
PRESET = "evidence"  # its name in benchmarks/tables.py PRESETS (tables.EVIDENCE reads these)
# the dp U-Net of the evidence preset (policies/dp/config.py cpu) at the evidence preset's budget:
# IL on plentiful Cup Upright's expert part succeeded 0.43-0.83 at 16,000 policy steps (0.20-0.27
# at 8,000), and a cell takes about 25-30 minutes of one core (docs/EVIDENCE.md)
DP_SETTINGS = {"policy_options.preset": "cpu"}
BUDGET = {"critic_steps": 2000, "policy_steps": 16000, "log_freq": 200}
# 100 scenes per checkpoint, the same for every method of a task and training seed (eval_seed):
# differences pair by scene, and the stage score and success are read on them together
EVAL_EPISODES = 100
# the rollouts stepped together (hvd-wrap eval --batch-size): one U-Net call per replan for 50;
# 4.8-7.6x faster than one at a time at 30 (docs/EVIDENCE.md, "Batched rollouts")
EVAL_BATCH_SIZE = 50
PERTURBATIONS = "pose,object,distractor"
# the methods the demo trains, with the settings that make each one (tables.METHODS' rows):
# imitation of the expert part, and HVD as `method: hvd` defaults it (tables pins the grid's
# rows; the demo shows the product's default)
METHODS = {"il_expert": {"method": "il_expert"}, "hvd": {"method": "hvd"}}


def eval_seed(seed: int) -> int:
    """The rollouts' seed for a run of training seed `seed` (benchmarks/common.py Job.script)."""
    return 10_000 + seed


def eval_arguments(checkpoint, tasks: str, episodes: int, seed: int, out, batch_size: int = 1,
                   max_steps: int | None = None) -> list[str]:
    """The `hvd-wrap eval` arguments (after `hvd-wrap`) of an evidence rollout: `episodes` per
    task of `tasks` (comma-separated) under PERTURBATIONS in one worker, evaluation seed `seed`,
    the report to `out`; benchmarks/common.py Job.script, `hvd-wrap demo` and
    benchmarks/eval_batch.py build theirs here, so that their rollouts are the same."""
    args = ["eval", "--policy-checkpoint", str(checkpoint), "--tasks", tasks, "--episodes",
            str(episodes), "--perturbations", PERTURBATIONS, "--workers", "1", "--seed",
            str(seed), "--out", str(out)]
    if max_steps:  # the quick preset's short rollouts
        args += ["--max-steps", str(max_steps)]
    if batch_size > 1:
        args += ["--batch-size", str(batch_size)]
    return args


def train_settings(method: str, seed: int) -> dict:
    """The `hvd-wrap train --set` settings of the cell's `method` run at training seed `seed`."""
    return {**TRAIN_SETTINGS, **DP_SETTINGS, **BUDGET, **METHODS[method], "seed": seed,
            "progress": False}
