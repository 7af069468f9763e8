# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""Wipe Board (paper App. B.3): the task's layout, stage logic and rubric (see WipeBoard)."""

from __future__ import annotations

import math

import numpy as np

from hvd_adapters.sim.scene import KObj, Support, yaw_quat
from hvd_adapters.sim.tasks.base import FURN, Region, Task, TaskEnv, distractors_xml


class WipeBoard(Task):
    """B.3: drive to a whiteboard, grasp the eraser from its tray slot, wipe the markings, put the
    eraser back into its slot.

    Stage 1 (approach and grasp eraser): 1 firm grasp after reaching the board; 0.5 reached the
    board (base within 1 m of it) but no firm grasp; 0 never reached it.
    Stage 2 (wipe): 1 every mark erased with no excess pressure; 0.5 some erased, or the board
    tilted by pressing more than 1.5 cm into it; 0 none erased.
    Stage 3 (return eraser): 1 released into the slot (face down, aligned); 0.5 released near the
    slot (within 12 cm) but not in it; 0 released elsewhere (prematurely).
    Scalars: [fraction of marks left, board tilted, eraser in slot, eraser face on board].
    Points: eraser, slot, centre of the remaining marks, board front centre.
    """

    name = "WipeBoard"
    prompt = "move to the whiteboard and clean the whiteboard"
    n_stages = 3
    stage_names = ("approach whiteboard and grasp eraser", "wipe markings", "return eraser")
    max_steps = 360
    N_MARKS = 6
    TRAY_TOP = 0.80
    ER_HALF = np.array([0.06, 0.025, 0.02])

    def world_xml(self) -> str:
        h = self.ER_HALF
        marks = "\n".join(
            f'<body name="mark_{k}" mocap="true"><geom type="box" size="0.002 0.022 0.014" rgba="0.1 0.1 0.8 1"/></body>'
            for k in range(self.N_MARKS)
        )
        return "\n".join(
            [
                f"""<body name="board" mocap="true">
  <geom type="box" size="0.01 0.45 0.35" pos="0 0 1.15" rgba="0.97 0.97 0.97 1"/>
  <geom type="box" size="0.05 0.45 0.01" pos="-0.06 0 {self.TRAY_TOP - 0.01}" rgba="0.5 0.5 0.55 1"/>
  <geom type="box" size="0.1 0.45 0.4" pos="0.02 0 0.4" rgba="0.4 0.4 0.45 1" {FURN}/>
</body>""",
                '<body name="slot" mocap="true"><geom type="box" size="0.035 0.07 0.001" rgba="0.2 0.2 0.2 1"/></body>',
                f'<body name="eraser" mocap="true"><geom type="box" size="{h[0]} {h[1]} {h[2]}" rgba="0.2 0.2 0.25 1"/>'
                f'<geom type="box" size="{h[0]} {h[1]} 0.004" pos="0 0 {-h[2]}" rgba="0.9 0.9 0.6 1"/></body>',
                marks,
                distractors_xml(),
            ]
        )

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        r = Region(env, rng)
        bx, by = r.u(2.05, 2.15, 0.15), r.u(-0.05, 0.05, 0.1)
        self.board = np.array([bx, by])
        self.front = bx - 0.01
        self.tilted = False
        env.place_body("board", [bx, by, 0.0])
        env.supports.append(
            Support("tray", np.array([bx - 0.06, by]), np.array([0.05, 0.45]), self.TRAY_TOP)
        )
        sy = by + r.u(-0.22, -0.08, 0.05)
        self.slot = np.array([bx - 0.06, sy, self.TRAY_TOP])
        env.place_body("slot", self.slot + [0, 0, 0.001])
        env.add_object(
            "eraser",
            self.slot + [0, 0, self.ER_HALF[2]],
            yaw_quat(math.pi / 2),
            firm_tol=0.02,
            loose_tol=0.035,
        )
        my, mz = by + r.u(-0.05, 0.15, 0.05), r.u(1.0, 1.22, 0.05)
        self.marks = []
        for k in range(self.N_MARKS):
            p = np.array([self.front - 0.002, my + 0.07 * (k % 3), mz + 0.06 * (k // 3)])
            self.marks.append(p)
        self.erased = np.zeros(self.N_MARKS, bool)
        for k, p in enumerate(self.marks):
            env.place_body(f"mark_{k}", p)
        self.reached_board = False
        self.near_slot = False
        self.contact = False

    # -------------------------------------------------------------- helpers
    def _face(self, er: KObj):
        m = er.mat
        return er.pos - m[:, 2] * self.ER_HALF[2], -m[:, 2], m[:, 0], m[:, 1]

    def _in_slot(self, er: KObj) -> bool:
        m = er.mat
        aligned = abs(m[:, 0] @ np.array([0, 1.0, 0])) > math.cos(math.radians(20))
        face_down = -m[2, 2] < -math.cos(math.radians(25))
        d = np.linalg.norm(er.pos[:2] - self.slot[:2])
        h = er.pos[2] - self.ER_HALF[2] - self.TRAY_TOP
        return bool(aligned and face_down and d < 0.03 and h < 0.04)

    def _release_score(self, env: TaskEnv, er: KObj) -> float:
        if self._in_slot(er):
            er.pos = self.slot + [0, 0, self.ER_HALF[2]]
            er.quat = yaw_quat(math.pi / 2)
            return 1.0
        near = np.linalg.norm(er.pos[:2] - self.slot[:2]) < 0.12
        m = er.mat
        yaw = math.atan2(m[1, 0], m[0, 0])
        sup = env.drop_to_support(er, self.ER_HALF[2])
        er.quat = yaw_quat(yaw)
        if sup is None:
            env.fail("eraser fell to the floor")
        return 0.5 if near else 0.0

    def _wipe_score(self) -> float:
        n = int(self.erased.sum())
        if n == self.N_MARKS:
            return 0.5 if self.tilted else 1.0
        return 0.5 if (n > 0 or self.tilted) else 0.0

    # -------------------------------------------------------------- events
    def on_release(self, env: TaskEnv, obj: KObj, side: str) -> None:
        if obj.name != "eraser":
            return
        if env.stage == 0:
            self._release_score(env, obj)
            return
        if env.stage == 1:
            env.end_stage(self._wipe_score())
        if env.stage == 2:
            env.end_stage(self._release_score(env, obj))

    def update(self, env: TaskEnv) -> None:
        er = env.objects["eraser"]
        base = env.base_pose
        if self.front - base[0] < 1.0 and abs(base[1] - self.board[1]) < 0.6:
            self.reached_board = True
        if env.stage == 0 and er.held is not None:
            env.end_stage(1.0 if (not er.insecure and self.reached_board) else 0.5)
        self.contact = False
        if er.held is not None:
            c, n, long, short = self._face(er)
            if n[0] > math.cos(math.radians(25)) and c[0] > self.front - 0.012:
                self.contact = True
                if c[0] > self.front + 0.015 and not self.tilted:
                    self.tilted = True
                    env.place_body(
                        "board",
                        [self.board[0], self.board[1], 0.0],
                        [math.cos(0.03), 0, math.sin(0.03), 0],
                    )
                for k, p in enumerate(self.marks):
                    d = p - c
                    if not self.erased[k] and abs(d @ long) < 0.07 and abs(d @ short) < 0.04:
                        self.erased[k] = True
                        env.place_body(f"mark_{k}", [0, 0, -5.0])
            if (
                np.linalg.norm(er.pos[:2] - self.slot[:2]) < 0.1
                and abs(er.pos[2] - self.TRAY_TOP) < 0.15
            ):
                self.near_slot = True
                if env.stage == 1 and self.erased.any():
                    env.end_stage(self._wipe_score())
        if env.stage == 1 and self.erased.all():
            env.end_stage(self._wipe_score())

    def partial_score(self, env: TaskEnv) -> float:
        if env.stage == 0:
            return 0.5 if self.reached_board else 0.0
        if env.stage == 1:
            return self._wipe_score()
        return 0.5 if self.near_slot else 0.0

    def task_points(self, env):
        left = [p for p, e in zip(self.marks, self.erased, strict=True) if not e]
        centre = np.mean(left, 0) if left else np.mean(self.marks, 0)
        return [
            env.objects["eraser"].pos,
            self.slot,
            centre,
            np.array([self.front, self.board[1], 1.15]),
        ]

    def object_axis(self, env):
        return -env.objects["eraser"].mat[:, 2]

    def task_scalars(self, env):
        return [
            1.0 - float(self.erased.mean()),
            float(self.tilted),
            float(self._in_slot(env.objects["eraser"]) and env.objects["eraser"].held is None),
            float(self.contact),
        ]
