"""The defects a hostile probe of main found, each pinned by the case that showed it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.cli import main
from hvd_adapters.wrap import HVDPolicy, wrap_policy

TINY = {"critic": "tiny", "critic_steps": 4, "policy_steps": 4, "critic_batch_size": 8,
        "policy_batch_size": 4, "policy_options": {"preset": "tiny"}, "progress": False}
CLI_TINY = ["--set", "critic_preset=tiny", "--set", "policy_options.preset=tiny",
            "--set", "critic_steps=3", "--set", "policy_steps=3", "--set", "progress=false",
            "--set", "critic_batch_size=8", "--set", "policy_batch_size=4",
            "--set", "critic_chunk_size=4"]


@pytest.fixture(scope="module")
def cuda_checkpoint(toy_data, tmp_path_factory):
    """A checkpoint as a GPU run writes it: its device fields "cuda", checksums recomputed."""
    run = tmp_path_factory.mktemp("cuda") / "run"
    wrap_policy("dp", **TINY).fit(toy_data, run_dir=run)
    folder = ckpt.CheckpointFolder(ckpt.resolve(run))
    meta = ckpt.read_json(folder.hvd_json)
    meta["config"]["policy"]["device"] = "cuda"
    ckpt.write_json(folder.hvd_json, meta)
    ckpt.write_checksums(folder.root)
    return run


@pytest.mark.skipif(torch.cuda.is_available(), reason="the CPU-only case")
def test_a_checkpoint_saved_on_cuda_loads_and_acts_on_the_cpu(cuda_checkpoint, toy_data):
    policy = HVDPolicy.from_pretrained(cuda_checkpoint)
    assert policy.config.policy.device == "cpu"
    policy.reset(seed=0)
    action = policy.select_action({"observation.state": np.zeros(toy_data.state.shape[1])})
    assert action.shape == (toy_data.action.shape[1],) and np.isfinite(action).all()
    assert HVDPolicy.from_pretrained(cuda_checkpoint, device="cpu").config.policy.device == "cpu"


def test_resume_with_the_dataset_named_as_at_the_start(tmp_path, capsys, monkeypatch):
    """`--dataset toy` resolves to a cached folder; the same name on --resume is the same data."""
    monkeypatch.setattr("hvd_adapters.cli.DATA_HOME", tmp_path / "cache")
    args = ["--policy", "dp", "--dataset", "toy", "--out", str(tmp_path / "run"), *CLI_TINY]
    assert main(args) == 0
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0, capsys.readouterr().err


def test_explain_of_a_run_killed_in_phase_1_says_to_resume(toy_data, tmp_path, capsys):
    run = tmp_path / "run"
    policy = wrap_policy("dp", **{**TINY, "save_freq": 2, "critic_steps": 6})
    policy.fit(toy_data, run_dir=run, phases=("critics",))
    # the run as a kill after step 2 leaves it: `last` names a mid-phase-1 checkpoint
    last = ckpt.RunFolder(run).last
    mid = sorted(p for p in (run / "checkpoints").iterdir() if p.name.startswith("critics-"))[0]
    last.unlink()
    last.symlink_to(mid.name)
    assert main(["explain", str(run), "--episode", "0"]) == 2
    err = capsys.readouterr().err
    assert "phase 1" in err and "--resume" in err and "IL run" not in err


@pytest.mark.parametrize("command", [["explain", "", "--episode", "0"], ["stats", ""]])
def test_an_empty_path_is_refused_not_read_as_the_current_folder(command, capsys):
    assert main(command) == 2
    assert "empty" in capsys.readouterr().err


def test_rewards_whose_chunk_returns_overflow_float32_are_refused(toy_data):
    import dataclasses

    from hvd_adapters.data.offline import DatasetError, validate

    reward = toy_data.reward.clone()
    reward[3] = 1e38  # finite, as float32 holds it; its square is not
    with pytest.raises(DatasetError, match="overflow float32"):
        validate(dataclasses.replace(toy_data, reward=reward))
    validate(toy_data)  # the paper's scale passes


def test_resume_removes_half_written_checkpoint_folders(toy_data, tmp_path):
    run = tmp_path / "run"
    wrap_policy("dp", **{**TINY, "policy_steps": 2}).fit(toy_data, run_dir=run)
    stale = run / "checkpoints" / ".critics-000002.tmp.12345"
    stale.mkdir()
    (stale / "q.safetensors").write_bytes(b"half")
    policy, state = HVDPolicy.resume(run)
    policy.fit(toy_data, run_dir=run, resume=state)
    assert not stale.exists()
    assert json.loads((run / "summary.json").read_text())["policy_steps"] == 2


@pytest.fixture(scope="module")
def hvd_run(toy_data, tmp_path_factory):
    run = tmp_path_factory.mktemp("explained") / "run"
    # chunks of 4: every toy episode holds one, so explain re-reads all the frames it trained on
    wrap_policy("dp", **TINY, critic_chunk_size=4).fit(toy_data, run_dir=run)
    return run


def test_export_to_a_file_is_refused_cleanly(hvd_run, tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("mine")
    assert main(["export", str(hvd_run), "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert "not a folder" in err and "Traceback" not in err
    assert target.read_text() == "mine"


def test_explain_on_a_read_only_run_folder_names_out(hvd_run, tmp_path, capsys, monkeypatch):
    import os

    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: (
        False if str(path).startswith(str(hvd_run)) else real_access(path, mode)))
    assert main(["explain", str(hvd_run), "--episode", "0"]) == 2
    err = capsys.readouterr().err
    assert "not writable" in err and "--out" in err
    monkeypatch.setattr(os, "access", real_access)
    assert main(["explain", str(hvd_run), "--episode", "0", "--out", str(tmp_path / "x")]) == 0
    assert (tmp_path / "x" / "episode_0.csv").is_file()


@pytest.mark.parametrize("flags, named", [
    (["--task", "Bogus"], "--task 'Bogus'"), (["--expert-episodes", "-3"], "--expert-episodes"),
    (["--critic-steps", "-5"], "--critic-steps"), (["--workers", "0"], "--workers")])
def test_demo_checks_its_arguments_before_any_work(flags, named, tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "demo"), *flags]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()


SIGTERM_IN_SUMMARY = """
import os, signal, sys
import hvd_adapters.training as training
from hvd_adapters.data.offline import load_lerobot_dataset
from hvd_adapters.wrap import wrap_policy

