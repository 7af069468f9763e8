# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""The five WB-Sim tasks (paper App. B.1-B.5): layouts, stages, rubrics, prompts.

Every task places its furniture and objects at reset (all are mocap bodies, so the "object"
perturbation can move whole task regions) and implements its stage logic in ``update`` plus
gripper events. Layouts make the base and the torso matter: every task starts out of reach and
has low or high targets that need bending.
"""

from __future__ import annotations

import math

import numpy as np

from hvd_adapters.sim.env import (
    KObj,
    Support,
    Task,
    WBSimEnv,
    mat_to_quat,
    quat_mul,
    yaw_quat,
)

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


class _Region:
    """Nominal ranges widened (and shifted) by the 'object' perturbation."""

    def __init__(self, env: WBSimEnv, rng: np.random.Generator):
        self.wide = "object" in env.perturbations
        self.rng = rng

    def u(self, lo: float, hi: float, widen: float = 0.0) -> float:
        if self.wide:
            lo, hi = lo - widen, hi + widen
        return float(self.rng.uniform(lo, hi))


# ====================================================================== Pen Insert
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

    def world_xml(self) -> str:
        return "\n".join(
            [
                box_body("table", (0.3, 0.55), self.TABLE_TOP),
                f'<body name="pen" mocap="true"><geom type="capsule" size="{self.PEN_R} {self.PEN_HALF - self.PEN_R}" rgba="0.1 0.2 0.9 1"/>'
                f'<geom type="cylinder" size="{self.PEN_R * 1.05} 0.015" pos="0 0 {self.PEN_HALF - 0.02}" rgba="0.9 0.9 0.9 1"/></body>',
                f'<body name="holder" mocap="true"><geom type="cylinder" size="{self.HOLDER_R} {self.HOLDER_H / 2}" pos="0 0 {self.HOLDER_H / 2}" rgba="0.8 0.2 0.2 1"/>'
                f'<geom type="cylinder" size="{self.HOLDER_R - 0.005} 0.001" pos="0 0 {self.HOLDER_H + 0.001}" rgba="0.05 0.05 0.05 1"/></body>',
                distractors_xml(),
            ]
        )

    def reset(self, env: WBSimEnv, rng: np.random.Generator) -> None:
        r = _Region(env, rng)
        tx, ty = r.u(1.40, 1.50, 0.15), r.u(-0.05, 0.05, 0.15)
        env.place_body("table", [tx, ty, self.TABLE_TOP])
        env.supports.append(
            Support("table", np.array([tx, ty]), np.array([0.3, 0.55]), self.TABLE_TOP)
        )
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

    def on_release(self, env: WBSimEnv, obj: KObj, side: str) -> None:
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

    def _fall(self, env: WBSimEnv, obj: KObj) -> None:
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

    def on_slip(self, env: WBSimEnv, obj: KObj, side: str) -> None:
        self._fall(env, obj)

    def update(self, env: WBSimEnv) -> None:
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

    def partial_score(self, env: WBSimEnv) -> float:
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


# ====================================================================== Cup Upright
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

    def world_xml(self) -> str:
        return "\n".join(
            [
                box_body("table", (0.3, 0.4), self.TABLE_TOP),
                f'<body name="cup" mocap="true"><geom type="cylinder" size="{self.CUP_R} {self.CUP_HALF}" rgba="0.95 0.6 0.1 1"/>'
                f'<geom type="cylinder" size="{self.CUP_R * 0.8} 0.002" pos="0 0 {self.CUP_HALF}" rgba="0.2 0.1 0.0 1"/></body>',
                f'<body name="coaster" mocap="true"><geom type="cylinder" size="{self.COASTER_R} 0.003" pos="0 0 0.003" rgba="0.2 0.6 0.3 1"/></body>',
                distractors_xml(),
            ]
        )

    def reset(self, env: WBSimEnv, rng: np.random.Generator) -> None:
        r = _Region(env, rng)
        tx, ty = r.u(1.35, 1.45, 0.15), r.u(0.45, 0.6, 0.15)
        env.place_body("table", [tx, ty, self.TABLE_TOP])
        env.supports.append(
            Support("table", np.array([tx, ty]), np.array([0.3, 0.4]), self.TABLE_TOP)
        )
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

    def on_release(self, env: WBSimEnv, obj: KObj, side: str) -> None:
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

    def _fall(self, env: WBSimEnv, obj: KObj) -> None:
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

    def on_slip(self, env: WBSimEnv, obj: KObj, side: str) -> None:
        self._fall(env, obj)

    def on_close(self, env: WBSimEnv, side: str) -> None:
        if env.try_grasp(side, [env.objects["cup"]]) is not None:
            self.upright = self.on_coaster = False

    def update(self, env: WBSimEnv) -> None:
        if self.upright and self.on_coaster:
            env.end_stage(1.0)

    def partial_score(self, env: WBSimEnv) -> float:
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


# ====================================================================== Wipe Board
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

    def reset(self, env: WBSimEnv, rng: np.random.Generator) -> None:
        r = _Region(env, rng)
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

    def _release_score(self, env: WBSimEnv, er: KObj) -> float:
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
    def on_release(self, env: WBSimEnv, obj: KObj, side: str) -> None:
        if obj.name != "eraser":
            return
        if env.stage == 0:
            self._release_score(env, obj)
            return
        if env.stage == 1:
            env.end_stage(self._wipe_score())
        if env.stage == 2:
            env.end_stage(self._release_score(env, obj))

    def update(self, env: WBSimEnv) -> None:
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

    def partial_score(self, env: WBSimEnv) -> float:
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


# ====================================================================== Trash Dispose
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
    BIN_R = 0.10
    BIN_H = 0.22
    SEAT_TOP = 0.45
    TOWEL_R = 0.035
    OPEN_ANGLE = 1.7

    def world_xml(self) -> str:
        return "\n".join(
            [
                box_body("table", (0.25, 0.3), self.TABLE_TOP),
                box_body("chair", (0.18, 0.18), self.SEAT_TOP, rgba="0.3 0.35 0.6 1"),
                f'<body name="bin" mocap="true"><geom type="cylinder" size="{self.BIN_R} {self.BIN_H / 2}" pos="0 0 {self.BIN_H / 2}" rgba="0.55 0.6 0.55 1"/>'
                f'<geom type="cylinder" size="{self.BIN_R - 0.01} 0.002" pos="0 0 {self.BIN_H + 0.001}" rgba="0.05 0.05 0.05 1"/></body>',
                f'<body name="lid" mocap="true"><geom type="cylinder" size="{self.BIN_R} 0.0075" rgba="0.3 0.45 0.3 1"/></body>',
                f'<body name="towel" mocap="true"><geom type="sphere" size="{self.TOWEL_R}" rgba="0.95 0.95 0.92 1"/></body>',
                distractors_xml(),
            ]
        )

    def reset(self, env: WBSimEnv, rng: np.random.Generator) -> None:
        r = _Region(env, rng)
        tx, ty = r.u(1.45, 1.55, 0.1), r.u(-0.05, 0.05, 0.1)
        env.place_body("table", [tx, ty, self.TABLE_TOP])
        env.supports.append(
            Support("table", np.array([tx, ty]), np.array([0.25, 0.3]), self.TABLE_TOP)
        )
        self.bin = np.array([tx - 0.07, ty + r.u(-0.05, 0.05, 0.05), self.TABLE_TOP])
        env.place_body("bin", self.bin)
        self.rim = self.TABLE_TOP + self.BIN_H
        self.hinge = np.array([self.bin[0] + self.BIN_R, self.bin[1], self.rim + 0.0075])
        self.base_goal = np.array([tx - 0.25 - 0.34, self.bin[1] + 0.18])
        cx, cy = self.base_goal[0] - 0.22, self.base_goal[1] - 0.56
        env.place_body("chair", [cx, cy, self.SEAT_TOP])
        env.supports.append(
            Support("chair", np.array([cx, cy]), np.array([0.18, 0.18]), self.SEAT_TOP)
        )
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

    def _set_lid(self, env: WBSimEnv) -> None:
        a = self.angle
        centre = self.hinge + self.BIN_R * np.array([-math.cos(a), 0.0, math.sin(a)])
        env.place_body("lid", centre, [math.cos(a / 2), 0.0, math.sin(a / 2), 0.0])

    def lid_centre(self) -> np.ndarray:
        return self.hinge - [self.BIN_R, 0, 0]

    def lid_edge(self) -> np.ndarray:
        a = self.angle
        return self.hinge + 2 * self.BIN_R * np.array([-math.cos(a), 0.0, math.sin(a)])

    # -------------------------------------------------------------- events
    def on_close(self, env: WBSimEnv, side: str) -> None:
        towel = env.objects["towel"]
        if env.stage == 1 and towel.held is None and env.grasp_distance(side, towel) < 0.15:
            self.towel_attempts += 1
        env.try_grasp(side, [towel])

    def on_release(self, env: WBSimEnv, obj: KObj, side: str) -> None:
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

    def update(self, env: WBSimEnv) -> None:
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

    def partial_score(self, env: WBSimEnv) -> float:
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


# ====================================================================== Basket Carry
class BasketCarry(Task):
    """B.4: drive to a storage box on the floor, bend and lift it with both hands, turn and put
    it on a table, then put the two markers lying beside it into it (left marker with the left
    hand, right marker with the right hand).

    Stage 1 (approach): scored at the first gripper closing: 1 centred in front of the basket
    (lateral < 5 cm, distance within 7 cm, yaw < 0.12 rad), 0.5 misaligned but within reach
    (15 cm / 18 cm / 0.35 rad), 0 elsewhere.
    Stage 2 (lift): the basket follows the hands only when both grip its rims (bimanual); it
    slips if the hands drift apart by 4 cm. 1 lifted 10 cm level (tilt < 8 deg) and centred
    (lateral < 6 cm in the robot frame); 0.5 lifted but tilted or off-centre; 0 not lifted.
    Stage 3 (place on table): scored at release: 1 set down gently (< 4 cm drop), fully on the
    table and square to its edge (< 12 deg); 0.5 on the table but dropped or misaligned;
    0 not on the table (falls: episode fails).
    Stage 4 (markers): 1 both markers in the basket; 0.5 one; 0 none.
    Scalars: [basket lifted, basket on table, markers in basket / 2, hands on rims / 2].
    Points: basket centre, table centre, left marker, right marker. Axis: basket's y axis.
    """

    name = "BasketCarry"
    prompt = (
        "move to the storage box, pick up the storage box and place it on the table, then "
        "put the pen on the table into the box"
    )
    n_stages = 4
    stage_names = (
        "approach basket",
        "lift basket",
        "place basket on table",
        "place markers in basket",
    )
    max_steps = 480
    HALF = np.array([0.14, 0.2, 0.13])
    TABLE_TOP = 0.70
    APPROACH = 0.55
    MARKER_HALF = 0.06

    def world_xml(self) -> str:
        hx, hy, hz = self.HALF
        w = 0.008
        col = 'rgba="0.75 0.55 0.3 1"'
        return "\n".join(
            [
                box_body("table", (0.35, 0.3), self.TABLE_TOP),
                f"""<body name="basket" mocap="true">
  <geom type="box" size="{hx} {hy} {w}" pos="0 0 {w}" {col}/>
  <geom type="box" size="{w} {hy} {hz}" pos="{hx - w} 0 {hz}" {col}/>
  <geom type="box" size="{w} {hy} {hz}" pos="{-hx + w} 0 {hz}" {col}/>
  <geom type="box" size="{hx} {w} {hz}" pos="0 {hy - w} {hz}" {col}/>
  <geom type="box" size="{hx} {w} {hz}" pos="0 {-hy + w} {hz}" {col}/>
