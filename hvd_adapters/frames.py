"""Which frames, with which expert flags, a run trained on: one answer for explain, credit,
the weighting sweep and `export --weights`.

A run's cached advantages (algorithm/advantages.safetensors) have one row per frame it trained
on. Those frames are the dataset re-read the way training read it (`data.select.training_data`):
the run's tasks, its expert episodes (`--expert-episodes`, for a dataset without a `source`
column), its short-episode rule, its chunk size. Each frame also carries the dataset's global
`index` column, the key LeRobot's batches carry, so weights exported per row land on the frames
they were computed for even when the run trained on part of a dataset (`tasks: [0]`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from hvd_adapters.checkpoint import CheckpointError, RunFolder
from hvd_adapters.config import saved_tree
from hvd_adapters.data.offline import DatasetError, OfflineData
from hvd_adapters.data.select import frames_fingerprint, training_data

INDEX = "index"  # LeRobot's global frame index column


@dataclass
class TrainingFrames:
    """The frames a run trained on, in the rows of its cached advantages."""

    data: OfflineData  # with `columns["index"]` and any further columns asked for
    settings: dict  # the run settings they were selected by (dataset, tasks, ...)

    @property
    def index(self) -> torch.Tensor:
        """long [N]: each frame's global `index` in the dataset."""
        return self.data.columns[INDEX].long()

    @property
    def is_expert(self) -> torch.Tensor:
        """bool [N]: the frames of D^E, as training marked them."""
        return self.data.is_expert


def run_dataset(checkpoint: Path) -> dict:
    """The dataset block hvd-wrap saved for the run of `checkpoint` (a run folder or one of its
    checkpoints; config.json's "dataset", config.saved_tree: root, expert_episodes,
    short_episodes), {} for a checkpoint outside a run folder (a save_pretrained folder) or a
    run folder without one."""
    checkpoint = Path(checkpoint)
    for folder in (checkpoint, checkpoint.parent.parent):
        run = RunFolder(folder)
        path = run.config_json
        if path.is_file() and run.checkpoints.is_dir():
            try:
                settings = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                settings = err
            if not isinstance(settings, dict):
                why = (f"{type(settings).__name__}: {settings}" if isinstance(settings, Exception)
                       else f"it holds a {type(settings).__name__}, not the settings mapping")
                raise CheckpointError(
                    f"{path} is damaged ({why}); it holds the run's settings (policy, dataset "
                    "and every setting, also in checkpoints/<step>/algorithm/hvd.json "
                    "under 'config'): restore it from a copy")
            return saved_tree(settings)["dataset"]
    return {}


def training_frames(checkpoint: str | Path, tasks: list | None, chunk_size: int,
                    num_frames: int | None = None, dataset_root: str | Path | None = None,
                    expert_episodes: list[int] | None = None, short_episodes: str | None = None,
                    columns: tuple[str, ...] = (), load_images: bool = False,
                    fingerprint: str | None = None) -> TrainingFrames:
    """The frames the run of `checkpoint` trained on. `tasks`, `chunk_size`: the run's
    (HVDConfig). The dataset, expert episodes and short-episode rule default to what the run
    folder's config.json saved; pass them for a folder without one. `num_frames`: the rows
    of the run's cached advantages; a dataset giving another count is refused, naming both.
    `fingerprint`: the run's data_report one (data.select.frames_fingerprint); a dataset whose
    frames differ from it is refused too."""
    settings = run_dataset(Path(checkpoint))
    root = dataset_root if dataset_root is not None else settings.get("root")
    if root is None:
        raise DatasetError(f"which dataset was {checkpoint} trained on? Its run folder has no "
                           "config.json naming it (or it trained on data in memory): pass the "
                           "dataset root (--dataset ROOT)")
    experts = expert_episodes if expert_episodes is not None else settings.get(
        "expert_episodes")
    short = short_episodes or settings.get("short_episodes") or "skip"
    data, _ = training_data(root, tasks, chunk_size, short, experts,
                            tuple(dict.fromkeys((INDEX, *columns))), load_images=load_images)
    if num_frames is not None and data.num_frames != num_frames:
        raise DatasetError(
            f"{checkpoint} was trained on {num_frames} frames but {root} gives {data.num_frames} "
            f"(tasks {tasks if tasks is not None else 'all'}, chunk_size {chunk_size}, short "
            f"episodes {short}, expert episodes {experts or 'from the source column'}): not its "
            "dataset, or the dataset was changed since")
    if fingerprint is not None and frames_fingerprint(data) != fingerprint:
        raise DatasetError(
            f"{root} is not the dataset {checkpoint} was trained on: its {data.num_frames} "
            "frames hold other values (states, actions, rewards, ends or sources) than when "
            "the run trained; pass the run's own dataset (or retrain on this one)")
    return TrainingFrames(data, {"dataset": str(root), "tasks": tasks, "chunk_size": chunk_size,
                                 "short_episodes": short, "expert_episodes": experts})
