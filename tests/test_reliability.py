"""Reliability: bad input is refused before any work, a killed run resumes
bit-identically, SIGINT saves and exits 130, a NaN loss stops with the last good state, and
checkpoints / recipes can never run code."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch
from safetensors.torch import load_file

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.cli import main
from hvd_adapters.engine import batch_maker
from hvd_adapters.wrap import HVDPolicy

REPO = Path(__file__).resolve().parent.parent
TINY = ["--set", "critic_preset=tiny", "--set", "critic_chunk_size=4", "--set",
        "critic_batch_size=16",
        "--set", "policy_batch_size=8", "--set", "policy_options.preset=tiny",
        "--set", "progress=false", "--set", "log_freq=1"]


def _env(**extra: str) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", **extra}
    env.pop("HVD_STOP_AFTER_STEP", None)
    env.update(extra)
    return env


def _cli(args: list[str], **extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hvd_adapters.cli", *args], cwd=REPO,
                          env=_env(**extra), capture_output=True, text=True, timeout=600)


def _tensors(checkpoint: Path) -> dict[str, dict[str, torch.Tensor]]:
    files = [checkpoint / "pretrained_model" / "model.safetensors",
             *sorted((checkpoint / "algorithm").glob("*.safetensors"))]
    return {str(f.relative_to(checkpoint)): load_file(str(f)) for f in files}


def _assert_bit_identical(a: Path, b: Path) -> None:
    ta, tb = _tensors(a), _tensors(b)
    assert set(ta) == set(tb) and len(ta) >= 5, (sorted(ta), sorted(tb))
    for rel in ta:
        assert set(ta[rel]) == set(tb[rel]), rel
        for key in ta[rel]:
            assert torch.equal(ta[rel][key], tb[rel][key]), f"{rel}:{key} differs"


def _curve(run: Path) -> list[dict]:
    rows = [json.loads(x) for x in (run / "logs" / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in rows]


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


# ---- 2. crash safety -------------------------------------------------------------------
def test_kill_in_both_phases_then_resume_is_bit_identical(toy_root, tmp_path):
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=9",
            "--set", "policy_steps=6", "--set", "save_freq=3"]
    ref = _cli([*args, "--out", str(tmp_path / "ref")])
    assert ref.returncode == 0, ref.stderr[-2000:]

    run = tmp_path / "killed"
    first = _cli([*args, "--out", str(run)], HVD_STOP_AFTER_STEP="critics:7")
    assert first.returncode == 137
    assert (run / "checkpoints" / "last").resolve().name == "critics-000006"
    second = _cli(["--out", str(run), "--resume", "--set", "progress=false"],
                  HVD_STOP_AFTER_STEP="policy:5")
    assert second.returncode == 137, second.stderr[-2000:]
    assert (run / "checkpoints" / "last").resolve().name == "policy-000003"
    third = _cli(["--out", str(run), "--resume"])
    assert third.returncode == 0, third.stderr[-2000:]

    _assert_bit_identical(tmp_path / "ref" / "checkpoints" / "policy-000006",
                          run / "checkpoints" / "policy-000006")
    # the logs of the resumed run read as one run: steps redone after a kill are not repeated
    assert _curve(tmp_path / "ref") == _curve(run)
    assert not list((run / "checkpoints").glob(".*tmp*"))


def test_a_conditioned_run_killed_in_phase_2_resumes_bit_identically(toy_root, tmp_path):
    """Advantage conditioning drops each sample's indicators at random in phase 2: a resumed
    run draws the same drops as one that was never stopped."""
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=4",
            "--set", "policy_steps=6", "--set", "save_freq=3", "--set", "method=conditioned"]
    ref = _cli([*args, "--out", str(tmp_path / "ref")])
    assert ref.returncode == 0, ref.stderr[-2000:]
    run = tmp_path / "killed"
    first = _cli([*args, "--out", str(run)], HVD_STOP_AFTER_STEP="policy:5")
    assert first.returncode == 137
    assert (run / "checkpoints" / "last").resolve().name == "policy-000003"
    second = _cli(["--out", str(run), "--resume"])
    assert second.returncode == 0, second.stderr[-2000:]
    _assert_bit_identical(tmp_path / "ref" / "checkpoints" / "policy-000006",
                          run / "checkpoints" / "policy-000006")


@pytest.mark.slow  # ~45 s; test_kill_in_both_phases_then_resume_is_bit_identical is the CI one
def test_real_sigkill_mid_phase_1_resumes_bit_identically(toy_root, tmp_path):
    """SIGKILL at an arbitrary moment (not a chosen step), then --resume."""
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=3000",
            "--set", "policy_steps=4", "--set", "save_freq=5"]
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hvd_adapters.cli", *args, "--out", str(run)],
                            cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (run / "checkpoints" / "critics-000010").is_dir():
        assert proc.poll() is None and time.time() < deadline, "the run ended before the kill"
        time.sleep(0.02)
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL
    last = ckpt.last_checkpoint(run)
    step = int(last.name.split("-")[1])
    target = step + 5  # the resumed run continues past the kill, to its next checkpoint
    resumed = _cli(["--out", str(run), "--resume"], HVD_STOP_AFTER_STEP=f"critics:{target}")
    assert resumed.returncode == 137, resumed.stderr[-2000:]
    ref = _cli([*args, "--out", str(tmp_path / "ref")], HVD_STOP_AFTER_STEP=f"critics:{target}")
    assert ref.returncode == 137, ref.stderr[-2000:]
    name = f"critics-{target:06d}"
    a, b = tmp_path / "ref" / "checkpoints" / name, run / "checkpoints" / name
    ta = {**_tensors(a), "opt": load_file(str(a / "training_state" / "optimizer.safetensors"))}
    tb = {**_tensors(b), "opt": load_file(str(b / "training_state" / "optimizer.safetensors"))}
    for rel in ta:
        for key in ta[rel]:
            assert torch.equal(ta[rel][key], tb[rel][key]), f"{rel}:{key}"


def test_sigint_saves_a_checkpoint_and_exits_130(toy_root, tmp_path):
    run = tmp_path / "run"
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=3000",
            "--set", "policy_steps=4", "--set", "save_freq=5", "--out", str(run)]
    proc = subprocess.Popen([sys.executable, "-m", "hvd_adapters.cli", *args], cwd=REPO,
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not (run / "checkpoints" / "critics-000005").is_dir():
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    match = re.search(r"interrupted at critics step (\d+); a checkpoint was saved at (\S+);"
                      r" continue with --resume", err)
    assert match, err[-2000:]
    step = int(match.group(1))
    assert (run / "checkpoints" / "last").resolve().name == f"critics-{step:06d}"
    policy, state = HVDPolicy.resume(run)
    assert (state["phase"], state["step"], state["complete"]) == ("critics", step, False)
    assert state["optimizer"] is not None and state["scheduler"]["last_epoch"] == step


# ---- 3. numerical safety ----------------------------------------------------------------
def _nan_after(monkeypatch, owner, name: str, good_calls: int) -> None:
    original = getattr(owner, name)
    calls = {"n": 0}

    def patched(*args, **kwargs):
        out = original(*args, **kwargs)
        calls["n"] += 1
        return out * float("nan") if calls["n"] > good_calls else out
    monkeypatch.setattr(owner, name, patched)


def test_nan_policy_loss_stops_with_the_last_good_checkpoint(toy_root, tmp_path, capsys,
                                                             monkeypatch):
    from hvd_policies.dp.adapter import DiffusionPolicyAdapter

    _nan_after(monkeypatch, DiffusionPolicyAdapter, "per_element_loss", 3)
    out = tmp_path / "run"
    code = main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=4",
                 "--set", "policy_steps=8", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert "policy step 4: the policy loss is not finite" in err
    assert "the last good state (step 3) is saved at" in err and "lower the learning rate" in err
    assert (out / "checkpoints" / "last").resolve().name == "policy-000003"
    for tensors in _tensors(out / "checkpoints" / "policy-000003").values():
        assert all(torch.isfinite(t.float()).all() for t in tensors.values())
    policy, state = HVDPolicy.resume(out)  # and it can be resumed from there
    assert (state["phase"], state["step"]) == ("policy", 3)


def test_nan_critic_loss_stops_with_the_last_good_checkpoint(toy_root, tmp_path, capsys,
                                                             monkeypatch):
    from hvd_adapters import objectives

    _nan_after(monkeypatch, objectives, "value_loss", 5)
    out = tmp_path / "run"
    code = main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=9",
                 "--set", "policy_steps=2", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "critics step 6: the critic loss is not finite" in err
    assert (out / "checkpoints" / "last").resolve().name == "critics-000005"
    assert not (out / "summary.json").exists()


def test_value_loss_clipping_is_logged(toy_data, tmp_path):
    from hvd_adapters.wrap import wrap_policy

    policy = wrap_policy("dp", critic="tiny", critic_steps=2, policy_steps=0, critic_chunk_size=4,
                         log_freq=1, critic_batch_size=8, policy_options={"preset": "tiny"},
                         progress=False)
    policy.fit_critics(toy_data, run_dir=tmp_path / "run")
    from hvd_adapters.weights import critic_losses

    batch = batch_maker(policy.state, toy_data).critic_batch(torch.arange(16))
    state = policy.state
    _, stats = critic_losses(state.q, state.q_target, state.v, batch, policy.config)
    assert 0.0 <= stats["u_clipped"] <= 1.0
    with torch.no_grad():  # V far below Q: every alpha*u is beyond U_CLIP
        _, low = critic_losses(state.q, state.q_target, lambda obs: state.v(obs) - 100.0,
                               batch, policy.config)
        _, high = critic_losses(state.q, state.q_target, lambda obs: state.v(obs) + 100.0,
                                batch, policy.config)
    assert low["u_clipped"] == 1.0 and high["u_clipped"] == 0.0
    assert torch.isfinite(torch.tensor(low["loss_v"]))
    logged = [r for r in _curve(tmp_path / "run") if r["phase"] == "critics"]
    assert len(logged) == 2 and all(0.0 <= r["u_clipped"] <= 1.0 for r in logged)
    weights = [r for r in _curve(tmp_path / "run") if r["phase"] == "weights"]
    assert "w_fraction_clipped" in weights[0]


# ---- 1. bad input: refused before any work, nothing written ------------------------------
def _edit_dataset(src: Path, dst: Path, drop: str | None = None, edit=None) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    data_file = next((dst / "data").rglob("*.parquet"))
    frame = pd.read_parquet(data_file)
    if drop is not None:
        frame = frame.drop(columns=[drop])
        info = json.loads((dst / "meta" / "info.json").read_text())
        del info["features"][drop]
        (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    if edit is not None:
        edit(frame)
    frame.to_parquet(data_file)
    return dst


def _set_nan(column: str):
    def edit(frame):
        rows = frame.index[frame["episode_index"] == 7]
        row = rows[3]
        if isinstance(frame.at[row, column], float) or frame[column].dtype != object:
            frame.loc[row, column] = float("inf") if column == "next.reward" else float("nan")
        else:
            value = frame.at[row, column].copy()
            value[2] = float("nan")
            frame.at[row, column] = value
    return edit


@pytest.mark.parametrize("drop,edit,message", [
    ("next.reward", None, "no 'next.reward' feature; label its rewards first"),
    ("source", None, "no 'source' column says which episodes are expert demos"),
    (None, _set_nan("action"), "action holds NaN or inf in 1 frame(s) of 1 episode(s), first in "
                               "episode_index 7 at frame 3"),
    (None, _set_nan("observation.state"), "observation.state holds NaN or inf in 1 frame(s)"),
    (None, _set_nan("next.reward"), "next.reward holds NaN or inf in 1 frame(s) of 1 episode(s), "
                                    "first in episode_index 7 at frame 3"),
], ids=["no-reward", "no-source", "nan-action", "nan-state", "inf-reward"])
def test_bad_dataset_is_refused_and_nothing_written(toy_root, tmp_path, capsys, drop, edit,
                                                    message):
    root = _edit_dataset(toy_root, tmp_path / "bad", drop, edit)
    out = tmp_path / "never"
    code = main(["--policy", "dp", "--dataset", str(root), *TINY, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and str(root) in err, err
    assert not out.exists()


def test_short_episodes_refused_or_skipped_and_reported(toy_root, toy_data, tmp_path, capsys):
    lengths = (toy_data.episode_end - toy_data.episode_start).tolist()
    chunk = min(lengths) + 1  # the shortest episode(s) are shorter than one chunk
    short = [i for i, n in enumerate(lengths) if n < chunk]
    names = ", ".join(f"episode_index {int(toy_data.episode_index[i])}" for i in short[:10])
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set",
            f"critic_chunk_size={chunk}",
            "--set", "critic_steps=2", "--set", "policy_steps=2"]
    out = tmp_path / "refused"
    assert main([*args, "--short-episodes", "refuse", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert (f"{len(short)} episode(s) are shorter than one chunk "
            f"(critic_chunk_size={chunk} frames): "
            f"{names}") in err
    assert "--short-episodes skip" in err and not out.exists()
    out = tmp_path / "skipped"
    assert main([*args, "--out", str(out)]) == 0
    frames = sum(lengths[i] for i in short)
    assert (f"skipped {len(short)} episodes shorter than one chunk ({frames} frames"
            in capsys.readouterr().out)
    report = json.loads((out / "summary.json").read_text())["data_report"]
    assert len(report.pop("fingerprint")) == 64  # sha256 of the frames trained on
    assert report == {"short_episodes": "skip", "min_length": chunk,
                      "episodes_skipped": len(short), "frames_skipped": frames,
                      "skipped": [int(toy_data.episode_index[i]) for i in short]}
    saved = HVDPolicy.from_pretrained(out).state.data_report
    assert {k: v for k, v in saved.items() if k != "fingerprint"} == report
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == toy_data.num_episodes - len(short)


@pytest.mark.parametrize("hierarchy,message", [
    ("{a: '0:3'}", "belong to no level"),
    ("{a: '0:12', b: '10:21'}", "action dim 10"),
    ("{a: '0:12', b: '12:25'}",
     "hierarchy uses action dims [21, 22, 23, 24] but the action has 21"),
    ("nope_preset", "nope_preset"),
], ids=["misses", "repeats", "overruns", "unknown-preset"])
def test_bad_hierarchy_is_refused(toy_root, tmp_path, capsys, hierarchy, message):
    out = tmp_path / "never"
    code = main(["--policy", "dp", "--dataset", str(toy_root), "--set", f"hierarchy={hierarchy}",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert not out.exists()


def test_action_dim_differing_from_the_adapter_is_refused(toy_data):
    from hvd_adapters.adapter import AdapterError, build_adapter
    from hvd_adapters.config import HVDConfig

    features = toy_data.features()
    features.action_dim = 14
    adapter = build_adapter("dp", features, {"preset": "tiny"})
    policy = HVDPolicy(adapter, HVDConfig(critic_chunk_size=4))
    with pytest.raises(AdapterError, match=r"expects action dim 14 .* has 21 \(feature 'action'\)"):
        policy.prepare(toy_data)


def test_unknown_dataset_name_lists_the_known_ones(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["--policy", "dp", "--dataset", "wb5O", "--out", str(out)]) == 2
    assert "neither a folder nor a known name (wb50, wb50-sim, toy)" in capsys.readouterr().err
    assert not out.exists()


def test_dataset_path_that_is_a_file_is_refused(tmp_path, capsys):
    file = tmp_path / "data.txt"
    file.write_text("x")
    recipe = tmp_path / "r.yaml"
    recipe.write_text(f"policy: dp\ndataset: {file}\n")
    assert main(["--recipe", str(recipe), "--out", str(tmp_path / "never")]) == 2
    assert f"resolves to {file}, which is not a folder" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("text,message", [
    ("policy: dp\ncritic_step: 5\n", "unknown setting(s) ['critic_step']"),
    ("policy: dp\ncritic_steps: many\n", "critic_steps must be int"),
    ("policy: dp\nalpha: [1, 2]\n", "alpha must be float"),
    ("policy: 'os:system'\n", "unknown policy 'os:system'; registered adapters: "),
    ("policy: dp\n_target_: os.system\n", "unknown setting(s) ['_target_']"),
    ("policy: dp\nhierarchy: !!python/object/apply:os.system ['touch {sentinel}']\n",
     "is not valid YAML"),
], ids=["unknown-key", "wrong-type-int", "wrong-type-float", "policy-as-code", "target-key",
        "yaml-python-tag"])
def test_bad_recipe_is_refused(toy_root, tmp_path, capsys, text, message):
    sentinel = tmp_path / "pwned"
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(text.format(sentinel=sentinel))
    out = tmp_path / "never"
    code = main(["--recipe", str(recipe), "--dataset", str(toy_root), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    if "unknown setting" in message or "must be" in message:
        assert str(recipe) in err  # the message names the file
    assert not out.exists() and not sentinel.exists()


@pytest.fixture(scope="module")
def finished_run(toy_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=2",
                 "--set", "policy_steps=2", "--out", str(out)]) == 0
    return out


def test_checkpoint_of_another_backbone_is_refused(finished_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    before = _snapshot(run)
    assert main(["--out", str(run), "--resume", "--policy", "wbvima"]) == 2
    assert "--policy 'wbvima' differs from the run's 'dp'" in capsys.readouterr().err
    with pytest.raises(ckpt.CheckpointError, match="adapter is 'dp', not 'wbvima'; this "
                                                   "checkpoint is from another backbone"):
        HVDPolicy.from_pretrained(run, expect_adapter="wbvima")
    # the adapter's own config says another backbone than the algorithm folder
    last = ckpt.last_checkpoint(run)
    cfg_file = last / "pretrained_model" / "hvd_adapter.json"
    cfg = json.loads(cfg_file.read_text())
    cfg["adapter"] = "wbvima"
    cfg_file.write_text(json.dumps(cfg))
    ckpt.write_checksums(last)  # a consistent checkpoint, not a damaged one
    with pytest.raises(Exception, match="holds a 'wbvima' checkpoint, not 'dp'"):
        HVDPolicy.from_pretrained(run)
    cfg_file.write_text(json.dumps({**cfg, "adapter": "dp"}))
    assert set(_snapshot(run)) == set(before)


def test_checkpoint_of_another_version_is_refused(finished_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    meta_file = ckpt.last_checkpoint(run) / "algorithm" / "hvd.json"
    meta = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps({**meta, "format_version": 99}))
    ckpt.write_checksums(meta_file.parent.parent)  # consistent, only of another format
    before = _snapshot(run)
    assert main(["--out", str(run), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "format_version 99, but this version of hvd-adapters reads format 1" in err
    assert str(meta_file) in err
    assert _snapshot(run) == before
    # weights that do not fit the network the config describes
    meta_file.write_text(json.dumps(meta))
    q_file = meta_file.parent / "q.safetensors"
    tensors = load_file(str(q_file))
    key = next(iter(tensors))
    tensors[key] = torch.zeros(3, 3)
    ckpt.save_tensors(q_file, tensors)
    ckpt.write_checksums(meta_file.parent.parent)
    with pytest.raises(ckpt.CheckpointError, match="does not fit the network its config"):
        HVDPolicy.from_pretrained(run)


def test_optimizer_state_of_another_network_is_refused(tmp_path):
    def adamw(*shapes):
        params = [torch.nn.Parameter(torch.zeros(shape)) for shape in shapes]
        return torch.optim.AdamW(params), params

    saved, params = adamw((3, 4), (4,))
    for p in params:
        p.grad = torch.ones_like(p)
    saved.step()
    meta, tensors = ckpt.optimizer_to_files(saved)
    same, _ = adamw((3, 4), (4,))
    ckpt.load_optimizer(same, meta, tensors, tmp_path)
    assert torch.equal(same.state_dict()["state"][0]["exp_avg"], saved.state[params[0]]["exp_avg"])
    # as many parameters, other shapes: torch alone would load it and fail at the next step
    with pytest.raises(ckpt.CheckpointError,
                       match=r"does not fit the network \(parameter 0 exp_avg \(3, 4\), "
                             r"network \(1, 3, 4\)"):
        ckpt.load_optimizer(adamw((1, 3, 4), (1, 4))[0], meta, tensors, tmp_path)
    with pytest.raises(ckpt.CheckpointError, match="2 parameters saved, 1 in the network"):
        ckpt.load_optimizer(adamw((3, 4))[0], meta, tensors, tmp_path)


def test_resume_refuses_changed_settings_and_missing_checkpoints(finished_run, tmp_path, capsys):
    assert main(["--out", str(finished_run), "--resume", "--set", "alpha=2.0"]) == 2
    assert "settings ['alpha'] differ from the run's" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "nothing"), "--resume"]) == 2
    assert "is not an hvd-wrap run folder to resume" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()


def test_resume_before_the_first_checkpoint_restarts_the_run(toy_root, tmp_path):
    run = tmp_path / "run"
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=4",
            "--set", "policy_steps=2", "--set", "save_freq=3"]
    assert _cli([*args, "--out", str(run)], HVD_STOP_AFTER_STEP="critics:2").returncode == 137
    assert not (run / "checkpoints").exists() and (run / "logs" / "metrics.jsonl").is_file()
    resumed = _cli(["--out", str(run), "--resume"])
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "no complete checkpoint yet; restarting the run from step 0" in resumed.stdout
    steps = [(r["phase"], r["step"]) for r in _curve(run)]
    assert steps.count(("critics", 1)) == 1 and ("policy", 2) in steps


def test_resume_of_a_finished_run_changes_no_weights(finished_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    assert main(["--out", str(run), "--resume"]) == 0
    _assert_bit_identical(ckpt.last_checkpoint(finished_run), ckpt.last_checkpoint(run))


# ---- 4. security ------------------------------------------------------------------------
def test_no_pickle_or_torch_load_in_the_package():
    """Checkpoints are read as safetensors + JSON only: nothing in the package can unpickle."""
    banned = re.compile(r"\btorch\.load\b|\bimport pickle\b|\bfrom pickle\b|\bpickle\.loads?\b|"
                        r"\bcloudpickle\b|\bdill\b|\bjoblib\b|yaml\.load\(|yaml\.unsafe_load|"
                        r"weights_only\s*=\s*False|\bnp\.load\(|allow_pickle\s*=\s*True|"
                        r"\bimportlib\.import_module\(|\b__import__\(|(?<![.\w])eval\(|(?<![.\w])exec\(")
    hits = []
    for folder in ("hvd_adapters", "policies"):
        for file in (REPO / folder).rglob("*.py"):
            for number, line in enumerate(file.read_text().splitlines(), 1):
                if banned.search(line):
                    hits.append(f"{file.relative_to(REPO)}:{number}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_pickle_files_in_a_checkpoint_are_never_read(finished_run, tmp_path, monkeypatch):
    import pickle

    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    sentinel = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {sentinel}",))
    last = ckpt.last_checkpoint(run)
    for rel in ("pretrained_model/model.pt", "pretrained_model/pytorch_model.bin",
                "algorithm/q.pkl", "training_state/optimizer.pt", "training_state/rng.pth"):
        (last / rel).write_bytes(pickle.dumps(Exploit()))

    def refuse(*args, **kwargs):
        raise AssertionError("a checkpoint was unpickled")
    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    opened = []
    real_open = open

    def spy_open(file, *args, **kwargs):
        opened.append(str(file))
        return real_open(file, *args, **kwargs)
    monkeypatch.setattr("builtins.open", spy_open)
    HVDPolicy.from_pretrained(run)
    HVDPolicy.resume(run)
    assert not sentinel.exists()
    assert not [f for f in opened if f.endswith((".pt", ".pkl", ".bin", ".pth"))]