real = training.write_summary

def summary_then_sigterm(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGTERM)  # a scheduler's stop, mid-summary
    return real(*args, **kwargs)

training.write_summary = summary_then_sigterm
policy = wrap_policy("dp", critic="tiny", critic_steps=2, policy_steps=2, critic_batch_size=8,
                     policy_batch_size=4, policy_options={"preset": "tiny"}, progress=False)
policy.fit(load_lerobot_dataset(sys.argv[1]), run_dir=sys.argv[2])
"""


def test_sigterm_while_the_summary_is_written_finishes_it_and_releases_the_lock(toy_root,
                                                                               tmp_path):
    import subprocess
    import sys

    from hvd_adapters.folders import LOCK

    run = tmp_path / "run"
    done = subprocess.run([sys.executable, "-c", SIGTERM_IN_SUMMARY, str(toy_root), str(run)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "SIGTERM came while the summary" in done.stderr
    assert (run / "summary.json").is_file() and not (run / LOCK).exists()


def test_resume_refuses_a_damaged_config_json_naming_it(tmp_path, capsys, toy_root):
    """A run folder keeps its settings in one file, config.json: damaged, --resume says so and
    how to recover, and writes nothing."""
    args = ["--policy", "dp", "--dataset", str(toy_root), "--out", str(tmp_path / "run"),
            *CLI_TINY]
    assert main(args) == 0
    assert not (tmp_path / "run" / "train_config.json").exists()
    (tmp_path / "run" / "config.json").write_text("{not json")
    before = sorted(p.name for p in (tmp_path / "run").rglob("*"))
    capsys.readouterr()
    assert main(["--out", str(tmp_path / "run"), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "config.json is damaged" in err and "restore it from a copy" in err
    assert sorted(p.name for p in (tmp_path / "run").rglob("*")) == before
