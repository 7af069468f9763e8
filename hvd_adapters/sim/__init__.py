"""WB-Sim: the whole-body MuJoCo benchmark (a Galaxea-R1-shaped robot, the paper's five tasks,
scripted data sources, the ``wb50-sim`` dataset and the evaluation harness). See docs/SIM.md.

Importing this package registers the gymnasium ids ``WBSim/<Task>-v0``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from hvd_adapters.sim.env import STATE_DIM, STATE_LAYOUT, TASK_NAMES, WBSimEnv  # noqa: E402
from hvd_adapters.sim.tasks import TASKS  # noqa: E402

ENV_IDS = {name: f"WBSim/{name}-v0" for name in TASKS}

for _name, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(
            id=_id,
            entry_point="hvd_adapters.sim.env:WBSimEnv",
            kwargs={"task": _name},
            disable_env_checker=True,
        )


def make_dataset(*args, **kwargs):
    """See ``hvd_adapters.sim.dataset.make_dataset`` (imported lazily: it pulls in LeRobot)."""
    from hvd_adapters.sim.dataset import make_dataset as _make

    return _make(*args, **kwargs)


def evaluate(*args, **kwargs):
    """See ``hvd_adapters.sim.evaluate.evaluate``."""
    from hvd_adapters.sim.evaluate import evaluate as _evaluate

    return _evaluate(*args, **kwargs)


__all__ = [
    "ENV_IDS",
    "STATE_DIM",
    "STATE_LAYOUT",
    "TASKS",
    "TASK_NAMES",
    "WBSimEnv",
    "evaluate",
    "make_dataset",
]