</body>""",
                *[
                    f'<body name="marker_{s}" mocap="true"><geom type="capsule" size="0.01 {self.MARKER_HALF - 0.01}" rgba="{c}"/></body>'
                    for s, c in (("left", "0.9 0.1 0.1 1"), ("right", "0.1 0.6 0.1 1"))
                ],
                distractors_xml(),
            ]
        )

    def reset(self, env: WBSimEnv, rng: np.random.Generator) -> None:
        r = _Region(env, rng)
        bx, by = r.u(1.2, 1.3, 0.15), r.u(-0.08, 0.08, 0.12)
        yaw = r.u(-0.15, 0.15, 0.15)
        env.add_object("basket", [bx, by, 0.0], yaw_quat(yaw), graspable=False)
        tx, ty = r.u(0.15, 0.25, 0.1), r.u(1.1, 1.2, 0.1)
        env.place_body("table", [tx, ty, self.TABLE_TOP])
        self.table = Support("table", np.array([tx, ty]), np.array([0.35, 0.3]), self.TABLE_TOP)
        env.supports.append(self.table)
        self.place_spot = np.array([tx, ty - 0.05, self.TABLE_TOP])
        for side, sx in (("left", -0.29), ("right", 0.29)):
            env.add_object(
                f"marker_{side}",
                [
                    tx + sx + r.u(-0.02, 0.02, 0.02),
                    ty - 0.08 + r.u(-0.05, 0.05, 0.04),
                    self.TABLE_TOP + 0.01,
                ],
                lying_quat(math.pi / 2 + r.u(-0.3, 0.3, 0.2)),
                firm_tol=0.02,
                loose_tol=0.035,
            )
        self.rims = {}
        self.bimanual = None
        self.lifted = False
        self.on_table = False
        self.in_basket = {"left": False, "right": False}

    # -------------------------------------------------------------- geometry
    def rim_points(self, b: KObj) -> dict[str, np.ndarray]:
        m = b.mat
        hz = 2 * self.HALF[2] - 0.01
        return {
            "left": b.pos + m @ [0, self.HALF[1] - 0.008, hz],
            "right": b.pos + m @ [0, -self.HALF[1] + 0.008, hz],
        }

    def _hand_frame(self, env: WBSimEnv):
        pl, pr = env.site_pos("left"), env.site_pos("right")
        y = pl - pr
        y = y / np.linalg.norm(y)
        z = np.array([0, 0, 1.0]) - y * y[2]
        z = z / np.linalg.norm(z)
        return (
            0.5 * (pl + pr),
            np.column_stack([np.cross(y, z), y, z]),
            float(np.linalg.norm(pl - pr)),
        )

    def _basket_yaw(self, b: KObj) -> float:
        m = b.mat
        return math.atan2(m[1, 0], m[0, 0])

    # -------------------------------------------------------------- events
    def on_close(self, env: WBSimEnv, side: str) -> None:
        b = env.objects["basket"]
        if env.stage == 0:
            env.end_stage(self._approach_score(env))
        if b.held is None and not self.on_table:
            env.grasp_attempts[side] += 1
            if np.linalg.norm(env.site_pos(side) - self.rim_points(b)[side]) < 0.03:
                self.rims[side] = env.site_pos(side)
                if len(self.rims) == 2:
                    o, m, dist = self._hand_frame(env)
                    self.bimanual = (m.T @ (b.pos - o), m.T @ b.mat, dist)
                    b.held = "both"
            return
        if self.on_table:
            markers = [env.objects["marker_left"], env.objects["marker_right"]]
            env.try_grasp(side, [mk for mk in markers if mk.held is None])

    def on_open(self, env: WBSimEnv, side: str) -> None:
        b = env.objects["basket"]
        self.rims.pop(side, None)
        if b.held == "both":
            b.held = None
            self.rims = {}
            self._release_basket(env, b)
            return
        super().on_open(env, side)

    def _release_basket(self, env: WBSimEnv, b: KObj) -> None:
        yaw = self._basket_yaw(b)
        bottom = b.pos[2]
        footprint = [
            b.pos[:2] + rot2(yaw) @ c for c in ([1, 1], [1, -1], [-1, 1], [-1, -1]) * self.HALF[:2]
        ]
        sup = env.support_below(b.pos[:2], bottom)
        b.quat = yaw_quat(yaw)
        if sup is None:
            b.pos = np.array([b.pos[0], b.pos[1], 0.0])
            if env.stage == 2:
                env.end_stage(0.0)
                env.fail("basket dropped on the floor")
            return
        drop = bottom - sup.top
        b.pos = np.array([b.pos[0], b.pos[1], sup.top])
        self.on_table = True
        inside = all(sup.contains(f) for f in footprint)
        rel = (yaw - 0.0) % (math.pi / 2)
        aligned = min(rel, math.pi / 2 - rel) < math.radians(12)
        if env.stage == 2:
            env.end_stage(1.0 if (drop < 0.04 and inside and aligned) else 0.5)

    def on_release(self, env: WBSimEnv, obj: KObj, side: str) -> None:
        b = env.objects["basket"]
        local = b.mat.T @ (obj.pos - b.pos)
        if (
            abs(local[0]) < self.HALF[0] - 0.02
            and abs(local[1]) < self.HALF[1] - 0.02
            and local[2] < 2 * self.HALF[2] + 0.2
        ):
            obj.pos = b.pos + b.mat @ [local[0], local[1], 0.02]
            self.in_basket[obj.name.split("_")[1]] = True
            return
        m = obj.mat[:, 2]
        env.drop_to_support(obj, 0.01)  # onto the table, or lost on the floor
        obj.quat = lying_quat(math.atan2(m[1], m[0]))

    def _approach_score(self, env: WBSimEnv) -> float:
        b = env.objects["basket"]
        yaw = self._basket_yaw(b)
        x, y, ryaw = env.base_pose
        d = rot2(yaw).T @ (np.array([x, y]) - b.pos[:2])
        dx, dy = d[0] + self.APPROACH, d[1]
        dyaw = abs((ryaw - yaw + math.pi) % (2 * math.pi) - math.pi)
        if abs(dy) < 0.05 and abs(dx) < 0.07 and dyaw < 0.12:
            return 1.0
        if abs(dy) < 0.15 and abs(dx) < 0.18 and dyaw < 0.35:
            return 0.5
        return 0.0

    def update(self, env: WBSimEnv) -> None:
        b = env.objects["basket"]
        for side in list(self.rims):
            if b.held != "both" and np.linalg.norm(env.site_pos(side) - self.rims[side]) > 0.04:
                self.rims.pop(side)  # one hand cannot carry the box: the grip is lost
        if b.held == "both":
            o, m, dist = self._hand_frame(env)
            rel_p, rel_m, d0 = self.bimanual
            if abs(dist - d0) > 0.04:
                b.held = None
                self.rims = {}
                self._release_basket(env, b)
                return
            b.pos = o + m @ rel_p
            b.quat = mat_to_quat(m @ rel_m)
            if env.stage == 1 and b.pos[2] > 0.10:
                tilt = math.degrees(math.asin(min(1.0, abs(m[2, 1]))))
                lateral = abs(env.world_to_base(b.pos)[1])
                self.lifted = True
                env.end_stage(1.0 if (tilt < 8 and lateral < 0.06) else 0.5)
        if env.stage == 3 and all(self.in_basket.values()):
            env.end_stage(1.0)

    def partial_score(self, env: WBSimEnv) -> float:
        if env.stage == 0:
            return self._approach_score(env)
        if env.stage == 3:
            return 0.5 if any(self.in_basket.values()) else 0.0
        return 0.0

    def task_points(self, env):
        return [
            env.objects["basket"].pos,
            np.array([*self.table.center, self.TABLE_TOP]),
            env.objects["marker_left"].pos,
            env.objects["marker_right"].pos,
        ]

    def object_axis(self, env):
        return env.objects["basket"].mat[:, 1]

    def task_scalars(self, env):
        return [
            float(self.lifted),
            float(self.on_table),
            sum(self.in_basket.values()) / 2,
            len(self.rims) / 2,
        ]


def rot2(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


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
