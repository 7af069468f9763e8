"""Scripted data sources: the whole-body expert, imperfect teleoperation, and the stand-in for
policy rollouts.

All three share one script per task (``SCRIPTS``), written as generators over the
``WholeBodyController`` primitives. The script asks a ``Mods`` object for every goal it is about
to pursue; the expert's ``Mods`` returns the goal unchanged, imperfect teleoperation returns a
wrong goal first (base overshoot / stop short, wrong torso bend, off-target grasp, hesitation) and
then either the corrected goal (a correction) or nothing more (a failure). While a mistaken goal
is being pursued ``error_part`` names the body part at fault (0 base, 1 torso, 2 arms, -1 none).

The scripted sources are *privileged*: they read the simulator state (``bind(env)``) instead of
the observation. ``select_action(obs)`` is still the interface, so they plug into the same
rollout hook as a trained policy.
"""

from __future__ import annotations

import math
from collections.abc import Generator

import numpy as np

from hvd_adapters.sim import robot as R
from hvd_adapters.sim.control import WholeBodyController, down_grasp
from hvd_adapters.sim.env import WBSimEnv, quat_to_mat

PART_NONE, PART_BASE, PART_TORSO, PART_ARMS = -1, 0, 1, 2
PART_NAMES = {PART_NONE: "none", PART_BASE: "base", PART_TORSO: "torso", PART_ARMS: "arms"}
MISTAKES = ("base_overshoot", "base_short", "torso_wrong", "grasp_miss", "grasp_slip", "hesitation")


class Mods:
    """Expert behaviour: every goal is pursued as given."""

    error_part = PART_NONE

    def base_goals(self, goal: np.ndarray, approach: np.ndarray) -> list[np.ndarray]:
        return [goal]

    def torso_goals(self, q: np.ndarray) -> list[np.ndarray]:
        return [q]

    def grasp_goals(self, p: np.ndarray, firm_tol: float) -> list[np.ndarray]:
        return [p]

    def hesitation(self) -> int:
        return 0


class TeleopMods(Mods):
    """Imperfect teleoperation: one part-specific mistake per episode (sometimes two), each
    followed by a correction with probability ``p_correct`` or left uncorrected (a failure)."""

    def __init__(self, rng: np.random.Generator, p_correct: float = 0.6):
        self.rng = rng
        k = 1 if rng.random() < 0.7 else 2
        self.mistakes = set(rng.choice(MISTAKES, size=k, replace=False).tolist())
        self.correct = {m: bool(rng.random() < p_correct) for m in self.mistakes}
        self.done: set[str] = set()
        self.error_part = PART_NONE
        self.log: list[tuple[str, bool]] = []

    def _take(self, name: str) -> bool:
        if name in self.mistakes and name not in self.done and self.rng.random() < 0.7:
            self.done.add(name)
            self.log.append((name, self.correct[name]))
            return True
        return False

    def base_goals(self, goal, approach):
        for name, sign in (("base_overshoot", 1.0), ("base_short", -1.0)):
            if self._take(name):
                big = 0.25 if not self.correct[name] else 0.12  # left uncorrected: a big miss
                off = sign * self.rng.uniform(big, big + 0.18) * approach
                lateral = np.array([-approach[1], approach[0]]) * self.rng.uniform(-0.08, 0.08)
                wrong = goal.copy()
                wrong[:2] += off + lateral
                wrong[2] += self.rng.uniform(-0.15, 0.15)
                return [wrong, goal] if self.correct[name] else [wrong]
        return [goal]

    def torso_goals(self, q):
        if self._take("torso_wrong"):
            wrong = q + self.rng.uniform(-1, 1, 4) * np.array([0.35, 0.35, 0.45, 0.5])
            wrong = np.clip(wrong, R.TORSO_RANGE[:, 0], R.TORSO_RANGE[:, 1])
            return [wrong, q] if self.correct["torso_wrong"] else [wrong]
        return [q]

    def grasp_goals(self, p, firm_tol):
        if self._take("grasp_miss"):
            d = self.rng.normal(size=3) * np.array([1, 1, 0.3])
            d = d / np.linalg.norm(d) * self.rng.uniform(0.05, 0.09)
            return [p + d, p] if self.correct["grasp_miss"] else [p + d]
        if self._take("grasp_slip"):
            d = self.rng.normal(size=3) * np.array([1, 1, 0.2])
            d = d / np.linalg.norm(d) * (firm_tol + 0.008)
            return [p + d]
        return [p]

    def hesitation(self) -> int:
        if "hesitation" in self.mistakes and self.rng.random() < 0.35:
            return int(self.rng.integers(4, 15))
        return 0


