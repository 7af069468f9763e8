"""Chunk windows: everything a training step needs about sample h, precomputed once.

Q-chunking (docs/ARCHITECTURE.md "The method, precisely", item 1) needs, for the chunk of k actions
starting at step h: the actions, the discounted chunk return R, the next state s^{h+n}, gamma^n and
whether the chunk ended on a terminal step, with n = k, or less where the episode ends first (see
build_chunk_windows for how terminal and truncated ends differ). A policy sample's weight is read
from the critic chunk that starts where its action window starts (critic_rows_for_policy). The
backbone needs its own observation history and action window. All of these are index arrays and a
few floats per sample, computed here once, so a step only gathers rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hvd_adapters.adapter import AdapterSpec
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import OfflineData


@dataclass
class ChunkWindows:
    """One entry per frame h of the dataset (every frame starts a chunk)."""

    chunk_rows: torch.Tensor  # long [N, k]: rows of the chunk's actions (last one repeated past n)
    chunk_is_pad: torch.Tensor  # bool [N, k]: steps past the chunk's n real actions
    chunk_return: torch.Tensor  # float [N]: R = sum_{j<n} gamma^j r_{h+j}
    discount_to_next: torch.Tensor  # float [N]: gamma^n
    next_row: torch.Tensor  # long [N]: row of s^{h+n} (bootstrap state; unused where terminal)
    terminal: torch.Tensor  # bool [N]: the chunk reached a terminal step: no bootstrap
    has_target: torch.Tensor  # bool [N]: False for a truncated episode's last frame (no s^{h+1})
    mc_return: torch.Tensor  # float [N]: G_h, the discounted rewards from h to the episode's end
    mc_discount: torch.Tensor  # float [N]: gamma^(e-h) on a truncated end (then + V(s_e)), else 0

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


def critic_rows_for_policy(data: OfflineData, action_offset: int) -> torch.Tensor:
    """long [N]: the critic sample whose chunk is the action window policy sample h trains.

    A backbone's window starts at h + action_offset (AdapterSpec; DP: h - 1, the oldest
    observation's step), so its weight is the advantage of the chunk that starts there (method
    item 1: same first frame). At an episode's start the window is padded by repeating the
    first action, and so is the critic chunk of the episode's first frame.
    """
    rows, _ = _clamped_rows(data, torch.tensor([action_offset]))
    return rows[:, 0]


def build_chunk_windows(data: OfflineData, chunk_size: int, gamma: float,
                        reward_scale: float = 1.0) -> ChunkWindows:
    """Fold rewards into chunk returns and find each chunk's bootstrap state (method item 1).

    With e an episode's last frame, the chunk of k actions from h holds n = min(k, limit - h)
    real actions, where limit depends on how the episode ended:
    - terminal (next.done at e): limit = e + 1. A chunk reaching e sums r_h..r_e and does not
      bootstrap.
    - truncated (a time-out, no next.done at e): the data has no state after e, so limit = e: a
      chunk reaching e is cut before it, sums r_h..r_{e-1} and bootstraps from V(s_e) with
      gamma^(e-h). Adding r_e *and* V(s_e) would count r_e twice. The chunk starting at e has
      no TD target (`has_target` False: phase 1 leaves it out).
    Rewards are multiplied by `reward_scale` first (a return scale for the critics).
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    h = torch.arange(data.num_frames)
    end = data.episode_end[data.episode]
    ends_terminal = data.done[end - 1].bool()
    limit = torch.where(ends_terminal, end, end - 1)
    n = torch.clamp(limit - h, min=0, max=chunk_size)
    has_target = n > 0
    steps = torch.arange(chunk_size)
    is_pad = steps.unsqueeze(0) >= n.unsqueeze(1)
    # past the n real actions, repeat the last one (a chunk with no target keeps its own action)
    last_real = h + (n - 1).clamp(min=0)
    rows = torch.minimum(h.unsqueeze(1) + steps.unsqueeze(0), last_real.unsqueeze(1))
    powers = gamma ** steps.double()
    rewards = data.reward.double()[rows] * reward_scale * (~is_pad)
    chunk_return = (rewards * powers).sum(dim=1).float()
    terminal = ends_terminal & (h + n >= end)
    next_row = torch.minimum(h + n, end - 1)
    discount = (gamma ** n.double()).float()
    mc_return, mc_discount = _monte_carlo_returns(data, gamma, reward_scale, ends_terminal)
    return ChunkWindows(rows, is_pad, chunk_return, discount, next_row, terminal, has_target,
                        mc_return, mc_discount)


