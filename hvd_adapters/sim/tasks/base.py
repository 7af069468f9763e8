# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""What every WB-Sim task shares: the Task base class (layout, stage logic, rubric) and the MJCF
and placement helpers the five tasks build their scenes with."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

import numpy as np

from hvd_adapters.sim.scene import KObj, quat_mul, yaw_quat

if TYPE_CHECKING:  # annotations only: env.py imports this package
    from hvd_adapters.sim.env import WBSimEnv


FURN = 'contype="0" conaffinity="1"'
WOOD = "0.55 0.38 0.22 1"


def box_body(name: str, half, top: float, rgba: str = WOOD, legs: bool = True) -> str:
    """A mocap table: body frame at the table's top-centre (z = top)."""
    hx, hy = half
    out = [
        f'<body name="{name}" mocap="true" pos="0 0 {top}">',
        f'  <geom type="box" size="{hx} {hy} 0.02" pos="0 0 -0.02" rgba="{rgba}" {FURN}/>',
    ]
    if legs:
        out.append(
            f'  <geom type="box" size="{hx * 0.9} {hy * 0.9} {top / 2 - 0.02:.3f}" '
            f'pos="0 0 {-top / 2:.3f}" rgba="0.35 0.3 0.28 1" {FURN}/>'
        )
    out.append("</body>")
    return "\n".join(out)


def distractors_xml() -> str:
    shapes = [
        'type="box" size="0.03 0.03 0.04"',
        'type="cylinder" size="0.03 0.04"',
        'type="sphere" size="0.04"',
        'type="box" size="0.05 0.02 0.04"',
    ]
    return "\n".join(
        f'<body name="distractor_{k}" mocap="true" pos="0 0 -5"><geom {sh} rgba="0.5 0.5 0.5 1"/></body>'
        for k, sh in enumerate(shapes)
    )


def lying_quat(axis_yaw: float) -> np.ndarray:
    """Quaternion turning a body whose long axis is local z into a horizontal axis of yaw
    ``axis_yaw`` (local z -> (cos, sin, 0))."""
    pitch = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])  # z -> x
    return quat_mul(yaw_quat(axis_yaw), pitch)


def axis_of(obj: KObj) -> np.ndarray:
    return obj.mat[:, 2]


class Region:
    """Nominal ranges widened (and shifted) by the 'object' perturbation."""

    def __init__(self, env: WBSimEnv, rng: np.random.Generator):
        self.wide = "object" in env.perturbations
        self.rng = rng

    def u(self, lo: float, hi: float, widen: float = 0.0) -> float:
        if self.wide:
            lo, hi = lo - widen, hi + widen
        return float(self.rng.uniform(lo, hi))


class Task(ABC):
    """Base class of a WB-Sim task: layout, stage logic and rubric. Subclasses fill in."""

    name = "Task"
    prompt = ""
    n_stages = 1
    stage_names: tuple[str, ...] = ()
    max_steps = 300

    @abstractmethod
    def world_xml(self) -> str:
        """The task's bodies (MJCF), added to the robot's world."""

    @abstractmethod
    def reset(self, env: WBSimEnv, rng: np.random.Generator) -> None:
        """Place the objects (and apply the object-region perturbation) for a new episode."""

    def on_close(self, env: WBSimEnv, side: str) -> None:
        env.try_grasp(side, [o for o in env.objects.values() if o.graspable])

    def on_open(self, env: WBSimEnv, side: str) -> None:
        for obj in list(env.objects.values()):
            if obj.held == side:
                env.detach(obj)
                self.on_release(env, obj, side)

    def on_release(self, env: WBSimEnv, obj: KObj, side: str) -> None:
        env.drop_to_support(obj)

    def on_slip(self, env: WBSimEnv, obj: KObj, side: str) -> None:
        self.on_release(env, obj, side)

    def update(self, env: WBSimEnv) -> None:
        """Per-step stage logic; call env.end_stage(score) / env.fail(reason)."""
        # Default: nothing to do; tasks without per-step state need not override it.
        return None

    def partial_score(self, env: WBSimEnv) -> float:
        """Score of the current (unfinished) stage when the episode ends during it."""
        return 0.0

    def task_points(self, env: WBSimEnv) -> list[np.ndarray]:
        return []

    def object_axis(self, env: WBSimEnv) -> np.ndarray:
        return np.zeros(3)

    def task_scalars(self, env: WBSimEnv) -> list[float]:
        return []

    def is_success(self, scores: list[float]) -> bool:
        """Task success once every stage has ended: by default every stage scored 1."""
        return all(s == 1.0 for s in scores)
