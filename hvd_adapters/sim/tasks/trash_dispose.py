# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""Trash Dispose (paper App. B.5): the task's layout, stage logic and rubric (see TrashDispose)."""

from __future__ import annotations

import math

import numpy as np

from hvd_adapters.sim.scene import KObj
from hvd_adapters.sim.tasks.base import Region, Task, TaskEnv, box_body, distractors_xml


class TrashDispose(Task):
    """B.5: press the spring lid of a tabletop bin open, turn and bend to grasp a paper towel on
    a chair beside the robot, drop it into the bin, close the lid and press it to lock it.

    Stage 1 (open lid): 1 opened on the first press attempt; 0.5 opened later; 0 not opened.
    Stage 2 (grasp towel): 1 grasped on the first attempt; 0.5 on a later attempt; 0 never.
    Stage 3 (dispose): 1 released over the opening; 0.5 lands on the rim; 0 misses the bin.
    Stage 4 (close and lock): 1 closed and pressed locked; 0.5 closed but not locked; 0 open.
    A press attempt is one descent of a gripper into the zone above the lid; it opens (or locks)
    the lid when the fingertips push 1.2 cm below the lid's top within 6 cm of its centre.
    Scalars: [lid open, lid closed unlatched, towel in bin, lid angle / 1.7].
    Points: towel, lid centre (closed pose), lid free edge, bin centre at the rim.
    """

    name = "TrashDispose"
    prompt = (
        "Open the trash bin, turn around, pick up the trash on the chair and put it into "
        "the bin, then close the bin."
    )
    n_stages = 4
    stage_names = (
        "open trash can lid",
        "grasp paper towel",
        "dispose of paper towel",
        "close and lock trash can lid",
    )
    max_steps = 420
    TABLE_TOP = 0.60
    TABLE_HALF = (0.25, 0.3)
    SEAT_HALF = (0.18, 0.18)
    BIN_R = 0.10
    BIN_H = 0.22
    SEAT_TOP = 0.45
    TOWEL_R = 0.035
    OPEN_ANGLE = 1.7

    def world_xml(self) -> str:
        return "\n".join(
            [
                box_body("table", self.TABLE_HALF, self.TABLE_TOP),
                box_body("chair", self.SEAT_HALF, self.SEAT_TOP, rgba="0.3 0.35 0.6 1"),
                f'<body name="bin" mocap="true"><geom type="cylinder" size="{self.BIN_R} {self.BIN_H / 2}" pos="0 0 {self.BIN_H / 2}" rgba="0.55 0.6 0.55 1"/>'
                f'<geom type="cylinder" size="{self.BIN_R - 0.01} 0.002" pos="0 0 {self.BIN_H + 0.001}" rgba="0.05 0.05 0.05 1"/></body>',
                f'<body name="lid" mocap="true"><geom type="cylinder" size="{self.BIN_R} 0.0075" rgba="0.3 0.45 0.3 1"/></body>',
                f'<body name="towel" mocap="true"><geom type="sphere" size="{self.TOWEL_R}" rgba="0.95 0.95 0.92 1"/></body>',
                distractors_xml(),
            ]
        )

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        r = Region(env, rng)
        tx, ty = r.u(1.45, 1.55, 0.1), r.u(-0.05, 0.05, 0.1)
        env.place_support("table", (tx, ty), self.TABLE_HALF, self.TABLE_TOP)
        self.bin = np.array([tx - 0.07, ty + r.u(-0.05, 0.05, 0.05), self.TABLE_TOP])
        env.place_body("bin", self.bin)
        self.rim = self.TABLE_TOP + self.BIN_H
        self.hinge = np.array([self.bin[0] + self.BIN_R, self.bin[1], self.rim + 0.0075])
        self.base_goal = np.array([tx - 0.25 - 0.34, self.bin[1] + 0.18])
        cx, cy = self.base_goal[0] - 0.22, self.base_goal[1] - 0.56
        env.place_support("chair", (cx, cy), self.SEAT_HALF, self.SEAT_TOP)
        env.add_object(
            "towel",
            [
                cx + r.u(-0.06, 0.06, 0.04),
                cy + r.u(-0.05, 0.05, 0.04),
                self.SEAT_TOP + self.TOWEL_R,
            ],
            firm_tol=0.025,
            loose_tol=0.025,
        )
        self.state = "closed"  # closed (latched) | open | unlatched
        self.angle = 0.0
        self._set_lid(env)
        self.in_zone = False
        self._prev_site = {}
        self.failed_presses = 0
        self.towel_attempts = 0
        self.towel_in_bin = False

    def _set_lid(self, env: TaskEnv) -> None:
        a = self.angle
        centre = self.hinge + self.BIN_R * np.array([-math.cos(a), 0.0, math.sin(a)])
        env.place_body("lid", centre, [math.cos(a / 2), 0.0, math.sin(a / 2), 0.0])

    def lid_centre(self) -> np.ndarray:
        return self.hinge - [self.BIN_R, 0, 0]

    def lid_edge(self) -> np.ndarray:
        a = self.angle
        return self.hinge + 2 * self.BIN_R * np.array([-math.cos(a), 0.0, math.sin(a)])

    # -------------------------------------------------------------- events
    def on_close(self, env: TaskEnv, side: str) -> None:
        towel = env.objects["towel"]
        if env.stage == 1 and towel.held is None and env.grasp_distance(side, towel) < 0.15:
            self.towel_attempts += 1
        env.try_grasp(side, [towel])

    def on_release(self, env: TaskEnv, obj: KObj, side: str) -> None:
        r = float(np.linalg.norm(obj.pos[:2] - self.bin[:2]))
        above = obj.pos[2] > self.rim
        if self.state == "open" and above and r < self.BIN_R - 0.03:
            obj.pos = np.array([self.bin[0], self.bin[1], self.TABLE_TOP + self.TOWEL_R])
            self.towel_in_bin = True
            score = 1.0
        elif above and r < self.BIN_R + 0.03:
            obj.pos = np.array([*obj.pos[:2], self.rim + 0.015 + self.TOWEL_R])
            score = 0.5 if self.state == "open" else 0.0
        else:
            env.drop_to_support(obj, self.TOWEL_R)
            score = 0.0
        if env.stage == 2:
            env.end_stage(score)

    def update(self, env: TaskEnv) -> None:
        towel = env.objects["towel"]
        if env.stage == 1 and towel.held is not None:
            env.end_stage(1.0 if self.towel_attempts <= 1 else 0.5)
        top = self.rim + 0.015
        centre = self.lid_centre()
        pressed = False
        in_zone_now = False
        entered_from_above = False
        for side in ("left", "right"):
            p = env.site_pos(side)
            prev = self._prev_site.get(side, p)
            self._prev_site[side] = p
            dxy = float(np.linalg.norm(p[:2] - centre[:2]))
            if dxy < 0.12 and top - 0.05 < p[2] < top + 0.06:
                in_zone_now = True
                entered_from_above |= prev[2] >= top + 0.06
                if self.state != "open" and dxy < 0.06 and p[2] < top - 0.012:
                    pressed = True
            if self.state == "open" and abs(p[1] - self.hinge[1]) < 0.08:
                if np.linalg.norm(p - self.lid_edge()) < 0.06:
                    d = p - self.hinge
                    a = math.atan2(d[2], -d[0])
                    if a < self.angle:
                        self.angle = max(0.0, a)
                        if self.angle < 0.2:
                            self.angle = 0.0
                            self.state = "unlatched"
                        self._set_lid(env)
        if pressed and self.in_zone != "pressed":
            if self.state == "closed":
                self.state, self.angle = "open", self.OPEN_ANGLE
                self._set_lid(env)
                if env.stage == 0:
                    env.end_stage(1.0 if self.failed_presses == 0 else 0.5)
            elif self.state == "unlatched":
                self.state = "closed"
                if env.stage == 3:
                    env.end_stage(1.0)
            self.in_zone = "pressed"
        elif in_zone_now and not self.in_zone and entered_from_above:
            self.in_zone = True
        elif not in_zone_now and self.in_zone:
            if self.in_zone is True and env.stage == 0:
                self.failed_presses += 1
            self.in_zone = False

    def partial_score(self, env: TaskEnv) -> float:
        if env.stage == 3:
            return 0.5 if self.state == "unlatched" else 0.0
        return 0.0

    def is_success(self, scores) -> bool:
        return scores[0] >= 0.5 and scores[1] >= 0.5 and scores[2] == 1.0 and scores[3] == 1.0

    def task_points(self, env):
        return [
            env.objects["towel"].pos,
            self.lid_centre(),
            self.lid_edge(),
            np.array([self.bin[0], self.bin[1], self.rim]),
        ]

    def task_scalars(self, env):
        return [
            float(self.state == "open"),
            float(self.state == "unlatched"),
            float(self.towel_in_bin),
            self.angle / self.OPEN_ANGLE,
        ]
