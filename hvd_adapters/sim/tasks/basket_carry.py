# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""Basket Carry (paper App. B.4): the task's layout, stage logic and rubric (see BasketCarry)."""

from __future__ import annotations

import math

import numpy as np

from hvd_adapters.sim.scene import KObj, mat_to_quat, yaw_quat
from hvd_adapters.sim.tasks.base import Region, Task, TaskEnv, box_body, distractors_xml, lying_quat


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
    TABLE_HALF = (0.35, 0.3)
    APPROACH = 0.55
    MARKER_HALF = 0.06

    def world_xml(self) -> str:
        hx, hy, hz = self.HALF
        w = 0.008
        col = 'rgba="0.75 0.55 0.3 1"'
        return "\n".join(
            [
                box_body("table", self.TABLE_HALF, self.TABLE_TOP),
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

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        r = Region(env, rng)
        bx, by = r.u(1.2, 1.3, 0.15), r.u(-0.08, 0.08, 0.12)
        yaw = r.u(-0.15, 0.15, 0.15)
        env.add_object("basket", [bx, by, 0.0], yaw_quat(yaw), graspable=False)
        tx, ty = r.u(0.15, 0.25, 0.1), r.u(1.1, 1.2, 0.1)
        self.table = env.place_support("table", (tx, ty), self.TABLE_HALF, self.TABLE_TOP)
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

    def _hand_frame(self, env: TaskEnv):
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
    def on_close(self, env: TaskEnv, side: str) -> None:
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

    def on_open(self, env: TaskEnv, side: str) -> None:
        b = env.objects["basket"]
        self.rims.pop(side, None)
        if b.held == "both":
            b.held = None
            self.rims = {}
            self._release_basket(env, b)
            return
        super().on_open(env, side)

    def _release_basket(self, env: TaskEnv, b: KObj) -> None:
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

    def on_release(self, env: TaskEnv, obj: KObj, side: str) -> None:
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

    def _approach_score(self, env: TaskEnv) -> float:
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

    def update(self, env: TaskEnv) -> None:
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

    def partial_score(self, env: TaskEnv) -> float:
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
