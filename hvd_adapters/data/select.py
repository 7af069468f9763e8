"""Choosing the part of a dataset a run trains on: its tasks (single- vs multi-task, Table 3)."""

from __future__ import annotations

import torch

from hvd_adapters.data.offline import (
    DatasetError,
    OfflineData,
    drop_short_episodes,
    load_lerobot_dataset,
)


def task_indices(data: OfflineData, tasks: list) -> list[int]:
    """Task indices for `tasks` given as prompts (exact) or integer indices."""
    out = []
    for task in tasks:
        if isinstance(task, int) and not isinstance(task, bool):
            if not 0 <= task < len(data.tasks):
                raise DatasetError(
                    f"task index {task} is out of range: the dataset has {len(data.tasks)} tasks "
                    f"(0..{len(data.tasks) - 1}): {data.tasks}"
                )
            out.append(task)
        elif isinstance(task, str) and task in data.tasks:
            out.append(data.tasks.index(task))
        else:
            raise DatasetError(
                f"task {task!r} is not in the dataset; its tasks are (index: prompt) "
                + "; ".join(f"{i}: {t!r}" for i, t in enumerate(data.tasks))
            )
    return out


def select_tasks(data: OfflineData, tasks: list | None) -> OfflineData:
    """The episodes of the named tasks (all of them when `tasks` is None)."""
    if tasks is None:
        return data
    keep_tasks = torch.tensor(task_indices(data, tasks))
    keep = torch.isin(data.task_index[data.episode_start], keep_tasks)
    return data.select_episodes(keep)


def training_data(root, tasks: list | None, chunk_size: int, short_episodes: str = "skip",
                  expert_episodes: list[int] | None = None,
                  columns: tuple[str, ...] = (), load_images: bool = True
                  ) -> tuple[OfflineData, dict]:
    """The frames a run trains on, the same way every time it is asked (training, and through
    hvd_adapters.frames explain, credit, export): load, keep the run's tasks, drop (or refuse)
    episodes shorter than one chunk. `columns`: extra per-frame columns to carry along
    (OfflineData.columns); `load_images`: False for the numbers alone."""
    data = load_lerobot_dataset(root, expert_episodes=expert_episodes, columns=columns,
                                load_images=load_images)
    data = select_tasks(data, tasks)
    return drop_short_episodes(data, chunk_size, short_episodes)


def frames_fingerprint(data: OfflineData) -> str:
    """sha256 of what a run learns from (states, actions, rewards, ends, sources, episode
    bounds and indices): a run's data_report keeps it, so a dataset changed in place (same
    frame count, other values) is told apart from the one the run trained on."""
    import hashlib

    digest = hashlib.sha256()
    for tensor in (data.state, data.action, data.reward, data.done, data.source,
                   data.episode_start, data.episode_end, data.episode_index):
        digest.update(tensor.contiguous().numpy().tobytes())
    return digest.hexdigest()


def top_return_frames(data: OfflineData, fraction: float) -> torch.Tensor:
    """bool [N]: the frames of each task's best `fraction` of episodes by return (%BC, Chen et
    al. 2021), at least one episode per task. Per task, because returns of different tasks do
    not compare; episodes tied with the last one kept are kept too."""
    episode_return = torch.zeros(data.num_episodes, dtype=torch.float64)
    episode_return.index_add_(0, data.episode, data.reward.double())
    episode_task = data.task_index[data.episode_start]
    keep = torch.zeros(data.num_episodes, dtype=torch.bool)
    for task in episode_task.unique():
        members = (episode_task == task).nonzero().squeeze(1)
        count = max(1, round(fraction * len(members)))
        threshold = episode_return[members].sort(descending=True).values[count - 1]
        keep[members] = episode_return[members] >= threshold
    return keep[data.episode]
