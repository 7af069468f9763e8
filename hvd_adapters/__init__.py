"""hvd-adapters: retrain an imitation-learning policy with HVD's hierarchical critics.

    from hvd_adapters import wrap_policy, load_lerobot_dataset

    policy = wrap_policy("dp", hierarchy="r1_21dof", critic="cpu")
    policy.fit(load_lerobot_dataset("path/to/lerobot_v3_root"), run_dir="runs/dp-hvd")

The names below are imported on first use (PEP 562), so `import hvd_adapters` (which every
submodule import runs first) does not pay for torch and LeRobot until one is used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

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
    # plain imports, one per module (no import by a computed name: nothing here imports what a
    # string names)
    if name in ("wrap_policy", "HVDPolicy"):
        from hvd_adapters import wrap as module
    elif name == "ActionHierarchy":
        from hvd_adapters import hierarchy as module
    elif name == "HVDConfig":
        from hvd_adapters import config as module
    elif name == "Trainer":
        from hvd_adapters import engine as module
    elif name == "load_lerobot_dataset":
        from hvd_adapters.data import offline as module
    elif name == "BackboneAdapter":
        from hvd_adapters import adapter as module
    else:
        raise AttributeError(f"module 'hvd_adapters' has no attribute {name!r}")
    value = getattr(module, name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
