"""Reliability: damaged checkpoints, checksums and keep_last; every bad input and
fault exits 2 with a message naming the file, key, dim or episode, and writes nothing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.cli import main
from hvd_adapters.wrap import HVDPolicy

TINY = ["--set", "critic_preset=tiny", "--set", "critic_chunk_size=4", "--set",
        "critic_batch_size=16",
        "--set", "policy_batch_size=8", "--set", "policy_options.preset=tiny",
        "--set", "progress=false", "--set", "log_freq=1"]


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


def _weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    files = [checkpoint / "pretrained_model" / "model.safetensors",
             *sorted((checkpoint / "algorithm").glob("*.safetensors"))]
    return {f"{f.name}:{k}": v for f in files for k, v in load_file(str(f)).items()}


def _cut(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.fixture(scope="module")
def saved_run(toy_root, tmp_path_factory):
    """A finished tiny run with checkpoints critics-2, critics-4, policy-2, policy-4."""
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=4",
                 "--set", "policy_steps=4", "--set", "save_freq=2", "--out", str(out)]) == 0
    return out


def _copy(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(run, dst, symlinks=True)
    return dst


# ---- checksums -----------------------------------------------------------------------------
def test_every_checkpoint_carries_checksums_of_its_files(saved_run):
    names = sorted(p.name for p in (saved_run / "checkpoints").iterdir()
                   if p.is_dir() and not p.is_symlink())
    assert names == ["critics-000002", "critics-000004", "policy-000002", "policy-000004"]
    for name in names:
        folder = saved_run / "checkpoints" / name
        manifest = json.loads((folder / ckpt.CHECKSUMS).read_text())
        files = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
        assert set(manifest["files"]) == files - {ckpt.CHECKSUMS}
        assert "pretrained_model/model.safetensors" in manifest["files"]
        assert ckpt.checksum_problems(folder) == []


def test_resume_falls_back_to_the_newest_intact_checkpoint(saved_run, tmp_path, capsys):
    run = _copy(saved_run, tmp_path)
    reference = _weights(saved_run / "checkpoints" / "policy-000004")
    model = run / "checkpoints" / "policy-000004" / "pretrained_model" / "model.safetensors"
    _cut(model)
    assert main(["--out", str(run), "--resume"]) == 0
    err = capsys.readouterr().err
    assert ("passed over 1 damaged checkpoint(s) (policy-000004: " f"{model} holds") in err
    assert "were written (cut short or overwritten)); resuming from " in err
    assert f"{run / 'checkpoints' / 'policy-000002'}, the newest intact one" in err
    # the resumed run redid steps 3-4 and wrote policy-000004 again, as it was
    assert (run / "checkpoints" / "last").resolve().name == "policy-000004"
    assert ckpt.checksum_problems(run / "checkpoints" / "policy-000004") == []
    resumed = _weights(run / "checkpoints" / "policy-000004")
    assert set(resumed) == set(reference)
    assert all(torch.equal(resumed[k], reference[k]) for k in reference)


def test_resume_with_every_checkpoint_damaged_is_refused(saved_run, tmp_path, capsys):
    run = _copy(saved_run, tmp_path)
    for folder in (run / "checkpoints").iterdir():
        if folder.is_dir():
            _cut(folder / "training_state" / "rng.safetensors")
    before = _snapshot(run)
    assert main(["--out", str(run), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "every checkpoint is damaged (newest: " in err and "Traceback" not in err
    assert "start the run again in a new --out" in err
    assert _snapshot(run) == before


@pytest.mark.parametrize("damage", ["cut", "flip", "json", "drop"])
def test_damaged_checkpoint_is_named_by_export_explain_and_eval(saved_run, tmp_path, capsys,
                                                                 damage):
    run = _copy(saved_run, tmp_path)
    last = run / "checkpoints" / "policy-000004"
    target = {"cut": last / "pretrained_model" / "model.safetensors",
              "flip": last / "algorithm" / "q.safetensors",
              "json": last / "algorithm" / "hvd.json",
              "drop": last / "algorithm" / "v.safetensors"}[damage]
    if damage == "cut":
        _cut(target)
    elif damage == "flip":
        data = bytearray(target.read_bytes())
        data[-5] ^= 0xFF
        target.write_bytes(bytes(data))
    elif damage == "json":
        target.write_text(target.read_text().replace("{", "[", 1))
    else:
        target.unlink()
    before = _snapshot(run)
    commands = [["export", str(run), "--out", str(tmp_path / "export")],
                ["explain", str(run), "--episode", "0"],
                ["eval", "--policy-checkpoint", str(run), "--episodes", "1", "--workers", "1"]]
    for command in commands:
        assert main(command) == 2, command
        err = capsys.readouterr().err
        assert f"checkpoint {last} is damaged: {target}" in err, err
        intact = run / "checkpoints" / "policy-000002"
        assert f"the newest intact checkpoint of the run is {intact}" in err, err
        assert "Traceback" not in err
    assert _snapshot(run) == before and not (tmp_path / "export").exists()


def test_checkpoint_without_checksums_damaged_is_named(saved_run, tmp_path, capsys):
    """A checkpoint written before checksums existed: the file that cannot be read is named."""
    run = _copy(saved_run, tmp_path)
    for folder in (run / "checkpoints").iterdir():
        if folder.is_dir() and not folder.is_symlink():
            (folder / ckpt.CHECKSUMS).unlink()
    model = run / "checkpoints" / "policy-000004" / "pretrained_model" / "model.safetensors"
    _cut(model, 0.3)
    assert main(["export", str(run), "--out", str(tmp_path / "export")]) == 2
    err = capsys.readouterr().err
    assert "a file of the policy cannot be read (SafetensorError" in err, err
    assert "the checkpoint is damaged" in err
    assert main(["--out", str(run), "--resume", "--set", "policy_steps=4"]) == 0
    assert "passed over 1 damaged checkpoint(s) (policy-000004:" in capsys.readouterr().err


def test_damaged_last_pointer_and_config(saved_run, tmp_path, capsys):
    run = _copy(saved_run, tmp_path)
    (run / "checkpoints" / "last").unlink()
    (run / "checkpoints" / "last").write_text("\x00garbage")  # a text pointer of an older run
    with pytest.raises(ckpt.CheckpointError, match="last is missing or names no checkpoint "
                       "folder .* the newest intact checkpoint is .*policy-000004"):
        HVDPolicy.from_pretrained(run)
    policy, state = HVDPolicy.resume(run)  # resume picks the newest by name
    assert state["checkpoint"].endswith("policy-000004") and state["damaged"] == []
    (run / "config.json").write_text('{"policy": "dp", ')
    before = _snapshot(run)
    assert main(["--out", str(run), "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"{run / 'config.json'} is damaged (JSONDecodeError" in err
    assert "restore it from a copy, or start the run again in a new --out" in err
    assert _snapshot(run) == before


# ---- keep_last -------------------------------------------------------------------------------
def test_keep_last_prunes_old_checkpoints(toy_root, tmp_path):
    out = tmp_path / "run"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=3",
                 "--set", "policy_steps=3", "--set", "save_freq=1", "--set", "keep_last=2",
                 "--out", str(out)]) == 0
    names = sorted(p.name for p in (out / "checkpoints").iterdir()
                   if p.is_dir() and not p.is_symlink())
    assert names == ["policy-000002", "policy-000003"]
    assert json.loads((out / "config.json").read_text())["keep_last"] == 2


def test_keep_last_never_prunes_the_newest_intact_checkpoint(saved_run, tmp_path):
    run = _copy(saved_run, tmp_path)
    _cut(run / "checkpoints" / "policy-000004" / "algorithm" / "hvd.json")
    deleted = ckpt.prune(run, 1)
    left = sorted(p.name for p in (run / "checkpoints").iterdir()
                  if p.is_dir() and not p.is_symlink())
    assert left == ["policy-000002", "policy-000004"]  # the newest, and the newest intact
    assert sorted(p.name for p in deleted) == ["critics-000002", "critics-000004"]
    assert ckpt.prune(run, 0) == []


def test_keep_last_may_be_set_on_resume_and_is_validated(saved_run, tmp_path, capsys):
    run = _copy(saved_run, tmp_path)
    assert main(["--out", str(run), "--resume", "--set", "keep_last=1"]) == 0
    assert main(["--policy", "dp", "--dataset", "toy", "--set", "keep_last=-1",
                 "--out", str(tmp_path / "never")]) == 2
    assert "keep_last must be >= 0 (0 keeps every checkpoint), got -1" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


# ---- hierarchy -------------------------------------------------------------------------------
def test_ignored_key_of_the_plain_form_means_ignored_dims():
    from hvd_adapters.hierarchy import resolve_hierarchy

    h = resolve_hierarchy({"base": "0:3", "arms": [3, 4, 5], "ignored": "6:8"}, 8)
    assert h.names == ("base", "arms") and h.ignored == (6, 7)
    assert resolve_hierarchy({"a": "0:4", "ignored": []}, 4).names == ("a",)
    levels = resolve_hierarchy({"levels": [{"name": "a", "dims": "0:3"}], "ignored": [3]}, 4)
    assert levels.names == ("a",) and levels.ignored == (3,)


@pytest.mark.parametrize("hierarchy,message", [
    ("{base: '0:3', torso: '3:7', arms: '7:19', ignored: [19, 20]}", None),
    ("{base: '0:3', rest: '3:21', ignored: [20]}", "action dim 20 is both ignored and in level"),
    ("{base: 'a:b', rest: '3:21'}", "level 'base': cannot read indices 'a:b'"),
    ("{base: {start: 0}, rest: '3:21'}", "level 'base': {'start': 0} needs int 'start' and"),
    ("{levels: [{name: a, dims: '0:21'}], ignore: [3]}", "unknown key(s) ['ignore']"),
    ("{levels: [{name: a}]}", "'levels' must be a list of {name, dims}"),
], ids=["ignored-ok", "ignored-overlap", "bad-range", "bad-mapping", "levels-typo",
        "levels-no-dims"])
def test_custom_hierarchy_from_the_command_line(toy_root, tmp_path, capsys, hierarchy, message):
    out = tmp_path / "run"
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=1",
            "--set", "policy_steps=1", "--set", f"hierarchy={hierarchy}", "--out", str(out)]
    if message is None:
        assert main(args) == 0
        levels = HVDPolicy.from_pretrained(out).hierarchy
        assert levels.names == ("base", "torso", "arms") and levels.ignored == (19, 20)
        return
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not out.exists()


# ---- settings LeRobot, torch or the critics would refuse only later -----------------------
@pytest.mark.parametrize("setting,message", [
    ("critic_preset=huge", "critic_preset 'huge' is unknown; known: ['cpu', 'paper', 'tiny']"),
    ("critic.foo=1", "critic: unknown setting(s) ['foo']; allowed: ["),
    ("critic.width=abc", "critic.width must be int >= 1, got 'abc'"),
    ("critic.value_mlp=[32, x]", "critic.value_mlp must be tuple[int, ...], got [32, 'x']"),
    ("critic=5", "critic must be dict, got 5"),
    ("policy_options.diffusion.horizon=abc",
     "the 'dp' policy refused its options (policy_options {'preset': 'tiny', 'diffusion': "
     "{'horizon': 'abc'}}): TypeError"),
    ("policy_options.diffusion.foo=1", "unexpected keyword argument 'foo'"),
    ("policy.device=banana", "device 'banana' is not a torch device; use cpu, cuda, cuda:N or mps"),
    ("policy.device=cuda", "device 'cuda': this machine has no CUDA GPU"),
], ids=["critic-preset", "critic-key", "critic-type", "critic-tuple", "critic-not-dict",
        "lerobot-type", "lerobot-key", "device-name", "device-cuda"])
def test_bad_setting_is_refused_before_anything_is_written(toy_root, tmp_path, capsys, setting,
                                                           message):
    if setting == "policy.device=cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "never"
    code = main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=1",
                 "--set", "policy_steps=1", "--set", setting, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err, err
    assert not out.exists()


def test_bad_critic_setting_in_a_recipe_names_the_recipe(toy_root, tmp_path, capsys):
    recipe = tmp_path / "r.yaml"
    recipe.write_text("policy: dp\ncritic_preset: huge\n")
    out = tmp_path / "never"
    assert main(["--recipe", str(recipe), "--dataset", str(toy_root), "--out", str(out)]) == 2
    assert "critic_preset 'huge' is unknown" in capsys.readouterr().err
    assert not out.exists()


def test_resume_with_a_bad_critic_setting_changes_nothing(saved_run, tmp_path, capsys):
    run = _copy(saved_run, tmp_path)
    before = _snapshot(run)
    assert main(["--out", str(run), "--resume", "--set", "critic.foo=1"]) == 2
    assert "critic: unknown setting(s) ['foo']" in capsys.readouterr().err
    assert _snapshot(run) == before


# ---- datasets: --expert-episodes, damaged files ---------------------------------------------
def _copy_dataset(toy_root: Path, dst: Path, drop_source: bool = False) -> Path:
    import pandas as pd

    shutil.copytree(toy_root, dst)
    if drop_source:
        for data_file in (dst / "data").rglob("*.parquet"):
            pd.read_parquet(data_file).drop(columns=["source"]).to_parquet(data_file)
        info = json.loads((dst / "meta" / "info.json").read_text())
        del info["features"]["source"]
        (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return dst


@pytest.fixture(scope="module")
def no_source_root(toy_root, tmp_path_factory):
    return _copy_dataset(toy_root, tmp_path_factory.mktemp("data") / "nosource", True)


@pytest.mark.parametrize("episodes,message", [
    ("a,b", "--expert-episodes 'a,b': ['a', 'b'] are not episode indices; write the expert "
            "episodes' episode_index values separated by commas"),
    ("0,,2", "['']"),
    ("0,-1", "['-1']"),
    ("0,99", "--expert-episodes names episode(s) [99], which the dataset does not have (it has "
             "15 episodes, episode_index 0-14); name existing episodes"),
], ids=["letters", "empty-item", "negative", "out-of-range"])
def test_bad_expert_episodes_are_refused(no_source_root, tmp_path, capsys, episodes, message):
    out = tmp_path / "never"
    assert main(["--policy", "dp", "--dataset", str(no_source_root), *TINY,
                 "--expert-episodes", episodes, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not out.exists()


def test_expert_episodes_with_a_source_column_are_refused(toy_root, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--expert-episodes", "0,1",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "the dataset has a 'source' column, which already says which episodes are expert" in err
    assert "drop --expert-episodes" in err and not out.exists()


def test_expert_episodes_without_a_source_column_are_used(no_source_root):
    from hvd_adapters.data.offline import load_lerobot_dataset

    data = load_lerobot_dataset(no_source_root, expert_episodes=[0, 3])
    expert = sorted(set(data.episode_index[data.episode[data.is_expert]].tolist()))
    assert expert == [0, 3]


@pytest.mark.parametrize("target,damage", [
    ("data/chunk-000/file-000.parquet", "cut"),
    ("data/chunk-000/file-000.parquet", "garbage"),
    ("meta/episodes/chunk-000/file-000.parquet", "cut"),
    ("meta/info.json", "garbage"),
], ids=["data-cut", "data-garbage", "episodes-cut", "info-json"])
def test_damaged_dataset_file_is_named(toy_root, tmp_path, capsys, target, damage):
    root = _copy_dataset(toy_root, tmp_path / "bad")
    path = root / target
    assert path.is_file(), sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    if damage == "cut":
        _cut(path, 0.6)
    else:
        path.write_bytes(b"\x00not a parquet file{" * 10)
    out = tmp_path / "never"
    assert main(["--policy", "dp", "--dataset", str(root), *TINY, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path} is damaged (" in err and "Traceback" not in err, err
    assert not out.exists()


# ---- --out that cannot be written ----------------------------------------------------------
def test_out_under_a_regular_file_is_refused(toy_root, tmp_path, capsys):
    file = tmp_path / "file.txt"
    file.write_text("x")
    for out, message in ((file / "run", f"--out {file / 'run'} lies under the file {file}, "
                                        "not a folder; choose another --out"),
                         (file, f"--out {file} is a file, not a folder")):
        assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
    assert file.read_text() == "x"


def test_out_on_a_read_only_filesystem_is_refused(toy_root, tmp_path, capsys, monkeypatch):
    import errno
    import os

    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == ro
                        else real_access(p, mode, **kw))
    out = ro / "runs" / "run"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--out {out}: {ro} is not writable (a read-only filesystem or no permission)" in err
    monkeypatch.setattr(os, "access", real_access)
    # the filesystem refuses the write itself (os.access said yes): nothing is left behind
    real_mkdir = Path.mkdir

    def read_only_mkdir(self, *args, **kwargs):
        if ro in self.parents or self == ro:
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        return real_mkdir(self, *args, **kwargs)
    monkeypatch.setattr(Path, "mkdir", read_only_mkdir)
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=1",
                 "--set", "policy_steps=1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--out {out}: cannot write the run folder (Read-only file system)" in err, err
    assert list(ro.iterdir()) == []


# ---- the generic LeRobot adapter given another backbone's checkpoint ------------------------
def test_generic_adapter_names_the_backbone_a_checkpoint_holds(saved_run):
    from hvd_adapters.adapter import AdapterError
    from hvd_policies.lerobot_generic.adapter import LeRobotAdapter

    folder = saved_run / "checkpoints" / "policy-000004" / "pretrained_model"
    with pytest.raises(AdapterError) as info:
        LeRobotAdapter.bind("act").from_pretrained(folder)
    assert str(info.value) == (f"{folder} holds a 'dp' checkpoint, not a LeRobot 'act' policy; "
                               "load it with --policy dp")
    assert "None" not in str(info.value)


# ---- eval of a policy the simulator does not fit ----------------------------------------------
def test_eval_of_a_policy_of_other_dims_is_refused_before_rollouts(saved_run, tmp_path, capsys):
    from hvd_adapters.sim.env import STATE_DIM

    spec = HVDPolicy.from_pretrained(saved_run).adapter.spec
    assert spec.state_dim != STATE_DIM  # the toy robot's state
    out = tmp_path / "report.json"
    assert main(["eval", "--policy-checkpoint", str(saved_run), "--episodes", "1", "--workers",
                 "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert (f"{saved_run}: the policy reads a state of {spec.state_dim} dims and writes actions "
            f"of {spec.action_dim}, but WB-Sim's state has {STATE_DIM} dims and its action 21 "
            "(r1_21dof); evaluate a policy trained on a WB-Sim dataset") in err, err
    assert "Traceback" not in err and not out.exists()
