"""Chunk windows: everything a training step needs about sample h, precomputed once.

Q-chunking (DESIGN item 1) needs, for the chunk of k actions starting at step h: the actions,
the discounted chunk return R, the next state s^{h+n}, gamma^n and whether the chunk ended on a
terminal step, with n = k, or less where the episode ends first. The backbone needs its own
observation history and action window. All of these are index arrays and a few floats per
sample, computed here once, so a step only gathers rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hvd_adapters.adapter import AdapterSpec
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import OfflineData


@dataclass
class ChunkWindows:
    """One entry per frame h of the dataset (every frame starts a chunk)."""

    chunk_rows: torch.Tensor  # long [N, k]: rows of the chunk's actions (repeat last past end)
    chunk_is_pad: torch.Tensor  # bool [N, k]
    chunk_return: torch.Tensor  # float [N]: R = sum_{j<n} gamma^j r_{h+j}
    discount_to_next: torch.Tensor  # float [N]: gamma^n
    next_row: torch.Tensor  # long [N]: row of s^{h+n} (the last frame where the episode ends)
    terminal: torch.Tensor  # bool [N]: the chunk reached a terminal step: no bootstrap

    @property
    def chunk_size(self) -> int:
        return int(self.chunk_rows.shape[1])


def _clamped_rows(data: OfflineData, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """rows [N, len(offsets)] of h + offset clamped into h's episode, and the pad mask."""
    h = torch.arange(data.num_frames)
    start = data.episode_start[data.episode]
    end = data.episode_end[data.episode]
    raw = h.unsqueeze(1) + offsets.unsqueeze(0)
    rows = torch.maximum(torch.minimum(raw, (end - 1).unsqueeze(1)), start.unsqueeze(1))
    is_pad = (raw < start.unsqueeze(1)) | (raw >= end.unsqueeze(1))
    return rows, is_pad


def build_chunk_windows(data: OfflineData, chunk_size: int, gamma: float) -> ChunkWindows:
    """Fold rewards into chunk returns and find each chunk's bootstrap state (DESIGN item 1).

    A chunk that runs past the episode end is cut there: n < k. If the episode's last frame is
    terminal (next.done), the target does not bootstrap; otherwise (a truncated episode) it
    bootstraps from V at the last frame, the latest state the data has.
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    rows, is_pad = _clamped_rows(data, torch.arange(chunk_size))
    powers = gamma ** torch.arange(chunk_size, dtype=torch.float64)
    rewards = data.reward.double()[rows] * (~is_pad)
    chunk_return = (rewards * powers).sum(dim=1).float()
    n = (~is_pad).sum(dim=1)
    h = torch.arange(data.num_frames)
    end = data.episode_end[data.episode]
    reaches_end = h + n >= end
    terminal = reaches_end & data.done[end - 1]
    next_row = torch.where(reaches_end, end - 1, h + n)
    discount = (gamma ** n.double()).float()
    return ChunkWindows(rows, is_pad, chunk_return, discount, next_row, terminal)


class BatchMaker:
    """Gathers normalised batches for the critics and for a backbone from in-memory data."""

    def __init__(self, data: OfflineData, normalizer: Normalizer, windows: ChunkWindows,
                 spec: AdapterSpec | None = None, device: str | torch.device = "cpu"):
        self.data = data
        self.windows = windows
        self.spec = spec
        self.device = torch.device(device)
        # Normalise once, up front: a step then only gathers.
        self.state = normalizer.normalize("observation.state", data.state).to(self.device)
        self.action = normalizer.normalize("action", data.action).to(self.device)
        self.images = {k: v.to(self.device) for k, v in data.images.items()}
        self.point_cloud = (data.point_cloud.to(self.device)
                            if data.point_cloud is not None else None)
        self.task_index = data.task_index.to(self.device)
        if spec is not None:
            obs_offsets = torch.arange(1 - spec.n_obs_steps, 1)
            self.obs_rows, _ = _clamped_rows(data, obs_offsets)
            act_offsets = torch.arange(spec.action_offset, spec.action_offset + spec.horizon)
            self.act_rows, self.act_is_pad = _clamped_rows(data, act_offsets)

    def observation(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The critic's view of frames `rows` [B] (single step): state, images, point cloud."""
        obs = {"observation.state": self.state[rows], "task_index": self.task_index[rows]}
        for key, frames in self.images.items():
            obs[key] = frames[rows].float() / 255.0
        if self.point_cloud is not None:
            obs["observation.point_cloud"] = self.point_cloud[rows]
        return obs

    def critic_batch(self, idx: torch.Tensor) -> dict[str, object]:
        w = self.windows
        return {
            "obs": self.observation(idx),
            "next_obs": self.observation(w.next_row[idx]),
            "chunk_actions": self.action[w.chunk_rows[idx]],  # [B, k, D]
            "chunk_return": w.chunk_return[idx].to(self.device),
            "discount": w.discount_to_next[idx].to(self.device),
            "terminal": w.terminal[idx].to(self.device),
        }

    def policy_batch(self, idx: torch.Tensor, with_actions: bool = True) -> dict[str, object]:
        """A batch in the adapter convention (hvd_adapters/adapter.py)."""
        assert self.spec is not None, "BatchMaker was built without an adapter spec"
        rows = self.obs_rows[idx]  # [B, n_obs]
        batch: dict[str, object] = {
            "observation.state": self.state[rows],
            "task_index": self.task_index[idx],
            "task": [self.data.tasks[int(t)] for t in self.data.task_index[idx]],
        }
        for key in self.spec.image_keys:
            batch[key] = self.images[key][rows].float() / 255.0
        if self.spec.use_point_cloud and self.point_cloud is not None:
            batch["observation.point_cloud"] = self.point_cloud[rows]
        if with_actions:
            batch["action"] = self.action[self.act_rows[idx]]
            batch["action_is_pad"] = self.act_is_pad[idx].to(self.device)
        return batch