class Script:
    """Runs a task script on a bound env; one action per call."""

    def __init__(self, env: WBSimEnv, mods: Mods):
        self.env = env
        self.mods = mods
        self.c = WholeBodyController(env)
        self.gen = SCRIPTS[env.task.name](self, env)
        self.finished = False

    def next(self) -> np.ndarray:
        if not self.finished:
            try:
                return next(self.gen)
            except StopIteration:
                self.finished = True
        return self.c.action()

    # ---------------------------------------------------------------- shared sub-behaviours
    def pause(self) -> Generator[np.ndarray, None, None]:
        n = self.mods.hesitation()
        if n:
            self.mods.error_part = PART_ARMS if self.env.rng.random() < 0.5 else PART_BASE
            yield from self.c.wait(n)
            self.mods.error_part = PART_NONE

    def drive(self, goal, torso=None, arms_home=True, max_steps=120):
        """Drive the base to ``goal`` (world x, y, yaw), bending the torso on the way."""
        x, y, _ = self.env.base_pose
        approach = np.array([goal[0] - x, goal[1] - y])
        approach = approach / max(np.linalg.norm(approach), 1e-6)
        goals = self.mods.base_goals(np.asarray(goal, float), approach)
        joints = {s: R.ARM_HOME[s] for s in R.SIDES} if arms_home else None
        for k, g in enumerate(goals):
            wrong = k < len(goals) - 1 or not np.allclose(g, goal)
            self.mods.error_part = PART_BASE if wrong else PART_NONE
            yield from self.c.move(base=g, torso=torso, joints=joints, max_steps=max_steps)
            if wrong:
                yield from self.c.wait(3)
        self.mods.error_part = PART_NONE
        yield from self.pause()

    def bend(self, q, max_steps=40):
        goals = self.mods.torso_goals(np.asarray(q, float))
        for g in goals:
            wrong = not np.allclose(g, q)
            self.mods.error_part = PART_TORSO if wrong else PART_NONE
            yield from self.c.move(torso=g, max_steps=max_steps)
        self.mods.error_part = PART_NONE

    def closing_axis(self, side: str, closing) -> np.ndarray:
        """The finger-closing direction (either sign works for a parallel gripper) nearer the
        gripper's current one, so the wrist does not spin half a turn."""
        closing = np.asarray(closing, float)
        return closing if closing @ self.env.site_mat(side)[:, 1] >= 0 else -closing

    def grasp(
        self, side: str, obj: str, mat: np.ndarray, above: float = 0.10, point=None, tries: int = 3
    ):
        """Pre-grasp above, descend, close; retry on a miss. Returns whether it holds ``obj``."""
        env, c = self.env, self.c
        o = env.objects[obj]
        for attempt in range(tries):
            p = (o.pos + o.mat @ o.grasp_local[0]) if point is None else np.asarray(point(), float)
            goals = self.mods.grasp_goals(p, o.firm_tol) if attempt == 0 else [p]
            for g in goals:
                wrong = float(np.linalg.norm(g - p)) > 1e-6
                self.mods.error_part = PART_ARMS if wrong else PART_NONE
                up = g + np.array([0, 0, above])
                yield from c.move(arms={side: (up, mat)}, grip={side: 0.0}, max_steps=60)
                yield from c.move(arms={side: (g, mat)}, lin_speed=0.2, max_steps=40)
                yield from c.wait(3, grip={side: 1.0})
                if env.holding(side) is o:
                    self.mods.error_part = PART_NONE
                    return True
                yield from c.wait(2, grip={side: 0.0})
                yield from c.move(arms={side: (up, mat)}, max_steps=30)
            self.mods.error_part = PART_NONE
            if isinstance(self.mods, TeleopMods) and not self.mods.correct.get("grasp_miss", True):
                return False
        return False

    def site_for(self, side: str, obj: str, obj_pos, site_mat: np.ndarray) -> np.ndarray:
        """Grasp-site position that puts the held object's centre at ``obj_pos`` when the site
        has orientation ``site_mat`` (uses the actual grasp offset)."""
        o = self.env.objects[obj]
        rel = o.rel_pos if o.rel_pos is not None else np.zeros(3)
        return np.asarray(obj_pos, float) - site_mat @ rel

    def lift(self, side: str, dz: float, max_steps=30):
        p, m = self.env.site_pos(side), self.env.site_mat(side)
        yield from self.c.move(arms={side: (p + np.array([0, 0, dz]), m)}, max_steps=max_steps)

    def home(self, sides=R.SIDES, torso=None, max_steps=40):
        yield from self.c.move(
            joints={s: R.ARM_HOME[s] for s in sides}, torso=torso, max_steps=max_steps
        )