def _monte_carlo_returns(data: OfflineData, gamma: float, reward_scale: float,
                         ends_terminal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """G_h = sum_{j=h}^{e'} gamma^(j-h) r_j by a backward pass over each episode, with the
    chunks' episode-end rule: e' = e on a terminal end; on a truncated one e' = e - 1 and the
    target adds gamma^(e-h) V(s_e) (mc_discount; 0 on a terminal end)."""
    reward = data.reward.double().numpy() * reward_scale
    out = np.zeros(len(reward))
    terminal_of_episode = ends_terminal[data.episode_start].numpy()
    for s, e, terminal in zip(data.episode_start.tolist(), data.episode_end.tolist(),
                              terminal_of_episode, strict=True):
        running = 0.0
        for j in range((e if terminal else e - 1) - 1, s - 1, -1):
            running = reward[j] + gamma * running
            out[j] = running
    h = torch.arange(data.num_frames)
    steps_to_end = data.episode_end[data.episode] - 1 - h
    mc_discount = torch.where(ends_terminal, torch.zeros(()), gamma ** steps_to_end.double())
    return torch.from_numpy(out).float(), mc_discount.float()


class BatchMaker:
    """Gathers normalised batches for the critics and for a backbone.

    The numeric columns are normalised once and kept on the device. Camera frames stay where
    the data keeps them (the on-disk frame cache, or a CPU tensor): each batch reads its rows as
    uint8 (into pinned memory where the device is CUDA), moves them to the device and scales
    them there, so device memory holds one batch of frames, not the dataset's.
    """

    def __init__(self, data: OfflineData, normalizer: Normalizer, windows: ChunkWindows,
                 spec: AdapterSpec | None = None, device: str | torch.device = "cpu"):
        self.data = data
        self.windows = windows
        self.spec = spec
        self.device = torch.device(device)
        # Normalise once, up front: a step then only gathers.
        self.state = normalizer.normalize("observation.state", data.state).to(self.device)
        self.action = normalizer.normalize("action", data.action).to(self.device)
        self.images = data.images
        self.pin_memory = self.device.type == "cuda"
        self.point_cloud = (data.point_cloud.to(self.device)
                            if data.point_cloud is not None else None)
        self.task_index = data.task_index.to(self.device)
        if spec is not None:
            obs_offsets = torch.arange(1 - spec.n_obs_steps, 1)
            self.obs_rows, _ = _clamped_rows(data, obs_offsets)
            act_offsets = torch.arange(spec.action_offset, spec.action_offset + spec.horizon)
            self.act_rows, self.act_is_pad = _clamped_rows(data, act_offsets)
            self.critic_rows = critic_rows_for_policy(data, spec.action_offset)

    def frames(self, key: str, rows: torch.Tensor) -> torch.Tensor:
        """Camera `key` at frame rows `rows` (any shape S): float [*S, 3, H, W] in [0, 1] on the
        device."""
        store = self.images[key]
        if isinstance(store, torch.Tensor):
            uint8 = store[rows]
            if self.pin_memory:
                uint8 = uint8.pin_memory()
        else:
            uint8 = store.gather(rows, pin_memory=self.pin_memory)
        return uint8.to(self.device, non_blocking=self.pin_memory).float() / 255.0

    def observation(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The critic's view of frames `rows` [B] (single step): state, images, point cloud."""
        obs = {"observation.state": self.state[rows], "task_index": self.task_index[rows]}
        for key in self.images:
            obs[key] = self.frames(key, rows)
        if self.point_cloud is not None:
            obs["observation.point_cloud"] = self.point_cloud[rows]
        return obs

    def chunk_actions(self, idx: torch.Tensor) -> torch.Tensor:
        """The normalised action chunks of samples `idx` [B]: [B, k, D]."""
        return self.action[self.windows.chunk_rows[idx]]

    def critic_batch(self, idx: torch.Tensor, monte_carlo: bool = False) -> dict[str, object]:
        """`monte_carlo`: also the Monte-Carlo return and the episode's last observation (the
        bootstrap state of a truncated end), for HVDConfig.mc_return_mix."""
        w = self.windows
        batch = {
            "obs": self.observation(idx),
            "next_obs": self.observation(w.next_row[idx]),
            "chunk_actions": self.chunk_actions(idx),
            "chunk_return": w.chunk_return[idx].to(self.device),
            "discount": w.discount_to_next[idx].to(self.device),
            "terminal": w.terminal[idx].to(self.device),
        }
        if monte_carlo:
            batch["mc_return"] = w.mc_return[idx].to(self.device)
            batch["mc_discount"] = w.mc_discount[idx].to(self.device)
            last = self.data.episode_end[self.data.episode[idx]] - 1
            batch["episode_end_obs"] = self.observation(last)
        return batch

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
            batch[key] = self.frames(key, rows)
        if self.spec.use_point_cloud and self.point_cloud is not None:
            batch["observation.point_cloud"] = self.point_cloud[rows]
        if with_actions:
            batch["action"] = self.action[self.act_rows[idx]]
            batch["action_is_pad"] = self.act_is_pad[idx].to(self.device)
        return batch

