# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""Cup Upright (paper App. B.2): the task's layout, stage logic and rubric (see CupUpright)."""

from __future__ import annotations

import math

import numpy as np

from hvd_adapters.sim.scene import KObj, yaw_quat
from hvd_adapters.sim.tasks.base import (
    Region,
    Task,
    TaskEnv,
    axis_of,
    box_body,
    distractors_xml,
    lying_quat,
)


class CupUpright(Task):
    """B.2: grasp a cup lying on its side on a low table and stand it upright on the coaster.

    Stage 1 rubric: 0 cup never grasped; 0.5 grasped (lifted) but not upright on the coaster;
    1 standing upright on the coaster. Scalars: [cup grasped, cup upright, on coaster, 0].
    Points: cup, coaster, table centre, 0. Axis: the cup's axis (bottom -> opening).
    """

    name = "CupUpright"
    prompt = "pick the cup and put it onto the coaster"
    n_stages = 1
    stage_names = ("grasp and place cup upright",)
    max_steps = 220
    CUP_R = 0.04
    CUP_HALF = 0.05
    COASTER_R = 0.06
    TABLE_TOP = 0.42
    TABLE_HALF = (0.3, 0.4)

    def world_xml(self) -> str:
        return "\n".join(
            [
                box_body("table", self.TABLE_HALF, self.TABLE_TOP),
                f'<body name="cup" mocap="true"><geom type="cylinder" size="{self.CUP_R} {self.CUP_HALF}" rgba="0.95 0.6 0.1 1"/>'
                f'<geom type="cylinder" size="{self.CUP_R * 0.8} 0.002" pos="0 0 {self.CUP_HALF}" rgba="0.2 0.1 0.0 1"/></body>',
                f'<body name="coaster" mocap="true"><geom type="cylinder" size="{self.COASTER_R} 0.003" pos="0 0 0.003" rgba="0.2 0.6 0.3 1"/></body>',
                distractors_xml(),
            ]
        )

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        r = Region(env, rng)
        tx, ty = r.u(1.35, 1.45, 0.15), r.u(0.45, 0.6, 0.15)
        env.place_support("table", (tx, ty), self.TABLE_HALF, self.TABLE_TOP)
        cx, cy = tx - 0.17 + r.u(-0.03, 0.05, 0.03), ty + r.u(0.0, 0.15, 0.05)
        yaw = r.u(-0.9, 0.9, 0.3)
        env.add_object(
            "cup",
            [cx, cy, self.TABLE_TOP + self.CUP_R],
            lying_quat(yaw),
            firm_tol=0.02,
            loose_tol=0.04,
        )
        self.coaster = np.array(
            [tx - 0.17 + r.u(-0.03, 0.05, 0.03), cy - r.u(0.13, 0.2, 0.04), self.TABLE_TOP]
        )
        env.add_object("coaster", self.coaster.copy(), graspable=False)
        self.upright = False
        self.on_coaster = False

    def on_release(self, env: TaskEnv, obj: KObj, side: str) -> None:
        if obj.name != "cup":
            return
        ax = axis_of(obj)
        bottom = obj.pos - ax * self.CUP_HALF
        sup = env.support_below(bottom[:2], bottom[2])
        height = bottom[2] - (sup.top if sup else 0.0)
        if ax[2] > math.cos(math.radians(20)) and -0.02 < height < 0.04 and sup is not None:
            obj.quat = yaw_quat(0.0)
            obj.pos = np.array([bottom[0], bottom[1], sup.top + 0.006 + self.CUP_HALF])
            self.upright = True
            self.on_coaster = bool(
                np.linalg.norm(bottom[:2] - self.coaster[:2]) < self.COASTER_R - 0.01
            )
            return
        self._fall(env, obj)

    def _fall(self, env: TaskEnv, obj: KObj) -> None:
        ax = axis_of(obj)
        yaw = (
            math.atan2(ax[1], ax[0])
            if np.linalg.norm(ax[:2]) > 1e-3
            else float(env.rng.uniform(-3, 3))
        )
        sup = env.drop_to_support(obj, self.CUP_R)
        obj.quat = lying_quat(yaw)
        self.upright = False
        if sup is None:
            env.fail("cup fell to the floor")

    def on_slip(self, env: TaskEnv, obj: KObj, side: str) -> None:
        self._fall(env, obj)

    def on_close(self, env: TaskEnv, side: str) -> None:
        if env.try_grasp(side, [env.objects["cup"]]) is not None:
            self.upright = self.on_coaster = False

    def update(self, env: TaskEnv) -> None:
        if self.upright and self.on_coaster:
            env.end_stage(1.0)

    def partial_score(self, env: TaskEnv) -> float:
        return 0.5 if env.objects["cup"].ever_lifted else 0.0

    def task_points(self, env):
        return [
            env.objects["cup"].pos,
            self.coaster,
            np.array([*env.supports[0].center, self.TABLE_TOP]),
            np.zeros(3),
        ]

    def object_axis(self, env):
        return axis_of(env.objects["cup"])

    def task_scalars(self, env):
        return [
            float(env.objects["cup"].ever_lifted),
            float(self.upright),
            float(self.on_coaster),
            0.0,
        ]