# ====================================================================== task scripts
LEAN = np.array([0.4, -0.4, 0.6, 0.0])
LOW = np.array([0.8, -1.2, 1.2, 0.0])
LOWER = np.array([1.1, -1.8, 1.2, 0.0])


def pen_insert(s: Script, env: WBSimEnv):
    task = env.task
    pen = env.objects["pen"]
    table = env.supports[0]
    mid_y = 0.5 * (pen.pos[1] + task.holder[1])
    base = np.array([table.center[0] - table.half[0] - 0.34, mid_y + 0.12, 0.0])
    yield from s.drive(base, torso=LEAN)
    yield from s.bend(LEAN)
    for _ in range(3):
        ax = pen.mat[:, 2]
        closing = s.closing_axis("right", np.cross([0, 0, 1], ax))
        ok = yield from s.grasp("right", "pen", down_grasp(closing))
        if not ok:
            return
        rim = task.holder[2] + task.HOLDER_H
        yield from s.lift("right", rim + task.PEN_HALF + 0.1 - env.site_pos("right")[2])
        yield from s.pause()
        # pen vertical (reoriented clear of the holder), gripper pointing forward
        y = env.site_mat("right")[:, 1]
        fwd = env.base_to_world([1, 0, 0]) - env.base_to_world([0, 0, 0])
        xs = np.array([0, 0, 1.0])
        if np.cross(xs, y) @ fwd < 0:
            xs = -xs
        mat_v = np.column_stack([xs, y, np.cross(xs, y)])
        yield from s.c.move(arms={"right": (env.site_pos("right"), mat_v)}, max_steps=40)
        above = s.site_for(
            "right", "pen", [task.holder[0], task.holder[1], rim + task.PEN_HALF + 0.05], mat_v
        )
        yield from s.c.move(
            arms={"right": (above, mat_v)}, max_steps=80, pos_tol=0.006, min_steps=3
        )
        yield from s.c.move(
            arms={"right": (above - [0, 0, 0.10], mat_v)},
            lin_speed=0.12,
            max_steps=40,
            pos_tol=0.006,
        )
        yield from s.c.wait(2, grip={"right": 0.0})
        yield from s.lift("right", 0.1)
        if task.inserted:
            break
    yield from s.home()


