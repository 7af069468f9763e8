"""hvd-adapters: retrain an imitation-learning policy with HVD's hierarchical critics.

    from hvd_adapters import wrap_policy, load_lerobot_dataset

    policy = wrap_policy("dp", hierarchy="r1_21dof", critic="cpu")
    policy.fit(load_lerobot_dataset("path/to/lerobot_v3_root"), run_dir="runs/dp-hvd")

The names below are imported on first use (PEP 562), so `import hvd_adapters` (and `hvd-wrap
--help`) does not pay for torch and LeRobot until one is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_EXPORTS = {
    "wrap_policy": "hvd_adapters.wrap",
    "HVDPolicy": "hvd_adapters.wrap",
    "ActionHierarchy": "hvd_adapters.hierarchy",
    "HVDConfig": "hvd_adapters.config",
    "Trainer": "hvd_adapters.engine",
    "load_lerobot_dataset": "hvd_adapters.data.offline",
    "BackboneAdapter": "hvd_adapters.adapter",
}
__all__ = ["ActionHierarchy", "BackboneAdapter", "HVDConfig", "HVDPolicy", "Trainer",
           "load_lerobot_dataset", "wrap_policy"]

if TYPE_CHECKING:
    from hvd_adapters.adapter import BackboneAdapter
    from hvd_adapters.config import HVDConfig
    from hvd_adapters.data.offline import load_lerobot_dataset
    from hvd_adapters.engine import Trainer
    from hvd_adapters.hierarchy import ActionHierarchy
    from hvd_adapters.wrap import HVDPolicy, wrap_policy


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'hvd_adapters' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
