"""The five WB-Sim tasks (paper App. B.1-B.5): layouts, stages, rubrics, prompts; one module each.

Every task places its furniture and objects at reset (all are mocap bodies, so the "object"
perturbation can move whole task regions) and implements its stage logic in ``update`` plus
gripper events. Layouts make the base and the torso matter: every task starts out of reach and
has low or high targets that need bending. The shared base class and scene helpers are in
``base.py``.
"""

from __future__ import annotations

from hvd_adapters.sim.tasks.base import Task
from hvd_adapters.sim.tasks.basket_carry import BasketCarry
from hvd_adapters.sim.tasks.cup_upright import CupUpright
from hvd_adapters.sim.tasks.pen_insert import PenInsert
from hvd_adapters.sim.tasks.trash_dispose import TrashDispose
from hvd_adapters.sim.tasks.wipe_board import WipeBoard

TASKS: dict[str, type[Task]] = {
    "PenInsert": PenInsert,
    "CupUpright": CupUpright,
    "WipeBoard": WipeBoard,
    "BasketCarry": BasketCarry,
    "TrashDispose": TrashDispose,
}


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown WB-Sim task {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]()


__all__ = [
    "TASKS",
    "BasketCarry",
    "CupUpright",
    "PenInsert",
    "Task",
    "TrashDispose",
    "WipeBoard",
    "make_task",
]