def cup_upright(s: Script, env: WBSimEnv):
    task = env.task
    cup = env.objects["cup"]
    table = env.supports[0]
    mid_y = 0.5 * (cup.pos[1] + task.coaster[1])
    base = np.array([table.center[0] - table.half[0] - 0.34, mid_y + 0.2, 0.0])
    yield from s.drive(base, torso=LOW)
    yield from s.bend(LOW)
    for _ in range(3):
        o = cup.mat[:, 2]
        closing = s.closing_axis("right", np.cross([0, 0, 1], o))
        ok = yield from s.grasp("right", "cup", down_grasp(closing))
        if not ok:
            return
        yield from s.lift("right", task.TABLE_TOP + 0.22 - env.site_pos("right")[2])
        yield from s.pause()
        # opening up: rotate about the closing axis; the gripper ends pointing along the opening
        Rs = env.site_mat("right")
        o_local = Rs.T @ cup.mat[:, 2]
        y = Rs[:, 1]
        xs = np.array([0, 0, 1.0]) * (1.0 if o_local[0] >= 0 else -1.0)
        mat_v = np.column_stack([xs, y, np.cross(xs, y)])
        yield from s.c.move(arms={"right": (env.site_pos("right"), mat_v)}, max_steps=40)
        center = [task.coaster[0], task.coaster[1], task.TABLE_TOP + 0.006 + task.CUP_HALF + 0.04]
        target = s.site_for("right", "cup", center, mat_v)
        yield from s.c.move(
            arms={"right": (target, mat_v)}, torso=LOWER, max_steps=80, pos_tol=0.008
        )
        yield from s.c.move(
            arms={"right": (target - [0, 0, 0.035], mat_v)},
            lin_speed=0.12,
            max_steps=40,
            pos_tol=0.008,
        )
        yield from s.c.wait(2, grip={"right": 0.0})
        yield from s.lift("right", 0.1)
        if task.on_coaster:
            break
    yield from s.home()


def _obj_site_pose(s: Script, side: str, obj: str, obj_pos, obj_mat):
    """Site pose that puts the held object at (obj_pos, obj_mat), from the actual grasp."""
    o = s.env.objects[obj]
    R_rel = quat_to_mat(o.rel_quat)
    site_mat = obj_mat @ R_rel.T
    return np.asarray(obj_pos, float) - site_mat @ o.rel_pos, site_mat


UP = np.array([0.2, -0.2, 0.15, 0.0])


