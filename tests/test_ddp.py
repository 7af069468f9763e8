"""Scale-out (issues 8, 15): `hvd-wrap` under `accelerate launch` (as LeRobot's lerobot-train is
launched), 2 CPU processes (gloo), matches one process with the same global batch.

Phase 1 is deterministic, so it is compared as it runs. Phase 2's diffusion loss draws noise
per process (a rank's shard cannot draw the rows the single process drew for it), so both runs
use a script that makes DP's noising deterministic (zero noise, a fixed timestep) and then calls
`hvd-wrap` unchanged: what is compared is the sharding, the global means of Eq. 10 (expert rows
differ per shard) and the gradient averaging, not the noise.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

REPO = Path(__file__).resolve().parent.parent

ENTRY = '''
import sys
import torch
import lerobot.policies.diffusion.modeling_diffusion as md


class DeterministicNoise:
    """torch, but randn -> zeros and randint -> a fixed timestep (inside LeRobot's DP only)."""

    def __getattr__(self, name):
        return getattr(torch, name)

    @staticmethod
    def randn(shape, device=None, dtype=None, **_):
        return torch.zeros(shape, device=device, dtype=dtype or torch.float32)

    @staticmethod
    def randint(low=0, high=None, size=None, device=None, **_):
        return torch.full(size, (low + high) // 3, device=device, dtype=torch.long)


md.torch = DeterministicNoise()
from hvd_adapters.cli import main

sys.exit(main(sys.argv[1:]))
'''


def _launch(*script: str) -> list[str]:
    """`accelerate launch` of 2 processes (on this CPU-only machine over gloo), on a free port."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes",
            "2", "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
            "--main_process_port", str(port), *script]


def _run(cmd: list[str], **extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    env.pop("HVD_STOP_AFTER_STEP", None)
    env.update(extra)
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def _records(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "logs" / "metrics.jsonl").read_text().splitlines()]


def test_two_process_ddp_matches_one_process(toy_root, tmp_path):
    entry = tmp_path / "entry.py"
    entry.write_text(ENTRY)
    args = ["--policy", "dp", "--dataset", str(toy_root), "--set", "critic_preset=tiny",
            "--set", "critic_chunk_size=4", "--set", "critic_batch_size=16", "--set",
            "policy_batch_size=8", "--set", "policy_options.preset=tiny", "--set",
            "progress=false", "--set", "log_freq=1", "--set", "critic_steps=6",
            "--set", "policy_steps=4", "--set", "save_freq=3"]
    one = _run([sys.executable, str(entry), *args, "--out", str(tmp_path / "one")])
    assert one.returncode == 0, one.stderr[-3000:]
    two = _run([*_launch(str(entry)), *args, "--out", str(tmp_path / "two")])
    assert two.returncode == 0, two.stderr[-3000:]

    a, b = _records(tmp_path / "one"), _records(tmp_path / "two")  # rank 0 alone writes logs
    assert [(r["phase"], r["step"]) for r in a] == [(r["phase"], r["step"]) for r in b]
    keys = ("loss", "loss_q", "loss_v", "loss_rl", "loss_bc", "v_mean", "lr")
    for ra, rb in zip(a, b, strict=True):
        for key in keys:
            if key in ra and ra["phase"] == "critics":  # phase 1 to 1e-6 (the log's rounding)
                assert abs(ra[key] - rb[key]) <= 1e-6 + 1e-9, (ra, rb, key)
            elif key in ra:
                assert abs(ra[key] - rb[key]) <= 1e-5 + 1e-5 * abs(ra[key]), (ra, rb, key)
    assert any(r["phase"] == "policy" and r["loss_bc"] > 0 for r in a)
    for rel in ("algorithm/q.safetensors", "algorithm/v.safetensors",
                "algorithm/advantages.safetensors"):  # the critics at the end of phase 1
        ta = load_file(str(tmp_path / "one" / "checkpoints" / "critics-000006" / rel))
        tb = load_file(str(tmp_path / "two" / "checkpoints" / "critics-000006" / rel))
        for key in ta:
            diff = (ta[key] - tb[key]).abs().max().item()
            assert diff <= 1e-6, (rel, key, diff)

    final = "checkpoints/policy-000004"
    files = ["pretrained_model/model.safetensors", "algorithm/q.safetensors",
             "algorithm/v.safetensors", "algorithm/q_target.safetensors",
             "algorithm/advantages.safetensors"]
    for rel in files:
        ta = load_file(str(tmp_path / "one" / final / rel))
        tb = load_file(str(tmp_path / "two" / final / rel))
        # Adam divides by sqrt(v): a gradient element near 0 whose rounding differs between one
        # and two processes (summation order) can move by up to lr per step either way, so the
        # policy (lr 1e-4, 4 steps) is compared to that bound; the losses above match to 1e-5
        atol = 4e-4 if rel.startswith("pretrained_model") else 1e-5
        for key in ta:
            diff = (ta[key] - tb[key]).abs().max().item()
            assert torch.allclose(ta[key], tb[key], atol=atol, rtol=1e-5), (rel, key, diff)
    # only rank 0 wrote: one run folder, no stray temporary checkpoints
    assert sorted(p.name for p in (tmp_path / "two" / "checkpoints").iterdir()) == sorted(
        p.name for p in (tmp_path / "one" / "checkpoints").iterdir())
    assert json.loads((tmp_path / "two" / "summary.json").read_text())["policy_steps"] == 4


def test_ddp_needs_a_global_batch_divisible_by_the_world(toy_root, tmp_path):
    out = tmp_path / "never"
    two = _run([*_launch("-m", "hvd_adapters.cli"), "--policy", "dp",
                "--dataset", str(toy_root), "--set", "policy_batch_size=7", "--out", str(out)])
    assert two.returncode != 0
    assert "policy_batch_size=7 is the global batch; under 2 processes it must be a multiple" \
        in two.stderr
    assert not out.exists()


@pytest.mark.slow  # ~60 s: three 2-process runs
def test_ddp_kill_and_resume_is_bit_identical(toy_root, tmp_path):
    """Real noise (each rank its own, reseeded per step): a killed DDP run resumed under DDP
    reaches the weights of an uninterrupted DDP run exactly."""
    args = ["--policy", "dp", "--dataset", str(toy_root), "--set", "critic_preset=tiny",
            "--set", "critic_chunk_size=4", "--set", "critic_batch_size=16", "--set",
            "policy_batch_size=8", "--set", "policy_options.preset=tiny", "--set",
            "progress=false", "--set", "log_freq=1", "--set", "critic_steps=4",
            "--set", "policy_steps=5", "--set", "save_freq=2"]
    launch = _launch("-m", "hvd_adapters.cli")
    ref = _run([*launch, *args, "--out", str(tmp_path / "ref")])
    assert ref.returncode == 0, ref.stderr[-3000:]
    run = tmp_path / "run"
    killed = _run([*launch, *args, "--out", str(run)], HVD_STOP_AFTER_STEP="policy:3")
    assert killed.returncode != 0
    assert (run / "checkpoints" / "last").resolve().name == "policy-000002"
    resumed = _run([*launch, "--out", str(run), "--resume"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for rel in ("pretrained_model/model.safetensors", "algorithm/q.safetensors",
                "algorithm/v.safetensors"):
        ta = load_file(str(tmp_path / "ref" / "checkpoints" / "policy-000005" / rel))
        tb = load_file(str(run / "checkpoints" / "policy-000005" / rel))
        for key in ta:
            assert torch.equal(ta[key], tb[key]), (rel, key)
