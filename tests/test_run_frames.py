"""Which frames a run trained on (hvd_adapters.frames.training_frames), one answer for explain and
`export --weights`: a `tasks: [0]` run over a two-task dataset exports weights for exactly the
frames of task 0, keyed by the dataset's own `index` column."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file

from hvd_adapters.cli import main
from hvd_adapters.data.toy import make_toy_dataset

TASKS = ("put the cup upright", "insert the pen into the holder")
FAST = ["--set", "critic_preset=tiny", "--set", "critic_steps=4", "--set", "policy_steps=2",
        "--set", "critic_chunk_size=4", "--set", "log_freq=2", "--set",
        "policy_options={preset: tiny}",
        "--set", "progress=false", "--set", "critic_batch_size=16", "--set",
        "policy_batch_size=8"]


@pytest.fixture(scope="module")
def two_task_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("two_task")
    root = make_toy_dataset(tmp / "toy2", episodes=(4, 2, 4), seed=2, tasks=TASKS)
    run = tmp / "run"
    code = main(["--policy", "dp", "--dataset", str(root), "--out", str(run), *FAST,
                 "--set", "tasks=[0]"])
    assert code == 0
    return root, run


def _dataset_rows(root):
    """(index, task_index, source) per frame, straight from the parquet files, in the order
    (episode_index, frame_index)."""
    hf = LeRobotDataset(repo_id=f"local/{root.name}", root=root).hf_dataset
    col = {k: np.asarray(hf[k]).reshape(-1) for k in ("index", "task_index", "episode_index",
                                                      "frame_index", "source")}
    order = np.lexsort((col["frame_index"], col["episode_index"]))
    return col["index"][order], col["task_index"][order], col["source"][order]


def test_export_weights_of_a_one_task_run_cover_its_frames_only(two_task_run, tmp_path):
    root, run = two_task_run
    index, task_index, source = _dataset_rows(root)
    assert set(task_index.tolist()) == {0, 1}  # the dataset really has two tasks
    assert main(["export", str(run), "--out", str(tmp_path / "export"), "--weights"]) == 0
    weights = load_file(str(tmp_path / "export" / "hvd_weights.safetensors"))
    task0 = task_index == 0
    assert weights["index"].tolist() == index[task0].tolist()
    assert weights["is_expert"].tolist() == (source[task0] == 0).tolist()
    assert torch.isfinite(weights["weight"]).all()
    assert weights["weight"].mean().item() == pytest.approx(1.0, abs=1e-5)


def test_explain_and_export_read_the_same_frames(two_task_run):
    from hvd_adapters.explain import run_frames
    from hvd_adapters.frames import training_frames

    root, run = two_task_run
    policy, data = run_frames(run)
    frames = training_frames(run, policy.config.tasks, policy.config.critic_chunk_size,
                             num_frames=policy.advantages.shape[0])
    assert data.num_frames == frames.data.num_frames == policy.advantages.shape[0]
    assert torch.equal(data.episode, frames.data.episode)
    assert torch.equal(data.is_expert, frames.is_expert)
    assert set(data.task_index.tolist()) == {0}


def test_another_dataset_is_refused_naming_both_counts(two_task_run, toy_root, tmp_path, capsys):
    _, run = two_task_run
    code = main(["export", str(run), "--out", str(tmp_path / "export"), "--weights",
                 "--dataset", str(toy_root)])
    assert code == 2
    err = capsys.readouterr().err
    assert "was trained on" in err and "not its dataset" in err and "tasks [0]" in err