def wipe_board(s: Script, env: WBSimEnv):
    task = env.task
    er = env.objects["eraser"]
    marks = np.array(task.marks)
    base = np.array([task.front - 0.72, task.slot[1] + 0.2, 0.0])
    yield from s.drive(base, torso=LEAN)
    yield from s.bend(LEAN)
    closing = s.closing_axis("right", [1.0, 0, 0])
    ok = yield from s.grasp("right", "eraser", down_grasp(closing))
    if not ok:
        return
    yield from s.lift("right", 0.1)
    yield from s.pause()
    # face the board: eraser face normal +x, long axis along y
    cur_long = er.mat[:, 0]
    long = np.array([0, 1.0 if cur_long[1] >= 0 else -1.0, 0])
    z_obj = np.array([-1.0, 0, 0])
    obj_mat = np.column_stack([long, np.cross(z_obj, long), z_obj])
    x_center = task.front + 0.003 - task.ER_HALF[2]
    rows = sorted(set(np.round(marks[:, 2], 3)))
    y0, y1 = marks[:, 1].min() - 0.03, marks[:, 1].max() + 0.03
    wipe_base = np.array([task.front - 0.70, 0.5 * (y0 + y1) + 0.22, 0.0])
    yield from s.drive(wipe_base, torso=UP, arms_home=False)
    first = [x_center - 0.06, y0, rows[0]]
    p, m = _obj_site_pose(s, "right", "eraser", first, obj_mat)
    yield from s.c.move(arms={"right": (p, m)}, torso=UP, max_steps=60)
    for k, z in enumerate(rows):
        ya, yb = (y0, y1) if k % 2 == 0 else (y1, y0)
        p, m = _obj_site_pose(s, "right", "eraser", [x_center, ya, z], obj_mat)
        yield from s.c.move(arms={"right": (p, m)}, lin_speed=0.15, max_steps=30, pos_tol=0.006)
        p, m = _obj_site_pose(s, "right", "eraser", [x_center, yb, z], obj_mat)
        yield from s.c.move(arms={"right": (p, m)}, lin_speed=0.15, max_steps=40, pos_tol=0.006)
    p, m = _obj_site_pose(s, "right", "eraser", [x_center - 0.1, yb, rows[-1]], obj_mat)
    yield from s.c.move(arms={"right": (p, m)}, max_steps=20)
    # back to the slot, face down, aligned with the tray
    yield from s.drive(base, torso=LEAN, arms_home=False)
    down_mat = np.column_stack([long, np.cross([0, 0, 1.0], long), [0, 0, 1.0]])
    slot_c = task.slot + [0, 0, task.ER_HALF[2] + 0.004]
    p, m = _obj_site_pose(s, "right", "eraser", slot_c + [0, 0, 0.08], down_mat)
    yield from s.c.move(arms={"right": (p, m)}, torso=LEAN, max_steps=80, pos_tol=0.008)
    p, m = _obj_site_pose(s, "right", "eraser", slot_c, down_mat)
    yield from s.c.move(arms={"right": (p, m)}, lin_speed=0.12, max_steps=40, pos_tol=0.006)
    yield from s.c.wait(2, grip={"right": 0.0})
    yield from s.lift("right", 0.1)
    yield from s.home()


def trash_dispose(s: Script, env: WBSimEnv):
    task = env.task
    c = s.c
    base = np.array([*task.base_goal, 0.0])
    yield from s.drive(base, torso=LEAN)
    yield from s.bend(LEAN)
    down = down_grasp(s.closing_axis("right", [0, 1.0, 0]))
    top = task.rim + 0.015

    def press():
        centre = task.lid_centre()
        yield from c.move(
            arms={"right": (centre + [0, 0, 0.1], down)}, grip={"right": 1.0}, max_steps=60
        )
        yield from c.move(
            arms={"right": (np.array([*centre[:2], top - 0.025]), down)},
            lin_speed=0.15,
            max_steps=30,
            pos_tol=0.008,
        )
        yield from c.move(arms={"right": (centre + [0, 0, 0.12], down)}, max_steps=30)

    for _ in range(2):
        yield from press()
        if task.state == "open":
            break
    yield from s.pause()
    # turn right (base in place, torso twist) and bend down to the chair
    turned = base + [0, 0, -math.pi / 2 + 0.3]
    yield from s.drive(turned, torso=np.array([LOW[0], LOW[1], LOW[2], -0.3]))
    yield from s.bend(np.array([LOW[0], LOW[1], LOW[2], -0.3]))
    ok = yield from s.grasp("right", "towel", down_grasp(s.closing_axis("right", [1.0, 0, 0])))
    if not ok:
        return
    yield from s.lift("right", 0.15)
    yield from s.drive(base, torso=LEAN, arms_home=False)
    yield from s.bend(LEAN)
    over = np.array([task.bin[0], task.bin[1], task.rim + 0.12])
    yield from c.move(arms={"right": (over, down)}, max_steps=60, pos_tol=0.01)
    yield from c.wait(2, grip={"right": 0.0})
    yield from s.pause()
    # close the lid: from behind its free edge, sweep it forward along its arc
    h = task.hinge
    yield from c.move(
        arms={"right": (h + [0.06, 0, 0.32], down)}, grip={"right": 1.0}, max_steps=50
    )
    for a in (1.75, 1.4, 1.0, 0.6, 0.25, 0.0):
        p = h + 0.19 * np.array([-math.cos(a), 0.0, math.sin(a)]) + [0, 0, 0.02]
        yield from c.move(arms={"right": (p, down)}, lin_speed=0.25, max_steps=20, pos_tol=0.015)
    yield from c.move(arms={"right": (task.lid_centre() + [0, 0, 0.12], down)}, max_steps=30)
    for _ in range(2):
        yield from press()
        if task.state == "closed":
            break
    yield from s.home()


