"""The critics of a run, built one way for training (fresh), loading (then filled from a
checkpoint's files) and critic-guided inference (the target Q alone)."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Protocol

import torch

from hvd_adapters.adapter import DatasetFeatures
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork, critic_config
from hvd_adapters.hierarchy import ActionHierarchy


class CriticSettings(Protocol):
    """What building the critics reads of a run's settings (HVDConfig is one; config.py sits
    above this package)."""

    critic_preset: str
    critic: dict  # overrides of the preset's fields
    critic_chunk_size: int


@dataclass
class Critics:
    """Q, its target copy (no gradient; the EMA of Q in phase 1) and V (None when not built)."""

    q: HierarchicalQNetwork
    q_target: HierarchicalQNetwork
    v: ValueNetwork | None


def build_critics(config: CriticSettings, features: DatasetFeatures, hierarchy: ActionHierarchy, *,
                  seed: int | None = None, device: str | torch.device | None = None,
                  value: bool = True) -> Critics:
    """Q for `hierarchy` over `features` (config.critic_chunk_size actions per chunk, the critic
    preset and overrides of `config`), its target copy, and V unless `value` is False. `seed`: the
    global torch RNG is seeded with it first (training passes seed + 1); None leaves it as it
    is, the networks' initial draws taken from it in this order: Q, then V. `device`: where they
    are moved (None: the CPU, where they are built)."""
    ccfg = critic_config(config.critic_preset, **config.critic)
    if seed is not None:
        torch.manual_seed(seed)
    q = HierarchicalQNetwork(features, hierarchy, config.critic_chunk_size, ccfg)
    v = ValueNetwork(features, ccfg) if value else None
    if device is not None:
        q = q.to(device)
        v = v.to(device) if v is not None else None
    return Critics(q, copy.deepcopy(q).requires_grad_(False), v)
