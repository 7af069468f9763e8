"""What checkpoint.py saves and restores, and training.py trains, of a policy: HVDPolicy
(wrap.py) is one. A Protocol in a module below all three, so that checkpoint and training name
the type without importing wrap.py, which builds on both."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, TypeVar

import torch

from hvd_adapters.adapter import BackboneAdapter
from hvd_adapters.config import HVDConfig
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import OfflineData
from hvd_adapters.hierarchy import ActionHierarchy


class PolicyState(Protocol):
    """A backbone adapter with HVD's critics and what training learnt of the data."""

    config: HVDConfig
    adapter_name: str
    adapter: BackboneAdapter | None
    hierarchy: ActionHierarchy | None
    normalizer: Normalizer | None
    q: HierarchicalQNetwork | None
    q_target: HierarchicalQNetwork | None
    v: ValueNetwork | None
    advantages: torch.Tensor | None  # [N, L]: u_i per critic chunk, cached for phase 2
    values: torch.Tensor | None  # [N]: V(s) beside them
    weight_stats: dict
    critic_stats: dict
    generator: torch.Generator
    data_report: dict | None
    run_dirs: set[Path]  # run folders it trains into

    def __init__(self, adapter: BackboneAdapter | str, config: HVDConfig) -> None: ...

    def prepare(self, data: OfflineData) -> None:
        """Build what the dataset decides (adapter, hierarchy, normaliser); write nothing."""


# a function that takes a policy class returns an instance of that class
PolicyT = TypeVar("PolicyT", bound=PolicyState)