FLOOR = np.array([1.3, -1.8, 1.2, 0.0])


def basket_carry(s: Script, env: WBSimEnv):
    task = env.task
    c = s.c
    b = env.objects["basket"]
    yaw = task._basket_yaw(b)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    base = np.array([*(b.pos[:2] - task.APPROACH * fwd[:2]), yaw])
    yield from s.drive(base, torso=LEAN)
    yield from s.bend(FLOOR)
    mats = {
        "left": down_grasp(s.closing_axis("left", b.mat[:, 1])),
        "right": down_grasp(s.closing_axis("right", b.mat[:, 1])),
    }
    for _attempt in range(2):
        rims = task.rim_points(b)
        yield from c.move(
            arms={k: (rims[k] + [0, 0, 0.1], mats[k]) for k in rims},
            grip={"left": 0.0, "right": 0.0},
            max_steps=70,
        )
        yield from c.move(arms={k: (rims[k], mats[k]) for k in rims}, lin_speed=0.15, max_steps=40)
        yield from c.wait(3, grip={"left": 1.0, "right": 1.0})
        if b.held == "both":
            break
        yield from c.wait(2, grip={"left": 0.0, "right": 0.0})
    if b.held != "both":
        return
    # stand up with the box: hands rise level while the torso straightens
    rims = {k: env.site_pos(k) for k in ("left", "right")}
    yield from c.move(
        arms={k: (rims[k] + [0, 0, 0.45], mats[k]) for k in rims},
        torso=LEAN,
        lin_speed=0.25,
        max_steps=60,
        pos_tol=0.02,
    )
    yield from s.pause()
    # turn to the table and drive up to it, carrying the box
    tc = task.table.center
    goal = np.array([task.place_spot[0], tc[1] - task.table.half[1] - 0.36, math.pi / 2])
    yield from s.drive(goal, arms_home=False, max_steps=160)
    # set it down on the table, square to the edge
    spot = task.place_spot
    mat_b = np.column_stack([[0, 1.0, 0], [-1.0, 0, 0], [0, 0, 1.0]])
    hz = 2 * task.HALF[2] - 0.01
    hold = {
        "left": np.array([0, task.HALF[1] - 0.008, hz]),
        "right": np.array([0, -task.HALF[1] + 0.008, hz]),
    }
    mats2 = {k: down_grasp(s.closing_axis(k, mat_b[:, 1])) for k in hold}
    above = {k: spot + mat_b @ hold[k] + [0, 0, 0.08] for k in hold}
    yield from c.move(arms={k: (above[k], mats2[k]) for k in hold}, max_steps=60, pos_tol=0.012)
    down = {k: spot + mat_b @ hold[k] + [0, 0, 0.01] for k in hold}
    yield from c.move(
        arms={k: (down[k], mats2[k]) for k in hold}, lin_speed=0.12, max_steps=40, pos_tol=0.008
    )
    yield from c.wait(2, grip={"left": 0.0, "right": 0.0})
    yield from c.move(arms={k: (down[k] + [0, 0, 0.12], mats2[k]) for k in hold}, max_steps=30)
    # markers: left hand takes the left one, right hand the right one
    for side in ("left", "right"):
        mk = env.objects[f"marker_{side}"]
        closing = s.closing_axis(side, np.cross([0, 0, 1.0], mk.mat[:, 2]))
        ok = yield from s.grasp(side, mk.name, down_grasp(closing))
        if not ok:
            continue
        yield from s.lift(side, 0.15)
        drop = (
            b.pos
            + [0, 0, 2 * task.HALF[2] + 0.08]
            + (0.06 if side == "left" else -0.06) * b.mat[:, 1]
        )
        yield from c.move(arms={side: (drop, env.site_mat(side))}, max_steps=60, pos_tol=0.015)
        yield from c.wait(2, grip={side: 0.0})
        yield from s.lift(side, 0.08)
        yield from s.home(sides=(side,))
    yield from s.home()


