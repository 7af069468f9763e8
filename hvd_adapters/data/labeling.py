"""`hvd-wrap label`: a labelled copy of a LeRobot dataset, rewards from subtask annotations.

Annotations are JSON: {"<episode_index>": {"stage_end_frames": [...], "stage_scores": [...],
"truncated": optional bool}}. `stage_end_frames` are the frames at which each subtask ends,
counted from the episode's first frame (0, its `frame_index`), increasing; `stage_scores` the
rubric score of each stage (0, 0.5 or 1). Every episode must be annotated. The rewards
(data/rewards.py, paper App. B.7) are the stage's score on its end frame and -0.001 on every
other frame. `next.done` is set on every episode's last frame: an episode ends where its task
ends, whether it succeeded, failed or timed out (a fixed-horizon task is over at its time limit),
as LeRobot itself writes it. The exception is an episode whose recording stopped while the task
went on: the user names it truncated (`truncated_episodes`, `--truncated-episodes`, a
`truncated` column of the source dataset true on any of its frames, or `"truncated": true` or
`"terminal": false` in its annotation), and its last frame is written not-done
(docs/ARCHITECTURE.md "The method, precisely", item 1: a truncated end bootstraps from V of its
last state). The copy is written
with LeRobot's own writer into a temporary folder and renamed into place, so a bad annotation
never leaves half a dataset. (docs/BRING_YOUR_OWN_POLICY.md, "Your dataset", for users.)
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from hvd_adapters.data.offline import DONE, REWARD, DatasetError
from hvd_adapters.data.rewards import label_rewards

SKIP = {"timestamp", "frame_index", "episode_index", "index", "task_index", REWARD, DONE,
        "truncated"}


def read_annotations(path: str | Path) -> dict[int, dict]:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"annotations file {path} does not exist")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"annotations file {path} is not valid JSON: {err}") from err
    if not isinstance(raw, dict):
        raise DatasetError(f"annotations file {path} holds a {type(raw).__name__}; write one "
                           'mapping {"<episode_index>": {"stage_end_frames": [...], '
                           '"stage_scores": [...]}, ...}')
    out = {}
    for key, entry in raw.items():
        if not str(key).strip().isdigit():
            raise DatasetError(f"{path}: key {key!r} is not an episode index; the keys are the "
                               "episodes' episode_index values (\"0\", \"1\", ...)")
        if not isinstance(entry, dict) or not {"stage_end_frames", "stage_scores"} <= set(entry):
            raise DatasetError(
                f"{path}: episode {key} needs 'stage_end_frames' and 'stage_scores' lists"
                + ("" if isinstance(entry, dict) else f" in a mapping, got {entry!r}"))
        for name in ("stage_end_frames", "stage_scores"):
            if not isinstance(entry[name], list):
                raise DatasetError(f"{path}: episode {key}: {name} must be a list "
                                   f"(e.g. [20, 45]), got {entry[name]!r}")
        out[int(key)] = entry
    return out


def truncated_episodes_of(source, notes: dict[int, dict], named: list[int] | None
                          ) -> set[int]:
    """The episodes (episode_index) whose recording stopped while the task went on: named by the
    caller, by a `truncated` column of the source dataset (true on any frame), or by their
    annotation's `"truncated": true`."""
    out = set(int(e) for e in (named or ()))
    if "truncated" in source.meta.features:
        hf = source.hf_dataset.with_format("numpy")
        flags = np.asarray(hf["truncated"]).reshape(-1).astype(bool)
        out |= set(np.asarray(hf["episode_index"]).reshape(-1)[flags].tolist())
    # `"terminal": false` says the same as `"truncated": true`
    out |= {e for e, note in notes.items()
            if note.get("truncated") is True or note.get("terminal") is False}
    return out


def label_dataset(root: str | Path, annotations: str | Path, out: str | Path,
                  truncated_episodes: list[int] | None = None) -> Path:
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()
    root, out = Path(root), Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; choose a new folder for the labelled copy")
    notes = read_annotations(annotations)
    if not (root / "meta" / "info.json").is_file():  # else LeRobot asks the hub for it
        raise DatasetError(f"dataset {root} is not a LeRobot v3 folder on this machine (no "
                           f"{root / 'meta' / 'info.json'}); pass the dataset's root folder")
    source = LeRobotDataset(repo_id=f"local/{root.name}", root=root)
    episodes = sorted(set(np.asarray(source.hf_dataset.with_format("numpy")["episode_index"])
                          .reshape(-1).tolist()))
    missing = [e for e in episodes if e not in notes]
    if missing:
        raise DatasetError(f"{annotations}: episodes {missing[:10]} have no annotation")
    truncated = truncated_episodes_of(source, notes, truncated_episodes)
    unknown = sorted(truncated - set(episodes))
    if unknown:
        raise DatasetError(f"truncated episodes {unknown[:10]} are not in {root} (it has "
                           f"episode_index {episodes[0]}..{episodes[-1]})")
    lengths = {e: int(n) for e, n in zip(*np.unique(
        np.asarray(source.hf_dataset.with_format("numpy")["episode_index"]).reshape(-1),
        return_counts=True), strict=True)}
    rewards = {}
    for e in episodes:  # validates every annotation before anything is written
        try:
            rewards[e] = label_rewards(lengths[e], notes[e]["stage_end_frames"],
                                       notes[e]["stage_scores"])
        except (ValueError, TypeError) as err:
            raise DatasetError(f"{annotations}: episode {e} ({lengths[e]} frames, 0.."
                               f"{lengths[e] - 1}): {err}") from err
    features = {k: v for k, v in source.meta.features.items() if k not in SKIP}
    features[REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
    features[DONE] = {"dtype": "bool", "shape": (1,), "names": None}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        staging = tmp / "dataset"
        target = LeRobotDataset.create(repo_id=f"local/{out.name}", fps=source.meta.fps,
                                       features=features, root=staging, use_videos=False)
        current, t = None, 0
        for i in range(len(source)):
            item = source[i]
            ep = int(item["episode_index"])
            if current is not None and ep != current:
                target.save_episode()
            t = 0 if ep != current else t + 1
            current = ep
            frame = {"task": item["task"]}
            for key, spec in features.items():
                if key in (REWARD, DONE):
                    continue
                value = item[key].numpy()
                if spec["dtype"] in ("image", "video"):
                    value = (np.moveaxis(value, 0, -1) * 255).round().astype(np.uint8)
                frame[key] = value.reshape(spec["shape"]).astype(
                    np.float32 if spec["dtype"] == "float32" else value.dtype)
            frame[REWARD] = rewards[ep][t:t + 1]
            frame[DONE] = np.array([ep not in truncated and t == lengths[ep] - 1])
            target.add_frame(frame)
        if current is not None:
            target.save_episode()
        target.finalize()
        staging.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
