# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""What every WB-Sim task shares: the Task base class (layout, stage logic, rubric) and the MJCF
and placement helpers the five tasks build their scenes with."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Protocol

import numpy as np

from hvd_adapters.sim.scene import KObj, Support, quat_mul, yaw_quat


class TaskEnv(Protocol):
    """What a task reads and calls of its environment (sim/env.py's WBSimEnv is the one): a
    Protocol here, since env.py builds each episode's task from this package's registry."""

    objects: dict[str, KObj]
    supports: list[Support]
    stage: int
    rng: np.random.Generator
    perturbations: frozenset[str]
    grasp_attempts: dict[str, int]

    def add_object(self, name: str, pos, quat=(1, 0, 0, 0), **kw) -> KObj: ...
    def place_body(self, name: str, pos, quat=(1, 0, 0, 0)) -> None: ...
    def place_support(self, name: str, xy, half, top: float) -> Support: ...
    def support_below(self, xy: np.ndarray, z: float, margin: float = 0.0
                      ) -> Support | None: ...
    def drop_to_support(self, obj: KObj, bottom_offset: float = 0.0,
                        lay_flat: Callable[[KObj], None] | None = None) -> Support | None: ...
    def site_pos(self, side: str) -> np.ndarray: ...
    def base_pose(self) -> np.ndarray: ...
    def world_to_base(self, p_world: np.ndarray) -> np.ndarray: ...
    def grasp_distance(self, side: str, obj: KObj) -> float: ...
    def try_grasp(self, side: str, candidates: list[KObj]) -> KObj | None: ...
    def detach(self, obj: KObj) -> None: ...
    def end_stage(self, score: float) -> None: ...
    def fail(self, reason: str) -> None: ...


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

    def __init__(self, env: TaskEnv, rng: np.random.Generator):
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
    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        """Place the objects (and apply the object-region perturbation) for a new episode."""

    def on_close(self, env: TaskEnv, side: str) -> None:
        env.try_grasp(side, [o for o in env.objects.values() if o.graspable])

    def on_open(self, env: TaskEnv, side: str) -> None:
        for obj in list(env.objects.values()):
            if obj.held == side:
                env.detach(obj)
                self.on_release(env, obj, side)

    def on_release(self, env: TaskEnv, obj: KObj, side: str) -> None:
        env.drop_to_support(obj)

    def on_slip(self, env: TaskEnv, obj: KObj, side: str) -> None:
        self.on_release(env, obj, side)

    def update(self, env: TaskEnv) -> None:
        """Per-step stage logic; call env.end_stage(score) / env.fail(reason)."""
        # Default: nothing to do; tasks without per-step state need not override it.
        return None

    def partial_score(self, env: TaskEnv) -> float:
        """Score of the current (unfinished) stage when the episode ends during it."""
        return 0.0

    def task_points(self, env: TaskEnv) -> list[np.ndarray]:
        return []

    def object_axis(self, env: TaskEnv) -> np.ndarray:
        return np.zeros(3)

    def task_scalars(self, env: TaskEnv) -> list[float]:
        return []

    def is_success(self, scores: list[float]) -> bool:
        """Task success once every stage has ended: by default every stage scored 1."""
        return all(s == 1.0 for s in scores)