SCRIPTS = {
    "PenInsert": pen_insert,
    "CupUpright": cup_upright,
    "WipeBoard": wipe_board,
    "TrashDispose": trash_dispose,
    "BasketCarry": basket_carry,
}


# ====================================================================== policies (rollout hook)
class ScriptedPolicy:
    """Base of the privileged scripted sources: ``bind(env)`` then ``reset()`` /
    ``select_action(obs)`` like any policy."""

    source = 0

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.env: WBSimEnv | None = None
        self.script: Script | None = None

    def bind(self, env: WBSimEnv) -> None:
        self.env = env

    def make_mods(self) -> Mods:
        return Mods()

    def reset(self) -> None:
        if self.env is None:
            raise RuntimeError(
                f"{type(self).__name__} is a privileged scripted policy: "
                "call bind(env) before reset()"
            )
        self.mods = self.make_mods()
        self.script = Script(self.env, self.mods)

    @property
    def error_part(self) -> int:
        return self.mods.error_part

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.script.next().astype(np.float32)


class ScriptedExpert(ScriptedPolicy):
    """The whole-body expert (source 0)."""

    source = 0


class ImperfectTeleop(ScriptedPolicy):
    """Imperfect teleoperation (source 1): part-specific mistakes, then correction or failure,
    plus a little hand jitter."""

    source = 1

    def make_mods(self) -> Mods:
        return TeleopMods(self.rng)

    def select_action(self, obs):
        a = self.script.next().astype(np.float32).copy()
        a[R.TORSO.start :] += self.rng.normal(0, 0.005, R.ACTION_DIM - 3).astype(np.float32)
        return a


class StandInRolloutPolicy(ScriptedPolicy):
    """STAND-IN for the rollouts of trained IL policies (source 2), used until trained policies
    exist: the expert with temporally-correlated (Ornstein-Uhlenbeck) action noise whose scale
    is drawn per episode, delayed reactions (the action of ``delay`` steps ago is executed), and
    occasional gripper timing errors. It is NOT a learned policy; replace it with real policies
    through ``rollout_episode(policy, ...)`` as soon as they are trained."""

    source = 2

    def reset(self) -> None:
        super().reset()
        self.sigma = float(self.rng.uniform(0.0, 0.02))
        self.theta = 0.15
        self.noise = np.zeros(R.ACTION_DIM)
        self.delay = int(self.rng.integers(0, 3))
        self.buffer: list[np.ndarray] = []
        self.grip_late = int(self.rng.integers(1, 3)) if self.rng.random() < 0.25 else 0

    def select_action(self, obs):
        a_now = self.script.next().astype(np.float64)
        self.buffer.append(a_now)
        a = self.buffer[max(0, len(self.buffer) - 1 - self.delay)].copy()
        scale = np.full(R.ACTION_DIM, 1.0)
        scale[R.BASE] = 0.5
        scale[[R.LEFT_GRIPPER, R.RIGHT_GRIPPER]] = 0.0
        self.noise += -self.theta * self.noise + self.sigma * self.rng.normal(size=R.ACTION_DIM)
        a = a + scale * self.noise
        for g in (R.LEFT_GRIPPER, R.RIGHT_GRIPPER):
            # grippers react on time, except in "late gripper" episodes
            a[g] = self.buffer[max(0, len(self.buffer) - 1 - self.grip_late)][g]
        return a.astype(np.float32)


SOURCES = {0: ScriptedExpert, 1: ImperfectTeleop, 2: StandInRolloutPolicy}
