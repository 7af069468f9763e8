"""Scripted data sources: the whole-body expert, imperfect teleoperation, and the stand-in for
policy rollouts.

All three share one script per task (``SCRIPTS``), written as generators over the
``WholeBodyController`` primitives. At a few points the script asks its ``Mods`` whether a body
part makes a mistake there (``Mods.choose(hook)``): before a drive (the base), before a bend (the
torso), at a grasp and before an arm motion (the arms). The expert never does; imperfect
teleoperation makes one mistake (sometimes two) at one of those points and then corrects it or
leaves it. Up to its first mistake a branching source acts exactly as the expert does, so an
episode that starts from an expert episode's seed repeats that episode frame for frame and then
departs from it. While a mistake is being made, ``mistake`` names it (its kind, the body part at
fault and whether it is corrected); the frames labelled with one mistake are its range.

The scripted sources are *privileged*: they read the simulator state (``bind(env)``) instead of
the observation. ``select_action(obs)`` is still the interface, so they plug into the same
rollout hook as a trained policy.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Sequence
from dataclasses import dataclass

import numpy as np

from hvd_adapters.sim import robot as R
from hvd_adapters.sim.control import WholeBodyController, down_grasp
from hvd_adapters.sim.env import WBSimEnv
from hvd_adapters.sim.scene import quat_to_mat

PART_NONE, PART_BASE, PART_TORSO, PART_ARMS = -1, 0, 1, 2
PART_NAMES = {PART_NONE: "none", PART_BASE: "base", PART_TORSO: "torso", PART_ARMS: "arms"}


@dataclass(frozen=True)
class MistakeKind:
    part: int  # the body part at fault
    hook: str  # the script point where it can be made (``Mods.choose``)
    weight: float  # relative chance of being an episode's first mistake


# Imperfect teleoperation's mistakes. Base mistakes are the commonest: a wrong base goal while
# the torso bends and the arms move as they should is the case a hierarchical critic must
# credit to the base alone.
TELEOP_MISTAKES = {
    "base_overshoot": MistakeKind(PART_BASE, "drive", 0.2),
    "base_short": MistakeKind(PART_BASE, "drive", 0.2),
    "base_hesitation": MistakeKind(PART_BASE, "drive", 0.08),
    "torso_wrong": MistakeKind(PART_TORSO, "bend", 0.2),
    "grasp_miss": MistakeKind(PART_ARMS, "grasp", 0.14),
    "grasp_slip": MistakeKind(PART_ARMS, "grasp", 0.1),
    "arms_hesitation": MistakeKind(PART_ARMS, "pause", 0.08),
}
HESITATIONS = ("base_hesitation", "arms_hesitation")  # always resumed, so always corrected


@dataclass(eq=False)  # compared by identity: the frames of one mistake form its range
class Mistake:
    kind: str
    part: int
    corrected: bool  # the part acts well again afterwards (the right goal, or the error stops)


@dataclass(frozen=True)
class ExpertTrace:
    """What a branching source needs of the expert episode it follows: the hooks its script
    consulted, in order (the points where a mistake could depart from it), and its length."""

    hooks: tuple[str, ...]
    length: int


class Mods:
    """Expert behaviour: no mistake anywhere. Records the hooks the script consults."""

    def __init__(self) -> None:
        self.hooks: list[str] = []
        self.active: Mistake | None = None  # the mistake the current frame's action makes

    def choose(self, hook: str) -> Mistake | None:
        """The mistake to make at this point of the script, if any."""
        self.hooks.append(hook)
        return None


class TeleopMods(Mods):
    """Imperfect teleoperation: one part-specific mistake per episode (sometimes a second one
    later), each corrected with probability ``p_correct`` or left (with a bigger error, usually
    a failure). Hesitations are always resumed.

    ``expert`` (the trace of the expert episode this one follows) places the first mistake at a
    uniformly drawn one of the expert's own opportunities for it, so the episode is the expert's
    up to there; without it the first mistake is made at each opportunity with probability 0.6.
    ``kinds`` restricts the mistakes drawn (default: all of ``TELEOP_MISTAKES``)."""

    def __init__(
        self,
        rng: np.random.Generator,
        expert: ExpertTrace | None = None,
        p_correct: float = 0.65,
        kinds: Sequence[str] | None = None,
    ):
        super().__init__()
        self.rng = rng
        self.p_correct = p_correct
        kinds = list(kinds or TELEOP_MISTAKES)
        unknown = sorted(set(kinds) - set(TELEOP_MISTAKES))
        if unknown:
            raise ValueError(
                f"unknown teleop mistakes {unknown}; choose from {list(TELEOP_MISTAKES)}"
            )
        if expert is not None:  # only mistakes the expert's episode gives a chance for
            kinds = [k for k in kinds if TELEOP_MISTAKES[k].hook in expert.hooks]
        self.first_kind = self._draw(kinds)
        self.first_index: int | None = None
        if expert is not None and self.first_kind is not None:
            hook = TELEOP_MISTAKES[self.first_kind].hook
            self.first_index = int(
                self.rng.choice([i for i, h in enumerate(expert.hooks) if h == hook])
            )
        others = [k for k in kinds if k != self.first_kind]
        self.second_kind = self._draw(others) if others and self.rng.random() < 0.3 else None
        self.made: list[Mistake] = []

    def _draw(self, kinds: list[str]) -> str | None:
        if not kinds:
            return None
        w = np.array([TELEOP_MISTAKES[k].weight for k in kinds])
        return str(kinds[int(self.rng.choice(len(kinds), p=w / w.sum()))])

    def choose(self, hook: str) -> Mistake | None:
        index = len(self.hooks)
        super().choose(hook)
        if not self.made:
            if self.first_kind is None or TELEOP_MISTAKES[self.first_kind].hook != hook:
                return None
            due = index == self.first_index if self.first_index is not None else (
                self.rng.random() < 0.6)
            return self._make(self.first_kind) if due else None
        # the second mistake comes at the first chance for it after the first one
        if len(self.made) == 1 and self.second_kind is not None and (
                TELEOP_MISTAKES[self.second_kind].hook == hook):
            return self._make(self.second_kind)
        return None

    def _make(self, kind: str) -> Mistake:
        corrected = kind in HESITATIONS or bool(self.rng.random() < self.p_correct)
        mistake = Mistake(kind, TELEOP_MISTAKES[kind].part, corrected)
        self.made.append(mistake)
        return mistake

    def wrong_base_goal(self, goal: np.ndarray, approach: np.ndarray, m: Mistake) -> np.ndarray:
        sign = 1.0 if m.kind == "base_overshoot" else -1.0
        big = 0.12 if m.corrected else 0.25  # left uncorrected: a big miss
        off = sign * self.rng.uniform(big, big + 0.18) * approach
        lateral = np.array([-approach[1], approach[0]]) * self.rng.uniform(-0.08, 0.08)
        wrong = goal.copy()
        wrong[:2] += off + lateral
        wrong[2] += self.rng.uniform(-0.15, 0.15)
        return wrong

    def wrong_torso(self, q: np.ndarray) -> np.ndarray:
        wrong = q + self.rng.uniform(-1, 1, 4) * np.array([0.35, 0.35, 0.45, 0.5])
        return np.clip(wrong, R.TORSO_RANGE[:, 0], R.TORSO_RANGE[:, 1])

    def wrong_grasp_point(self, p: np.ndarray, firm_tol: float, m: Mistake) -> np.ndarray:
        if m.kind == "grasp_miss":  # 5-9 cm off: nothing is grasped
            d = self.rng.normal(size=3) * np.array([1, 1, 0.3])
            return p + d / np.linalg.norm(d) * self.rng.uniform(0.05, 0.09)
        d = self.rng.normal(size=3) * np.array([1, 1, 0.2])  # just past firm: an insecure grasp
        return p + d / np.linalg.norm(d) * (firm_tol + 0.008)

    def hesitation_steps(self) -> int:
        return int(self.rng.integers(4, 15))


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
        """A chance for the arms to hesitate before their next motion (nothing else is moving
        at the script's pause points, so only the arms are at fault)."""
        mistake = self.mods.choose("pause")
        if mistake is not None:
            self.mods.active = mistake
            yield from self.c.wait(self.mods.hesitation_steps())
            self.mods.active = None

    def drive(self, goal, torso=None, arms_home=True, max_steps=120):
        """Drive the base to ``goal`` (world x, y, yaw), bending the torso on the way."""
        goal = np.asarray(goal, float)
        joints = {s: R.ARM_HOME[s] for s in R.SIDES} if arms_home else None
        mistake = self.mods.choose("drive")
        if mistake is not None and mistake.kind == "base_hesitation":
            # only the base waits: the torso and the arms go on towards their goals
            n = self.mods.hesitation_steps()
            self.mods.active = mistake
            yield from self.c.move(torso=torso, joints=joints, max_steps=n, min_steps=n)
            self.mods.active = None
        elif mistake is not None:  # a wrong base goal; the torso and arms act as they should
            x, y, _ = self.env.base_pose
            approach = np.array([goal[0] - x, goal[1] - y])
            approach = approach / max(np.linalg.norm(approach), 1e-6)
            wrong = self.mods.wrong_base_goal(goal, approach, mistake)
            self.mods.active = mistake
            yield from self.c.move(base=wrong, torso=torso, joints=joints, max_steps=max_steps)
            yield from self.c.wait(3)
            self.mods.active = None
            if not mistake.corrected:
                return
        yield from self.c.move(base=goal, torso=torso, joints=joints, max_steps=max_steps)

    def bend(self, q, max_steps=40):
        q = np.asarray(q, float)
        mistake = self.mods.choose("bend")
        if mistake is not None:
            self.mods.active = mistake
            yield from self.c.move(torso=self.mods.wrong_torso(q), max_steps=max_steps)
            self.mods.active = None
            if not mistake.corrected:
                return
        yield from self.c.move(torso=q, max_steps=max_steps)

    def closing_axis(self, side: str, closing) -> np.ndarray:
        """The finger-closing direction (either sign works for a parallel gripper) nearer the
        gripper's current one, so the wrist does not spin half a turn."""
        closing = np.asarray(closing, float)
        return closing if closing @ self.env.site_mat(side)[:, 1] >= 0 else -closing

    def close_at(self, side: str, obj, p: np.ndarray, mat: np.ndarray, above: float,
                 keep: bool = True):
        """Pre-grasp above ``p``, descend, close. Returns whether ``obj`` is held; when it is
        not (or ``keep`` is false) the gripper opens again and backs up."""
        c = self.c
        up = p + np.array([0, 0, above])
        yield from c.move(arms={side: (up, mat)}, grip={side: 0.0}, max_steps=60)
        yield from c.move(arms={side: (p, mat)}, lin_speed=0.2, max_steps=40)
        yield from c.wait(3, grip={side: 1.0})
        if keep and self.env.holding(side) is obj:
            return True
        yield from c.wait(2, grip={side: 0.0})
        yield from c.move(arms={side: (up, mat)}, max_steps=30)
        return False

    def grasp(
        self, side: str, obj: str, mat: np.ndarray, above: float = 0.10, point=None, tries: int = 3
    ):
        """Pre-grasp above, descend, close; retry on a miss. Returns whether it holds ``obj``."""
        o = self.env.objects[obj]

        def target():
            if point is None:
                return o.pos + o.mat @ o.grasp_local[0]
            return np.asarray(point(), float)

        for attempt in range(tries):
            mistake = self.mods.choose("grasp") if attempt == 0 else None
            if mistake is not None:
                wrong = self.mods.wrong_grasp_point(target(), o.firm_tol, mistake)
                self.mods.active = mistake
                # corrected: an insecure grasp is felt and let go, a miss is seen
                held = yield from self.close_at(
                    side, o, wrong, mat, above, keep=not mistake.corrected
                )
                self.mods.active = None
                if not mistake.corrected:
                    return held  # a slip is carried on (and slips); a miss is given up
            held = yield from self.close_at(side, o, target(), mat, above)
            if held:
                return True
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
        across = np.cross([0, 0, 1], o)
        if np.linalg.norm(across) < 1e-3:
            # a cup set down upright beside the coaster: any horizontal closing axis grips it
            across = env.site_mat("right")[:, 1] * [1.0, 1.0, 0.0]
        closing = s.closing_axis("right", across)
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
    yield from s.pause()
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
    # turn to the table and drive up to it, carrying the box
    tc = task.table.center
    goal = np.array([task.place_spot[0], tc[1] - task.table.half[1] - 0.36, math.pi / 2])
    yield from s.drive(goal, arms_home=False, max_steps=160)
    yield from s.pause()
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
    ``select_action(obs)`` like any policy. ``expert`` is the trace of the expert episode a
    branching source follows (reset the env with that episode's seed)."""

    source = 0

    def __init__(self, seed: int = 0, expert: ExpertTrace | None = None):
        self.rng = np.random.default_rng(seed)
        self.expert = expert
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
    def mistake(self) -> Mistake | None:
        """The mistake the last action made (None: every part acted as the expert's would)."""
        return self.mods.active

    @property
    def trace(self) -> ExpertTrace:
        """This episode's hooks and length so far, for a source that branches from it."""
        return ExpertTrace(tuple(self.mods.hooks), self.env.t)

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.script.next().astype(np.float32)


class ScriptedExpert(ScriptedPolicy):
    """The whole-body expert (source 0)."""

    source = 0


class ImperfectTeleop(ScriptedPolicy):
    """Imperfect teleoperation (source 1): the expert up to a part-specific mistake, then a
    correction or a failure (``TeleopMods``); ``kinds`` restricts the mistakes it makes."""

    source = 1

    def __init__(self, seed: int = 0, expert: ExpertTrace | None = None,
                 kinds: Sequence[str] | None = None):
        super().__init__(seed, expert)
        self.kinds = kinds

    def make_mods(self) -> Mods:
        return TeleopMods(self.rng, self.expert, kinds=self.kinds)


# The stand-in's errors on one part: "noise" is temporally-correlated (Ornstein-Uhlenbeck)
# noise on the part's actions, "drift" a bias on them that grows to a cap. Both change the
# part's action on every frame they last, so each such frame is a mistake.
ROLLOUT_ERRORS = ("noise", "drift")
ROLLOUT_PART_WEIGHTS = {PART_BASE: 0.4, PART_TORSO: 0.25, PART_ARMS: 0.35}
_ARM_JOINTS = np.r_[R.ARM_SLICE["left"], R.ARM_SLICE["right"]]
_PART_DIMS = {
    PART_BASE: np.arange(R.BASE.start, R.BASE.stop),
    PART_TORSO: np.arange(R.TORSO.start, R.TORSO.stop),
    PART_ARMS: _ARM_JOINTS,
}


class StandInRolloutPolicy(ScriptedPolicy):
    """STAND-IN for the rollouts of trained IL policies (source 2), used until trained policies
    exist: the expert up to a branch frame, from which one body part errs (``ROLLOUT_ERRORS``)
    while the others keep acting as the script says; the error stops after 10-40 frames
    (corrected) or lasts to the episode's end. The branch frame is drawn in the first 10-70 %
    of the followed expert episode (of half the time limit without one). It is NOT a learned
    policy; replace it with real policies through ``rollout_episode(policy, ...)`` as soon as
    they are trained."""

    source = 2
    p_correct = 0.3  # share of errors that stop; with it 55-75 % of rollouts fail (Cup, Wipe)
    theta = 0.15  # OU mean reversion per step
    sigma = {PART_BASE: 0.06, PART_TORSO: 0.03, PART_ARMS: 0.03}  # OU noise per step
    drift_rate = 0.004  # bias growth per step (m/s or rad)
    drift_cap = {PART_BASE: 0.25, PART_TORSO: 0.2, PART_ARMS: 0.2}

    def reset(self) -> None:
        super().reset()
        parts = list(ROLLOUT_PART_WEIGHTS)
        w = np.array(list(ROLLOUT_PART_WEIGHTS.values()))
        part = parts[int(self.rng.choice(len(parts), p=w / w.sum()))]
        kind = ROLLOUT_ERRORS[int(self.rng.integers(len(ROLLOUT_ERRORS)))]
        self.error = Mistake(kind, part, bool(self.rng.random() < self.p_correct))
        length = self.expert.length if self.expert is not None else self.env.max_steps // 2
        self.start = int(self.rng.integers(length // 10, max(7 * length // 10, length // 10 + 1)))
        self.stop = self.start + int(self.rng.integers(10, 41)) if self.error.corrected else None
        self.dims = _PART_DIMS[part]
        direction = self.rng.normal(size=len(self.dims))
        self.drift_direction = direction / np.linalg.norm(direction)
        self.noise = np.zeros(len(self.dims))
        self.frame = 0
        self.current: Mistake | None = None

    @property
    def mistake(self) -> Mistake | None:
        return self.current

    def select_action(self, obs):
        a = self.script.next().astype(np.float32)
        t = self.frame
        self.frame += 1
        erring = t >= self.start and (self.stop is None or t < self.stop)
        self.current = self.error if erring else None
        if not erring:
            return a
        a = a.astype(np.float64)
        part = self.error.part
        if self.error.kind == "noise":
            self.noise += -self.theta * self.noise + self.sigma[part] * self.rng.normal(
                size=len(self.dims))
            a[self.dims] += self.noise
        else:
            bias = min((t - self.start + 1) * self.drift_rate, self.drift_cap[part])
            a[self.dims] += bias * self.drift_direction
        return a.astype(np.float32)


SOURCES = {0: ScriptedExpert, 1: ImperfectTeleop, 2: StandInRolloutPolicy}
