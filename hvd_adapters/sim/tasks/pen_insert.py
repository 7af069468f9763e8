# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""Pen Insert (paper App. B.1): the task's layout, stage logic and rubric (see PenInsert)."""

from __future__ import annotations

import math

import numpy as np

from hvd_adapters.sim.scene import KObj
from hvd_adapters.sim.tasks.base import (
    Region,
    Task,
    TaskEnv,
    axis_of,
    box_body,
    distractors_xml,
    lying_quat,
)


class PenInsert(Task):
    """B.1: grasp a marker pen lying on a table and insert it vertically into a holder.

    Stage 1 rubric: 0 pen never grasped; 0.5 grasped (lifted) but not in the holder; 1 inserted.
    Scalars: [pen grasped, pen inserted, 0, 0]. Points: pen, holder top, table centre, 0.
    """

    name = "PenInsert"
    prompt = "pick the pen and put it into the holder"
    n_stages = 1
    stage_names = ("grasp and insert pen into holder",)
    max_steps = 220
    PEN_HALF = 0.07
    PEN_R = 0.01
    HOLDER_R = 0.04
    HOLDER_H = 0.10
    TABLE_TOP = 0.72
    TABLE_HALF = (0.3, 0.55)

    def world_xml(self) -> str:
        return "\n".join(
            [
                box_body("table", self.TABLE_HALF, self.TABLE_TOP),
                f'<body name="pen" mocap="true"><geom type="capsule" size="{self.PEN_R} {self.PEN_HALF - self.PEN_R}" rgba="0.1 0.2 0.9 1"/>'
                f'<geom type="cylinder" size="{self.PEN_R * 1.05} 0.015" pos="0 0 {self.PEN_HALF - 0.02}" rgba="0.9 0.9 0.9 1"/></body>',
                f'<body name="holder" mocap="true"><geom type="cylinder" size="{self.HOLDER_R} {self.HOLDER_H / 2}" pos="0 0 {self.HOLDER_H / 2}" rgba="0.8 0.2 0.2 1"/>'
                f'<geom type="cylinder" size="{self.HOLDER_R - 0.005} 0.001" pos="0 0 {self.HOLDER_H + 0.001}" rgba="0.05 0.05 0.05 1"/></body>',
                distractors_xml(),
            ]
        )

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        r = Region(env, rng)
        tx, ty = r.u(1.40, 1.50, 0.15), r.u(-0.05, 0.05, 0.15)
        env.place_support("table", (tx, ty), self.TABLE_HALF, self.TABLE_TOP)
        px, py = tx - 0.15 + r.u(-0.03, 0.05, 0.03), ty + r.u(-0.30, -0.12, 0.02)
        yaw = math.pi + r.u(-0.5, 0.5, 0.1)
        env.add_object(
            "pen",
            [px, py, self.TABLE_TOP + self.PEN_R],
            lying_quat(yaw),
            grasp_local=[np.zeros(3)],
            firm_tol=0.02,
            loose_tol=0.04,
        )
        hx, hy = tx - 0.15 + r.u(-0.03, 0.05, 0.03), ty + r.u(0.0, 0.15, 0.02)
        self.holder = np.array([hx, hy, self.TABLE_TOP])
        env.add_object("holder", self.holder.copy(), graspable=False)
        self.inserted = False

    def _pen_bottom(self, pen: KObj) -> np.ndarray:
        ax = axis_of(pen)
        if ax[2] > 0:
            ax = -ax
        return pen.pos + ax * self.PEN_HALF

    def on_release(self, env: TaskEnv, obj: KObj, side: str) -> None:
        if obj.name != "pen":
            return
        ax = axis_of(obj)
        vertical = abs(ax[2]) > math.cos(math.radians(25))
        bottom = self._pen_bottom(obj)
        dxy = np.linalg.norm(bottom[:2] - self.holder[:2])
        rim = self.holder[2] + self.HOLDER_H
        if vertical and dxy < self.HOLDER_R - 0.012 and self.holder[2] < bottom[2] < rim + 0.01:
            obj.pos = np.array(
                [self.holder[0], self.holder[1], self.holder[2] + 0.01 + self.PEN_HALF]
            )
            obj.quat = np.array([1.0, 0, 0, 0])
            self.inserted = True
            return
        self._fall(env, obj)

    def _fall(self, env: TaskEnv, obj: KObj) -> None:
        ax = axis_of(obj)
        yaw = (
            math.atan2(ax[1], ax[0])
            if np.linalg.norm(ax[:2]) > 1e-3
            else float(env.rng.uniform(-3, 3))
        )
        sup = env.drop_to_support(obj, self.PEN_R)
        obj.quat = lying_quat(yaw)
        if sup is None:
            env.fail("pen fell to the floor")

    def on_slip(self, env: TaskEnv, obj: KObj, side: str) -> None:
        self._fall(env, obj)

    def update(self, env: TaskEnv) -> None:
        pen = env.objects["pen"]
        if pen.held is not None:
            # the pen hits the holder's rim when lowered beside the opening
            bottom = self._pen_bottom(pen)
            dxy = np.linalg.norm(bottom[:2] - self.holder[:2])
            if (
                bottom[2] < self.holder[2] + self.HOLDER_H
                and self.HOLDER_R - 0.012 <= dxy < self.HOLDER_R + 0.02
            ):
                env.detach(pen)
                self._fall(env, pen)
        if self.inserted:
            env.end_stage(1.0)

    def partial_score(self, env: TaskEnv) -> float:
        return 0.5 if env.objects["pen"].ever_lifted else 0.0

    def task_points(self, env):
        return [
            env.objects["pen"].pos,
            self.holder + [0, 0, self.HOLDER_H],
            np.array([*env.supports[0].center, self.TABLE_TOP]),
            np.zeros(3),
        ]

    def object_axis(self, env):
        return axis_of(env.objects["pen"])

    def task_scalars(self, env):
        return [float(env.objects["pen"].ever_lifted), float(self.inserted), 0.0, 0.0]
