"""A LeRobotDataset v3, read once from a local root into memory, as HVD trains on it.

LeRobot's per-item loader decodes and collates every sample on each step (measured 0.22 s of a
0.47 s DP step on this project's machine). HVD reads the numeric columns once into contiguous
tensors and gathers batches by index, so the data share of a training step is a few index
operations.
Camera frames are decoded once into an on-disk uint8 cache (frame_cache.py) and read per batch,
so memory does not grow with the number of frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hvd_adapters.adapter import DatasetFeatures
from hvd_adapters.data.frame_cache import FrameStore, open_frame_cache

SOURCE_NAMES = {0: "expert", 1: "imperfect", 2: "rollout"}
SOURCE_IDS = {name: idx for idx, name in SOURCE_NAMES.items()}

STATE = "observation.state"
ACTION = "action"
REWARD = "next.reward"
DONE = "next.done"
POINT_CLOUD = "observation.point_cloud"
IMAGE_PREFIX = "observation.images."


class DatasetError(ValueError):
    """A dataset that HVD cannot train on, with what to fix."""


@dataclass
class OfflineData:
    """Every frame of a dataset, in memory. N frames, E episodes.

    `episode_start[e]` .. `episode_end[e]` (exclusive) are episode e's frame rows.
    """

    state: torch.Tensor  # float [N, S]
    action: torch.Tensor  # float [N, D]
    reward: torch.Tensor  # float [N]
    done: torch.Tensor  # bool [N]
    episode: torch.Tensor  # long [N] (0 .. E-1, our own numbering)
    source: torch.Tensor  # long [N] (0 expert, 1 imperfect, 2 rollout)
    task_index: torch.Tensor  # long [N]
    tasks: list[str]
    episode_start: torch.Tensor  # long [E]
    episode_end: torch.Tensor  # long [E]
    stage: torch.Tensor | None = None  # long [N] where annotated
    # key -> uint8 [N, 3, H, W]: a FrameStore (the on-disk cache) or a tensor
    images: dict[str, FrameStore | torch.Tensor] = field(default_factory=dict)
    point_cloud: torch.Tensor | None = None  # float [N, P, 6]
    fps: float = 10.0
    root: str = ""
    episode_index: torch.Tensor | None = None  # long [E]: the dataset's own episode indices
    columns: dict[str, torch.Tensor] = field(default_factory=dict)  # per-frame extras asked for
    # what drop_short_episodes skipped, per source name: {"episodes", "frames", "longest"}
    short_skipped: dict[str, dict] = field(default_factory=dict)

    def episode_name(self, episode: int) -> str:
        """How the dataset itself numbers our episode `episode` (for messages)."""
        if self.episode_index is not None:
            return f"episode_index {int(self.episode_index[episode])}"
        return f"episode {episode}"

    @property
    def num_frames(self) -> int:
        return int(self.state.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_start.shape[0])

    @property
    def is_expert(self) -> torch.Tensor:
        return self.source == SOURCE_IDS["expert"]

    def features(self) -> DatasetFeatures:
        return DatasetFeatures(
            action_dim=int(self.action.shape[1]),
            state_dim=int(self.state.shape[1]),
            image_shapes={k: tuple(v.shape[1:]) for k, v in self.images.items()},
            point_cloud_shape=(
                tuple(self.point_cloud.shape[1:]) if self.point_cloud is not None else None
            ),
            tasks=list(self.tasks),
            fps=float(self.fps),
        )

    def composition(self) -> dict[str, dict[str, float]]:
        """Frames and episodes per source, and the share of frames."""
        out = {}
        ep_source = self.source[self.episode_start]
        for idx, name in SOURCE_NAMES.items():
            frames = int((self.source == idx).sum())
            out[name] = {
                "frames": frames,
                "episodes": int((ep_source == idx).sum()),
                "frame_share": frames / max(self.num_frames, 1),
            }
        return out

    def episodes_not_done(self) -> int:
        """How many episodes end without next.done (read as truncated ends, method item 1)."""
        return int((~self.done[self.episode_end - 1].bool()).sum()) if self.num_episodes else 0

    def select_episodes(self, keep: torch.Tensor) -> OfflineData:
        """A copy holding only the episodes where `keep` [E] is True (renumbered)."""
        rows = torch.cat([
            torch.arange(int(s), int(e))
            for s, e, k in zip(self.episode_start, self.episode_end, keep, strict=True) if k
        ]) if bool(keep.any()) else torch.zeros(0, dtype=torch.long)
        lengths = (self.episode_end - self.episode_start)[keep]
        end = torch.cumsum(lengths, 0)
        new_episode = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
        return OfflineData(
            state=self.state[rows], action=self.action[rows], reward=self.reward[rows],
            done=self.done[rows], episode=new_episode, source=self.source[rows],
            task_index=self.task_index[rows], tasks=self.tasks,
            episode_start=end - lengths, episode_end=end,
            stage=self.stage[rows] if self.stage is not None else None,
            images={k: v.select(rows) if isinstance(v, FrameStore) else v[rows]
                    for k, v in self.images.items()},
            point_cloud=self.point_cloud[rows] if self.point_cloud is not None else None,
            fps=self.fps, root=self.root,
            episode_index=self.episode_index[keep] if self.episode_index is not None else None,
            columns={k: v[rows] for k, v in self.columns.items()},
        )


def _column(hf, name: str) -> np.ndarray:
    return np.asarray(hf.with_format("numpy", columns=[name])[:][name])


def load_lerobot_dataset(
    root: str | Path,
    expert_episodes: list[int] | None = None,
    load_images: bool = True,
    columns: tuple[str, ...] = (),
    frame_cache: str | Path | None = None,
) -> OfflineData:
    """Read a LeRobotDataset v3 from a local folder (never the hub).

    Needs `observation.state`, `action` and `next.reward`; `next.done` (default: False, i.e.
    every episode end is a truncation), `source` (or `expert_episodes`, the indices of the
    expert episodes, for the "optimal dataset + mixed dataset" set-up), `stage`, images and
    `observation.point_cloud` are read where present. `columns` names further per-frame scalar
    columns to read into `OfflineData.columns` (e.g. WB-Sim's `error_part`). Camera frames are
    decoded once into the frame cache under `frame_cache` (default: $HVD_FRAME_CACHE, else
    ~/.cache/hvd_adapters/frames; see frame_cache.py) and read from it per batch.
    """
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise DatasetError(
            f"{root} is not a LeRobotDataset v3 folder (meta/info.json is missing); "
            "pass the dataset's root folder, or make one with `hvd-wrap make-dataset`"
        )
    check_local_files(root)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        dataset = LeRobotDataset(repo_id=f"local/{root.name}", root=root)
        feats = dataset.meta.features
        hf = dataset.hf_dataset
    except Exception as err:  # noqa: BLE001 - datasets / pyarrow / json errors, named below
        raise _unreadable_dataset(root, err) from err
    for key in (STATE, ACTION):
        if key not in feats:
            raise DatasetError(f"{root}: the dataset has no {key!r} feature; HVD needs it")
    if REWARD not in feats:
        raise DatasetError(
            f"{root}: the dataset has no {REWARD!r} feature; label its rewards first with "
            "`hvd-wrap label DATASET --annotations FILE`"
        )
    if "source" in feats and expert_episodes is not None:
        raise DatasetError(
            f"{root}: the dataset has a 'source' column, which already says which episodes are "
            "expert (source 0), so --expert-episodes would not be used; drop --expert-episodes "
            "(or the column, to name the expert episodes yourself)")
    raw_episode = _column(hf, "episode_index").reshape(-1)
    order = np.lexsort((_column(hf, "frame_index").reshape(-1), raw_episode))

    def col(name: str, dtype) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(_column(hf, name)[order]).astype(dtype))

    state = col(STATE, np.float32)
    action = col(ACTION, np.float32)
    reward = col(REWARD, np.float32).reshape(-1)
    done = (col(DONE, np.bool_).reshape(-1) if DONE in feats
            else torch.zeros(len(order), dtype=torch.bool))
    raw_episode = raw_episode[order]
    episode_ids, episode = np.unique(raw_episode, return_inverse=True)
    episode = torch.from_numpy(episode.astype(np.int64))
    lengths = torch.bincount(episode)
    episode_end = torch.cumsum(lengths, 0)
    episode_start = episode_end - lengths
    if expert_episodes is not None:
        unknown = sorted(set(int(e) for e in expert_episodes) - set(episode_ids.tolist()))
        if unknown:
            raise DatasetError(
                f"{root}: --expert-episodes names episode(s) {unknown[:20]}, which the dataset "
                f"does not have (it has {len(episode_ids)} episodes, episode_index "
                f"{_ranges(episode_ids.tolist())}); name existing episodes")
    if "source" in feats:
        source = col("source", np.int64).reshape(-1)
    elif expert_episodes is not None:
        is_expert = torch.from_numpy(np.isin(raw_episode, np.asarray(expert_episodes)))
        source = torch.where(is_expert, 0, 1).long()
    else:
        raise DatasetError(
            f"{root}: no 'source' column says which episodes are expert demos; add one "
            "(0 expert, 1 imperfect, 2 rollout) or name the expert episodes by episode_index: "
            "--expert-episodes 0,1,5 on the command line, "
            "load_lerobot_dataset(root, expert_episodes=[0, 1, 5]) in Python"
        )
    stage = col("stage", np.int64).reshape(-1) if "stage" in feats else None
    missing = [name for name in columns if name not in feats]
    if missing:
        raise DatasetError(f"{root}: the dataset has no column {missing}; it has {sorted(feats)}")
    extra = {name: torch.from_numpy(np.ascontiguousarray(_column(hf, name)[order])).reshape(
        len(order), -1).squeeze(1) for name in columns}
    tasks_table = dataset.meta.tasks
    tasks = [""] * len(tasks_table)
    for task, row in tasks_table.iterrows():
        tasks[int(row["task_index"])] = str(task)

    images = {}
    if load_images:
        keys = [key for key, spec in feats.items()
                if key.startswith(IMAGE_PREFIX) and spec["dtype"] in ("image", "video")]
        try:
            images = open_frame_cache(dataset, root, keys, order, frame_cache)
        except ValueError as err:  # a frame that does not match info.json, named there
            raise DatasetError(f"{root}: {err}") from err
    point_cloud = col(POINT_CLOUD, np.float32) if POINT_CLOUD in feats else None

    data = OfflineData(
        state=state, action=action, reward=reward, done=done, episode=episode, source=source,
        task_index=col("task_index", np.int64).reshape(-1), tasks=tasks,
        episode_start=episode_start, episode_end=episode_end, stage=stage, images=images,
        point_cloud=point_cloud, fps=float(dataset.meta.fps), root=str(root),
        episode_index=torch.from_numpy(episode_ids.astype(np.int64)), columns=extra,
    )
    validate(data)
    return data


def check_local_files(root: Path) -> None:
    """Refuse a dataset folder LeRobot would complete from the hub (it downloads what is
    missing, asking the network for `local/<name>`): one without episodes, or without its
    tasks, episodes or data files. An info.json that does not parse is left to LeRobot's read,
    whose error `_unreadable_dataset` names."""
    import json

    try:
        info = json.loads((root / "meta" / "info.json").read_text())
    except (OSError, ValueError):
        return
    if isinstance(info, dict) and info.get("total_episodes") == 0:
        raise DatasetError(f"{root}: the dataset holds no episodes (meta/info.json: "
                           "total_episodes 0); record or convert episodes into it first")
    missing = [name for name, pattern in (("meta/tasks.parquet", "meta/tasks.parquet"),
                                          ("meta/episodes/", "meta/episodes/**/*.parquet"),
                                          ("data/", "data/**/*.parquet"))
               if not any(root.glob(pattern))]
    if missing:
        raise DatasetError(f"{root}: {', '.join(missing)} missing: not a complete LeRobot v3 "
                           "dataset on this machine (hvd-wrap never fetches one from the hub); "
                           "copy the whole dataset folder")


def _ranges(values: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8'."""
    out: list[str] = []
    for v in sorted(values):
        if out and v == int(out[-1].split("-")[-1]) + 1:
            out[-1] = f"{out[-1].split('-')[0]}-{v}"
        else:
            out.append(str(v))
    return ", ".join(out[:20]) + (" ..." if len(out) > 20 else "")


def _unreadable_dataset(root: Path, err: Exception) -> DatasetError:
    """Which file of a dataset LeRobot could not read: the first meta/ JSON or data/ / meta/
    parquet file that does not parse, named with the error; else the error itself."""
    import json

    import pyarrow.parquet as pq

    for path in sorted((root / "meta").glob("*.json")):
        try:
            json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as bad:
            return DatasetError(f"{path} is damaged (not valid JSON: {bad}); restore the "
                                "dataset's meta/ files from a copy")
    for path in sorted([*root.glob("meta/**/*.parquet"), *root.glob("data/**/*.parquet")]):
        try:
            pq.read_table(path)
        except Exception as bad:  # noqa: BLE001 - pyarrow raises ArrowInvalid, OSError, ...
            return DatasetError(
                f"{path} is damaged ({type(bad).__name__}: {str(bad)[:200]}); restore that file "
                "from a copy of the dataset, or regenerate the dataset")
    return DatasetError(f"{root}: LeRobot could not read the dataset ({type(err).__name__}: "
                        f"{str(err)[:300]}); check it with `hvd-wrap stats {root}`")


# the largest sum of |next.reward| over an episode whose chunk returns keep the TD loss finite
# in float32 (a squared return must stay below 3.4e38)
MAX_EPISODE_ABS_RETURN = 1e18


def validate(data: OfflineData) -> None:
    """Refuse data that would silently corrupt training."""
    root = data.root or "the dataset"
    if data.num_frames == 0:
        raise DatasetError(f"{root}: the dataset holds no frames")
    checks = [("observation.state", data.state), ("action", data.action),
              ("next.reward", data.reward)]
    if data.point_cloud is not None:
        checks.append((POINT_CLOUD, data.point_cloud))
    for name, tensor in checks:
        bad = ~torch.isfinite(tensor)
        if bad.any():
            bad_rows = bad.reshape(bad.shape[0], -1).any(dim=1)
            row = int(bad_rows.nonzero()[0])
            episodes = torch.unique(data.episode[bad_rows])
            raise DatasetError(
                f"{root}: {name} holds NaN or inf in {int(bad_rows.sum())} frame(s) of "
                f"{len(episodes)} episode(s), first in {_where(data, row)}"
                f"{_first_bad_dim(tensor[row], bad[row])}; clean those values or drop the "
                "episode(s) from the dataset"
            )
    # a chunk return is at most its episode's sum of |r| (gamma <= 1); the TD loss squares it
    # (Eq. 5), so beyond sqrt(float32's max) it is inf although every reward is finite
    sums = torch.zeros(data.num_episodes, dtype=torch.float64).index_add_(
        0, data.episode, data.reward.double().abs())
    huge = sums > MAX_EPISODE_ABS_RETURN
    if huge.any():
        episode = int(huge.nonzero()[0])
        raise DatasetError(
            f"{root}: next.reward of {int(huge.sum())} episode(s) sums to |R| up to "
            f"{float(sums.max()):.3g} (first {data.episode_name(episode)}): chunk returns that "
            f"large overflow float32 in the TD loss (their squares pass 3.4e38); rescale the "
            "rewards (the paper's scale: 0 / 0.5 / 1 per stage, -0.001 a step) or fix the "
            "outliers")
    known = torch.tensor(sorted(SOURCE_NAMES), dtype=data.source.dtype)
    bad_rows = ~torch.isin(data.source, known)
    if bad_rows.any():
        row = int(bad_rows.nonzero()[0])
        episodes = torch.unique(data.episode[bad_rows])
        raise DatasetError(
            f"{root}: feature 'source' holds {sorted(data.source[bad_rows].unique().tolist())} in "
            f"{int(bad_rows.sum())} frame(s) of {len(episodes)} episode(s), first "
            f"{int(data.source[row])} in {_where(data, row)}; allowed: 0 expert, 1 imperfect, "
            "2 rollout (fix the column, or drop the episode(s))"
        )


def _where(data: OfflineData, row: int) -> str:
    """'episode_index 7 at frame 3' for a frame row."""
    episode = int(data.episode[row])
    return f"{data.episode_name(episode)} at frame {row - int(data.episode_start[episode])}"


def _first_bad_dim(values: torch.Tensor, bad: torch.Tensor) -> str:
    """', dim 5 (inf)' for the first non-finite value of one frame ('' for a scalar column);
    a point cloud's is 'point P, dim C'."""
    if values.dim() == 0:
        return f" ({float(values)})"
    index = [int(i) for i in bad.nonzero()[0]]
    value = float(values[tuple(index)])
    if len(index) == 1:
        return f", dim {index[0]} ({value})"
    return f", point {index[0]}, dim {index[1]} ({value})"


SHORT_EPISODES = ("skip", "refuse")


def drop_short_episodes(data: OfflineData, chunk_size: int, mode: str = "skip"
                        ) -> tuple[OfflineData, dict]:
    """Episodes shorter than one critic chunk (`chunk_size` frames): drop them ("skip") or
    refuse the dataset ("refuse"). Returns the data and a report for the run summary:
    {"short_episodes": mode, "min_length": k, "episodes_skipped": n, "frames_skipped": m,
    "skipped": [dataset episode indices]}."""
    if mode not in SHORT_EPISODES:
        raise DatasetError(f"short-episodes mode {mode!r} is not one of {SHORT_EPISODES}")
    lengths = data.episode_end - data.episode_start
    short = lengths < chunk_size
    names = [data.episode_name(int(e)) for e in short.nonzero().reshape(-1)]
    report = {"short_episodes": mode, "min_length": int(chunk_size),
              "episodes_skipped": 0, "frames_skipped": 0, "skipped": []}
    if not bool(short.any()):
        return data, report
    root = data.root or "the dataset"
    if mode == "refuse":
        raise DatasetError(
            f"{root}: {int(short.sum())} episode(s) are shorter than one chunk "
            f"(critic_chunk_size={chunk_size} frames): {', '.join(names[:10])}"
            f"{' ...' if len(names) > 10 else ''}; "
            "drop them, lower critic_chunk_size, or pass --short-episodes skip"
        )
    if bool(short.all()):
        raise DatasetError(
            f"{root}: every episode is shorter than one chunk (critic_chunk_size={chunk_size} "
            "frames); lower critic_chunk_size"
        )
    report.update(episodes_skipped=int(short.sum()), frames_skipped=int(lengths[short].sum()),
                  skipped=[int(data.episode_index[e]) if data.episode_index is not None
                           else int(e) for e in short.nonzero().reshape(-1)])
    kept = data.select_episodes(~short)
    ep_source = data.source[data.episode_start]
    for idx, name in SOURCE_NAMES.items():
        mask = short & (ep_source == idx)
        if mask.any():
            kept.short_skipped[name] = {"episodes": int(mask.sum()),
                                        "frames": int(lengths[mask].sum()),
                                        "longest": int(lengths[mask].max())}
    validate(kept)
    return kept, report


def no_expert_frames_message(data: OfflineData, chunk_size: int) -> str:
    """Why stats_from='expert' finds no expert frame: every expert episode was skipped as
    shorter than one chunk (drop_short_episodes), or the dataset has none."""
    root = data.root or "the dataset"
    skipped = data.short_skipped.get("expert")
    if skipped:
        longest = skipped["longest"]
        return (f"{root}: stats_from='expert' but no expert frames are left: all "
                f"{skipped['episodes']} expert episode(s) (source 0) are shorter than one chunk "
                f"(critic_chunk_size={chunk_size} frames; the longest has {longest}) and were "
                f"skipped (short_episodes=skip); lower critic_chunk_size to {longest} or less "
                f"(--set critic_chunk_size={longest}), or set stats_from=all to train without "
                "expert statistics (--short-episodes refuse lists the short episodes)")
    return (f"{root}: stats_from='expert' but the dataset has no expert frames (source 0); set "
            "stats_from=all or mark the expert episodes")
