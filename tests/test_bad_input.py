"""Bad input and faults: nothing a user types deletes their files, one writer per
run folder, every setting checked before a run folder exists, and the Python API (wrap_policy,
select_action) as careful as the CLI. Every user error exits 2 with one `hvd-wrap: error:`
line, no traceback and nothing half-written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import lerobot.datasets.lerobot_dataset  # noqa: F401 - see below
import numpy as np
import pytest

from hvd_adapters import folders
from hvd_adapters.cli import main
from hvd_adapters.wrap import HVDPolicy, wrap_policy

# LeRobot's import gives the root logger a handler on the sys.stderr of that moment: imported
# here, outside any test's capsys, that stream outlives the tests (a first import inside a
# capsys test would leave later tests logging into its closed stream)

TINY = ["--set", "critic_preset=tiny", "--set", "critic_chunk_size=4", "--set",
        "critic_batch_size=8",
        "--set", "policy_batch_size=4", "--set", "policy_options.preset=tiny",
        "--set", "progress=false", "--set", "log_freq=1"]
FAST = dict(critic="tiny", critic_steps=2, policy_steps=2, critic_chunk_size=4, log_freq=1,
            critic_batch_size=8, policy_batch_size=4, policy_options={"preset": "tiny"},
            progress=False)


def _refused(capsys, args: list[str], *words: str) -> str:
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2, err[-2000:]
    assert "Traceback" not in err
    lines = [line for line in err.splitlines()
             if line.strip() and not line.startswith("hvd-wrap: note: ")]
    assert len(lines) == 1 and lines[0].startswith("hvd-wrap: error: "), err
    for word in words:
        assert word in err, (word, err)
    return err


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def finished_run(toy_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=2",
                 "--set", "policy_steps=2", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def trained(toy_data):
    policy = wrap_policy("dp", hierarchy={"base": "0:3", "torso": "3:7", "arms": "7:21"}, **FAST)
    policy.fit(toy_data)
    return policy


# ---- 1. --overwrite removes only a folder the project made ----------------------------------
def test_make_dataset_overwrite_refuses_a_folder_it_did_not_make(tmp_path, capsys):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "thesis.txt").write_text("x")
    _refused(capsys, ["make-dataset", "wb50-sim", "--tasks", "CupUpright",
                      "--episodes-per-source", "0=1,1=0,2=0", "--out", str(victim),
                      "--overwrite"], str(victim), folders.MARKER)
    assert [p.name for p in victim.iterdir()] == ["thesis.txt"]


def test_make_dataset_overwrite_replaces_a_dataset_it_made(tmp_path, capsys):
    from hvd_adapters.data.toy import make_toy_dataset

    made = make_toy_dataset(tmp_path / "ds", episodes=(1, 0, 0))
    assert folders.made_by_project(made, "dataset")
    assert main(["make-dataset", "wb50-sim", "--tasks", "CupUpright", "--episodes-per-source",
                 "0=1,1=0,2=0", "--out", str(made), "--overwrite"]) == 0
    assert (made / "meta" / "wbsim_episodes.json").is_file()
    assert folders.made_by_project(made, "dataset")


def test_make_dataset_from_python_refuses_a_folder_it_did_not_make(tmp_path):
    from hvd_adapters.sim.dataset import make_dataset

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("x")
    with pytest.raises(FileExistsError, match="mine holds files hvd-adapters did not make"):
        make_dataset(tmp_path / "mine", size=1, tasks=["CupUpright"], overwrite=True,
                     log=lambda *_: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
    assert (tmp_path / "mine" / "notes.txt").read_text() == "x"


def test_make_toy_dataset_overwrite_refuses_a_folder_it_did_not_make(tmp_path):
    from hvd_adapters.data.toy import make_toy_dataset

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("x")
    with pytest.raises(FileExistsError, match="mine holds files hvd-adapters did not make"):
        make_toy_dataset(tmp_path / "mine", episodes=(1, 0, 0), overwrite=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "x"


def test_make_dataset_without_overwrite_on_an_existing_folder_exits_2(tmp_path, capsys):
    (tmp_path / "ds").mkdir()
    _refused(capsys, ["make-dataset", "wb50-sim", "--out", str(tmp_path / "ds")],
             "already exists")


# ---- 2. select_action refuses non-finite or misshaped observations --------------------------
@pytest.mark.parametrize("obs,message", [
    ({"observation.state": np.full(42, np.nan)}, "'observation.state' holds 42 non-finite"),
    ({"observation.state": np.r_[np.zeros(41), np.inf]}, "first at index [41]"),
    ({"observation.state": np.zeros(7)}, "'observation.state' has shape (7,), the 'dp' policy "
     "reads (42,)"),
    ({"observation.state": "abc"}, "'observation.state' is not an array of numbers"),
    ({"state": np.zeros(42)}, "the observation lacks 'observation.state' (it has ['state'])"),
])
def test_select_action_refuses_bad_observations_naming_the_key(trained, obs, message):
    trained.reset()
    with pytest.raises(ValueError) as raised:
        trained.select_action(obs)
    assert message in str(raised.value)
    trained.reset()
    action = trained.select_action({"observation.state": np.zeros(42)})
    assert action.shape == (21,) and np.isfinite(action).all()


# ---- 3. wrap_policy(...).fit into a folder holding another run ------------------------------
def test_fit_into_a_finished_run_is_refused_and_changes_nothing(finished_run, toy_data,
                                                                tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    before = _snapshot(run)
    policy = wrap_policy("dp", **FAST)
    with pytest.raises(FileExistsError, match="holds a run already .*HVDPolicy.resume"):
        policy.fit(toy_data, run_dir=run)
    assert _snapshot(run) == before


def test_fit_critics_then_fit_policy_into_one_run_dir(toy_data, tmp_path):
    run = tmp_path / "run"
    policy = wrap_policy("dp", **FAST)
    policy.fit_critics(toy_data, run_dir=run)
    policy.fit_policy(toy_data, run_dir=run)  # the run this policy started: continued
    assert (run / "checkpoints" / "last").resolve().name == "policy-000002"
    assert folders.made_by_project(run, "run") and not (run / folders.LOCK).exists()
    resumed, state = HVDPolicy.resume(run)
    resumed.fit(toy_data, run_dir=run, resume=state)  # resuming a finished run: allowed


# ---- 4. one run folder, one writer ----------------------------------------------------------
@pytest.fixture
def live_pid():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield proc.pid
    proc.kill()
    proc.wait()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_resume_of_a_run_another_process_writes_is_refused(finished_run, tmp_path, capsys,
                                                           live_pid):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    (run / folders.LOCK).write_text(f"{live_pid}\n")
    before = _snapshot(run)
    _refused(capsys, ["--out", str(run), "--resume"], f"is being written by process {live_pid}")
    assert _snapshot(run) == before


def test_a_stale_lock_of_a_dead_process_is_taken_over(finished_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    (run / folders.LOCK).write_text(f"{_dead_pid()}\n")
    assert main(["--out", str(run), "--resume"]) == 0
    assert not (run / folders.LOCK).exists()


def test_fresh_start_into_a_locked_empty_out_is_refused(toy_root, tmp_path, capsys, live_pid):
    out = tmp_path / "run"
    out.mkdir()
    (out / folders.LOCK).write_text(f"{live_pid}\n")
    _refused(capsys, ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set",
                      "critic_steps=1", "--set", "policy_steps=1", "--out", str(out)],
             f"is being written by process {live_pid}")
    assert sorted(p.name for p in out.iterdir()) == [folders.LOCK]


def test_python_fit_into_a_locked_run_dir_is_refused(toy_data, tmp_path, live_pid):
    run = tmp_path / "run"
    run.mkdir()
    (run / folders.LOCK).write_text(f"{live_pid}\n")
    with pytest.raises(folders.FolderLockedError, match=f"process {live_pid}"):
        wrap_policy("dp", **FAST).fit(toy_data, run_dir=run)


def test_a_second_writer_is_refused_while_a_run_trains_and_sigterm_saves_it(toy_root,
                                                                           tmp_path, capsys):
    """A real training process holds the run folder: a --resume or a fresh start on it exits 2
    and changes nothing; SIGTERM then stops the run like SIGINT (a checkpoint, a message, exit
    143) and --resume continues it."""
    import signal
    import time

    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=100000",
            "--set", "policy_steps=2", "--set", "save_freq=20", "--out", str(run)]
    proc = subprocess.Popen([sys.executable, "-m", "hvd_adapters.cli", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while not (run / "checkpoints" / "critics-000020").is_dir():
            assert proc.poll() is None and time.time() < deadline, proc.stderr.read()
            time.sleep(0.05)
        assert (run / folders.LOCK).read_text().split()[0] == str(proc.pid)
        _refused(capsys, ["--out", str(run), "--resume"],
                 f"is being written by process {proc.pid}")
        _refused(capsys, args, f"run folder {run} is not empty")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, err[-2000:]
    assert "hvd-wrap: stopped by SIGTERM: interrupted at critics step" in err, err[-2000:]
    assert "Traceback" not in err and not (run / folders.LOCK).exists()
    steps = [(json.loads(line)["phase"], json.loads(line)["step"]) for line in
             (run / "logs" / "metrics.jsonl").read_text().splitlines()]
    assert len(steps) == len(set(steps))  # one writer: each row once
    _, state = HVDPolicy.resume(run)
    assert (state["phase"], state["complete"]) == ("critics", False) and state["step"] >= 20


# ---- 5. every setting checked before a run folder exists -----------------------------------
@pytest.mark.parametrize("setting,message", [
    ("policy_lr=-1", "policy_lr must be a learning rate > 0 (e.g. 1e-4), got -1"),
    ("critic_lr=-1", "critic_lr must be a learning rate > 0"),
    ("critic_lr=.nan", "critic_lr must be a learning rate > 0"),
    ("policy_weight_decay=-1", "policy_weight_decay must be >= 0 (0: no weight decay), got -1"),
    ("log_freq=0", "log_freq must be >= 1"),
    ("policy_warmup_steps=-3", "policy_warmup_steps must be >= 0 (0: no warm-up), got -3"),
    ("critic_steps=0", "critic_steps must be >= 1 for method 'hvd'"),
    ("policy_steps=0", "policy_steps must be >= 1, got 0"),
])
def test_bad_setting_exits_2_with_its_range_and_writes_nothing(toy_root, tmp_path, capsys,
                                                               setting, message):
    out = tmp_path / "run"
    _refused(capsys, ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set",
                      "critic_steps=1", "--set", "policy_steps=1", "--set", setting,
                      "--out", str(out)], message)
    assert not out.exists()


def test_zero_steps_are_refused_only_for_a_phase_that_runs(toy_root, tmp_path):
    out = tmp_path / "run"
    assert main(["critics", "--policy", "dp", "--dataset", str(toy_root), *TINY, "--set",
                 "critic_steps=1", "--set", "policy_steps=0", "--out", str(out)]) == 0


def test_python_api_checks_the_same_settings_and_steps(toy_data):
    from hvd_adapters.config import ConfigError

    for bad in ({"policy_lr": -1}, {"critic_weight_decay": -1e-3}, {"log_freq": 0},
                {"policy_warmup_steps": -3}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            wrap_policy("dp", **{**FAST, **bad})
    with pytest.raises(ConfigError, match="policy_steps must be >= 1, got 0"):
        wrap_policy("dp", **{**FAST, "policy_steps": 0}).fit(toy_data)
    wrap_policy("dp", **{**FAST, "policy_steps": 0}).fit_critics(toy_data)  # phase 2 left out


# ---- 6. a damaged run config.json is named by export and explain ---------------------------
@pytest.mark.parametrize("text", ["{not json", "[1, 2]"])
def test_damaged_run_config_is_named_by_export_and_explain(finished_run, tmp_path, capsys,
                                                           text):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    (run / "config.json").write_text(text)
    config = run / "config.json"
    _refused(capsys, ["export", str(run), "--out", str(tmp_path / "exp"), "--weights"],
             f"{config} is damaged")
    assert not (tmp_path / "exp").exists()
    _refused(capsys, ["explain", str(run), "--episode", "0"], f"{config} is damaged")


# ---- 7. label: bad annotations and a missing dataset ----------------------------------------
@pytest.mark.parametrize("annotations,message", [
    ([{"stage_end_frames": [1], "stage_scores": [1]}], "holds a list; write one mapping"),
    ({"zero": {"stage_end_frames": [1], "stage_scores": [1]}}, "key 'zero' is not an episode"),
    ({"0": 5}, "episode 0 needs 'stage_end_frames' and 'stage_scores' lists in a mapping, got 5"),
    ({"0": {"stage_end_frames": "20", "stage_scores": [1]}},
     "episode 0: stage_end_frames must be a list (e.g. [20, 45]), got '20'"),
])
def test_label_refuses_bad_annotations(toy_root, tmp_path, capsys, annotations, message):
    notes = tmp_path / "notes.json"
    notes.write_text(json.dumps(annotations))
    _refused(capsys, ["label", str(toy_root), "--annotations", str(notes), "--out",
                      str(tmp_path / "out")], message)
    assert not (tmp_path / "out").exists()


def test_label_of_a_missing_dataset_asks_no_hub(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    notes = tmp_path / "notes.json"
    notes.write_text(json.dumps({"0": {"stage_end_frames": [1], "stage_scores": [1]}}))
    _refused(capsys, ["label", str(tmp_path / "nowhere"), "--annotations", str(notes), "--out",
                      str(tmp_path / "out")], "is not a LeRobot v3 folder on this machine")


# ---- 8. a full disk: one error line, the run resumable --------------------------------------
@pytest.mark.parametrize("writer", ["save_file", "write_json"])
def test_full_disk_is_one_error_line_and_the_run_resumes(toy_root, tmp_path, capsys,
                                                         monkeypatch, writer):
    import errno

    from safetensors import SafetensorError

    from hvd_adapters import checkpoint as ckpt

    real = getattr(ckpt, writer)

    def full_disk(*args, **kwargs):
        if any("critics-000002" in str(a) for a in args):  # the disk fills after critics-1
            if writer == "save_file":
                raise SafetensorError('Error while serializing: IoError(Os { code: 28, kind: '
                                      'StorageFull, message: "No space left on device" })')
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(ckpt, writer, full_disk)
    run = tmp_path / "run"
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=3",
            "--set", "policy_steps=1", "--set", "save_freq=1", "--out", str(run)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("hvd-wrap: error: ") == 1, err
    assert "No space left on device" in err and f"hvd-wrap --out {run} --resume" in err
    assert (run / "checkpoints" / "last").resolve().name == "critics-000001"
    assert not list((run / "checkpoints").glob(".*tmp*")) and not (run / folders.LOCK).exists()
    monkeypatch.setattr(ckpt, writer, real)
    assert main(["--out", str(run), "--resume"]) == 0
    assert (run / "checkpoints" / "last").resolve().name == "policy-000001"


# ---- 9. eval: bad counts and unknown tasks, refused before any rollout ----------------------
@pytest.mark.parametrize("flags,message", [
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--workers", "0"], "--workers must be >= 1, got 0"),
    (["--max-steps", "-1"], "--max-steps must be >= 1, got -1"),
    (["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    (["--tasks", "Bogus,CupUpright"], "--tasks: ['Bogus'] are not WB-Sim tasks; known: PenInsert"),
])
def test_eval_refuses_bad_flags_and_writes_no_report(tmp_path, capsys, flags, message):
    report = tmp_path / "report.json"
    _refused(capsys, ["eval", "--policy", "expert", *flags, "--out", str(report)], message)
    assert not report.exists()


def test_evaluate_refuses_the_same_from_python():
    from hvd_adapters.sim.evaluate import ScriptedPolicyFactory, evaluate

    factory = ScriptedPolicyFactory("expert", seed=0)
    with pytest.raises(ValueError, match="episodes_per_task must be >= 1, got 0"):
        evaluate(factory, tasks=["CupUpright"], episodes_per_task=0, num_workers=1)
    with pytest.raises(ValueError, match=r"tasks \['Bogus'\] are not WB-Sim tasks"):
        evaluate(factory, tasks=["Bogus"], episodes_per_task=1, num_workers=1)


# ---- 10. an empty or incomplete dataset, named without the hub ------------------------------
def _empty_dataset(root: Path) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {name: {"dtype": "float32", "shape": (n,), "names": None}
                for name, n in (("observation.state", 3), ("action", 2), ("next.reward", 1))}
    LeRobotDataset.create(repo_id="local/empty", fps=10, features=features, root=root,
                          use_videos=False).finalize()
    return root


def test_empty_dataset_is_named_as_empty(tmp_path, capsys):
    root = _empty_dataset(tmp_path / "empty")
    out = tmp_path / "run"
    _refused(capsys, ["--policy", "dp", "--dataset", str(root), "--set", "critic_steps=1",
                      "--set", "policy_steps=1", "--out", str(out)], "holds no episodes")
    assert not out.exists()
    _refused(capsys, ["stats", str(root)], "holds no episodes")


def test_dataset_missing_its_data_files_is_refused_before_lerobot_reads_it(toy_root, tmp_path,
                                                                         monkeypatch):
    import shutil

    from lerobot.datasets import lerobot_dataset

    from hvd_adapters.data.offline import DatasetError, load_lerobot_dataset

    root = tmp_path / "partial"
    shutil.copytree(toy_root, root)
    shutil.rmtree(root / "data")

    def no_network(*args, **kwargs):
        raise AssertionError("LeRobot was asked to read (and download) the dataset")
    monkeypatch.setattr(lerobot_dataset.LeRobotDataset, "__init__", no_network)
    with pytest.raises(DatasetError, match="data/ missing: not a complete LeRobot v3 dataset"):
        load_lerobot_dataset(root)


# ---- 11. stats: one exit code and prefix; NaN data refused as training refuses it ------------
def test_stats_errors_exit_2_with_one_prefix(toy_root, tmp_path, capsys):
    import pandas as pd

    _refused(capsys, ["stats", str(tmp_path / "nowhere")], "is not a LeRobotDataset v3 folder")
    root = tmp_path / "nan"
    import shutil

    shutil.copytree(toy_root, root)
    path = next((root / "data").rglob("*.parquet"))
    frame = pd.read_parquet(path)
    frame["next.reward"] = [np.array([np.nan], np.float32)] * len(frame)
    frame.to_parquet(path)
    _refused(capsys, ["stats", str(root)], "next.reward holds NaN or inf in",
             "training refuses such data")
    _refused(capsys, ["make-dataset", "wb50-sim", "--out", str(tmp_path / "x"), "--size", "0",
                      "--tasks", "Bogus"])
    assert not (tmp_path / "x").exists()


# ---- 12. --dataset toy trains at the default chunk size -------------------------------------
def test_toy_dataset_name_fits_the_default_chunk_size(tmp_path, monkeypatch):
    from hvd_adapters import cli
    from hvd_adapters.config import HVDConfig
    from hvd_adapters.data.select import training_data

    monkeypatch.setattr(cli, "DATA_HOME", tmp_path)
    root = cli.resolve_dataset("toy")
    data, report = training_data(root, None, HVDConfig().critic_chunk_size, "refuse", None)
    assert report["episodes_skipped"] == 0 and data.is_expert.any()


# ---- 13. smaller things -----------------------------------------------------------------------
def test_recipe_that_is_a_folder_or_gives_a_key_twice_is_named(toy_root, tmp_path, capsys):
    base = ["--policy", "dp", "--dataset", str(toy_root), "--out", str(tmp_path / "run")]
    _refused(capsys, ["--recipe", str(tmp_path), *base], "is a folder, not a recipe file")
    recipe = tmp_path / "twice.yaml"
    recipe.write_text("critic_steps: 5\npolicy_steps: 2\ncritic_steps: 7\n")
    _refused(capsys, ["--recipe", str(recipe), *base],
             "the key 'critic_steps' is given twice (lines 1 and 3)")
    assert not (tmp_path / "run").exists()


def test_policy_command_on_a_folder_without_a_run_names_critics(tmp_path, capsys):
    err = _refused(capsys, ["policy", "--out", str(tmp_path / "nothing")],
                   "continues a run `hvd-wrap critics` wrote")
    assert "--resume" not in err


def test_ctrl_c_during_start_up_is_one_line(toy_root, tmp_path, capsys, monkeypatch):
    from hvd_adapters import training

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(training, "training_data", interrupted)  # the dataset read of a run
    out = tmp_path / "run"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "critic_steps=1",
                 "--set", "policy_steps=1", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("hvd-wrap: interrupted; "), err
    assert not out.exists()


def test_a_dataset_changed_in_place_is_told_apart_from_the_run_s(finished_run, toy_root,
                                                                  tmp_path, capsys):
    import shutil

    import pandas as pd

    root = tmp_path / "changed"
    shutil.copytree(toy_root, root)
    path = next((root / "data").rglob("*.parquet"))
    frame = pd.read_parquet(path)
    frame.at[3, "next.reward"] = np.array([0.5], np.float32)  # same frames, one value changed
    frame.to_parquet(path)
    run = tmp_path / "run"
    shutil.copytree(finished_run, run, symlinks=True)
    settings = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(
        {**settings, "dataset": {**settings["dataset"], "root": str(root)}}))
    _refused(capsys, ["export", str(run), "--out", str(tmp_path / "exp"), "--weights"],
             "frames hold other values")
    _refused(capsys, ["explain", str(run)], "frames hold other values")
    before = _snapshot(run)
    _refused(capsys, ["--out", str(run), "--resume"], f"--resume: {root} is not the dataset")
    assert _snapshot(run) == before
