"""Whole-body control for the scripted data sources: Jacobian IK and motion primitives.

The controller keeps the commanded targets of every body part and turns motion goals into the
21-dim action: a P-controller drives the base to a pose, torso joints are interpolated, each arm's
grasp site follows a straight-line / slerp path to a world pose by damped-least-squares IK on
MuJoCo's site Jacobian (``mj_jacSite``), computed on a scratch ``MjData`` holding the measured
base and torso and the commanded arm joints.
"""

from __future__ import annotations

import math
from collections.abc import Generator

import mujoco
import numpy as np

from hvd_adapters.sim import robot as R
from hvd_adapters.sim.env import WBSimEnv
from hvd_adapters.sim.scene import mat_to_quat, quat_to_mat, rot_z

Action = np.ndarray


def grip_frame(approach, closing) -> np.ndarray:
    """Rotation (columns x, y, z) of a grasp site whose z points along ``approach`` and whose
    fingers close along ``closing`` (orthogonalised)."""
    z = np.asarray(approach, float)
    z = z / np.linalg.norm(z)
    y = np.asarray(closing, float)
    y = y - z * (y @ z)
    y = y / np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def down_grasp(closing) -> np.ndarray:
    return grip_frame([0, 0, -1], closing)


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, dot))
    return (math.sin((1 - t) * th) * q0 + math.sin(t * th) * q1) / math.sin(th)


def rot_err(Rc: np.ndarray, Rt: np.ndarray) -> np.ndarray:
    return 0.5 * (
        np.cross(Rc[:, 0], Rt[:, 0]) + np.cross(Rc[:, 1], Rt[:, 1]) + np.cross(Rc[:, 2], Rt[:, 2])
    )


def rot_angle(Rc: np.ndarray, Rt: np.ndarray) -> float:
    c = (np.trace(Rc.T @ Rt) - 1) / 2
    return float(math.acos(max(-1.0, min(1.0, c))))


class WholeBodyController:
    """Commanded targets of all parts; motion primitives are generators yielding actions."""

    def __init__(self, env: WBSimEnv, lin_speed: float = 0.35, ang_speed: float = 1.2):
        self.env = env
        self.m = env.model
        self.ik = mujoco.MjData(env.model)
        self.lin_speed = lin_speed
        self.ang_speed = ang_speed
        d = env.data
        self.base_cmd = np.zeros(3)
        self.torso = d.qpos[env.torso_qadr].copy()
        self.arm = {s: d.qpos[env.arm_qadr[s]].copy() for s in R.SIDES}
        self.grip = {s: 0.0 for s in R.SIDES}
        self.jacp = np.zeros((3, env.model.nv))
        self.jacr = np.zeros((3, env.model.nv))
        self.stats = {"ik_fail": 0}

    def action(self) -> Action:
        a = np.zeros(R.ACTION_DIM, dtype=np.float32)
        a[R.BASE] = self.base_cmd
        a[R.TORSO] = self.torso
        for s in R.SIDES:
            a[R.ARM_SLICE[s]] = self.arm[s]
            a[R.GRIPPER_INDEX[s]] = self.grip[s]
        return a

    # ------------------------------------------------------------------ IK
    def solve_ik(
        self,
        side: str,
        pos: np.ndarray,
        mat: np.ndarray,
        q0: np.ndarray | None = None,
        iters: int = 6,
        torso: np.ndarray | None = None,
        max_step: float = 0.25,
        posture: float = 0.002,
    ) -> np.ndarray:
        """Damped least squares on the grasp site's 6-D error, with a weak pull towards the
        home posture (keeps the solution on the elbow-down, wrist-unwound branch) and at most
        ``max_step`` rad of change per joint per call (one policy step)."""
        env, m, d = self.env, self.m, self.ik
        d.qpos[:] = env.data.qpos
        if torso is not None:
            d.qpos[env.torso_qadr] = torso
        start = (self.arm[side] if q0 is None else q0).copy()
        q = start.copy()
        sid = env.site_id[side]
        dofs = env.arm_vadr[side]
        lo, hi = R.ARM_RANGE[:, 0], R.ARM_RANGE[:, 1]
        pref = R.ARM_HOME[side]
        for _ in range(iters):
            d.qpos[env.arm_qadr[side]] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p = d.site_xpos[sid]
            Rc = d.site_xmat[sid].reshape(3, 3)
            e = np.concatenate([pos - p, 0.6 * rot_err(Rc, mat)])
            mujoco.mj_jacSite(m, d, self.jacp, self.jacr, sid)
            J = np.vstack([self.jacp[:, dofs], 0.6 * self.jacr[:, dofs]])
            w = posture * min(1.0, float(np.linalg.norm(e)) / 0.05)
            H = J.T @ J + (1e-4 + w) * np.eye(6)
            dq = np.linalg.solve(H, J.T @ e + w * (pref - q))
            q = np.clip(q + np.clip(dq, -0.2, 0.2), lo, hi)
        return np.clip(q, start - max_step, start + max_step)

    def fk(self, side: str, q: np.ndarray, torso: np.ndarray | None = None):
        env, d = self.env, self.ik
        d.qpos[:] = env.data.qpos
        if torso is not None:
            d.qpos[env.torso_qadr] = torso
        d.qpos[env.arm_qadr[side]] = q
        mujoco.mj_kinematics(self.m, d)
        sid = env.site_id[side]
        return d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()

    # ------------------------------------------------------------------ primitives
    def base_velocity(self, goal: np.ndarray, max_lin: float = 0.5, max_ang: float = 1.0):
        x, y, yaw = self.env.base_pose
        err_w = np.array([goal[0] - x, goal[1] - y, 0.0])
        err_r = rot_z(yaw).T @ err_w
        eyaw = (goal[2] - yaw + math.pi) % (2 * math.pi) - math.pi
        v = np.array([1.5 * err_r[0], 1.5 * err_r[1], 2.0 * eyaw])
        lin = np.linalg.norm(v[:2])
        if lin > max_lin:
            v[:2] *= max_lin / lin
        v[2] = np.clip(v[2], -max_ang, max_ang)
        return v, float(np.linalg.norm(err_w[:2])), abs(eyaw)

    def move(
        self,
        base: np.ndarray | None = None,
        torso: np.ndarray | None = None,
        arms: dict | None = None,
        joints: dict | None = None,
        grip: dict | None = None,
        max_steps: int = 80,
        min_steps: int = 1,
        pos_tol: float = 0.01,
        rot_tol: float = 0.06,
        base_tol: float = 0.025,
        lin_speed: float | None = None,
        torso_speed: float = 0.08,
    ) -> Generator[Action, None, bool]:
        """Move any subset of parts at once; returns True when every goal was reached.

        base: world (x, y, yaw) goal; torso: 4 joint goals; arms: {side: (pos, mat)} world goals
        of the grasp sites (followed along a straight line at ``lin_speed``); joints: {side: q6}
        joint-space goals; grip: {side: 0..1}.
        """
        env = self.env
        arms = arms or {}
        joints = joints or {}
        speed = (lin_speed or self.lin_speed) * 0.1
        if grip:
            self.grip.update(grip)
        cmd = {}
        for s in arms:
            p, Rm = env.site_pos(s), env.site_mat(s)
            cmd[s] = [p, mat_to_quat(Rm)]
        reached = False
        for step in range(max_steps):
            ok = True
            if base is not None:
                v, dist, dyaw = self.base_velocity(base)
                self.base_cmd = v
                ok &= dist < base_tol and dyaw < 0.03
            else:
                self.base_cmd = np.zeros(3)
            if torso is not None:
                delta = np.clip(torso - self.torso, -torso_speed, torso_speed)
                self.torso = self.torso + delta
                ok &= bool(np.all(np.abs(env.data.qpos[env.torso_qadr] - torso) < 0.03))
            for s, (gp, gR) in arms.items():
                cp, cq = cmd[s]
                d = gp - cp
                n = np.linalg.norm(d)
                cp = gp.copy() if n <= speed else cp + d * (speed / n)
                gq = mat_to_quat(gR)
                ang = 2 * math.acos(min(1.0, abs(float(cq @ gq))))
                step_ang = self.ang_speed * 0.1
                cq = gq if ang <= step_ang else _slerp(cq, gq, step_ang / ang)
                cmd[s] = [cp, cq]
                self.arm[s] = self.solve_ik(s, cp, quat_to_mat(cq), torso=self.torso)
                ok &= bool(np.linalg.norm(env.site_pos(s) - gp) < pos_tol)
                ok &= rot_angle(env.site_mat(s), gR) < rot_tol
            for s, q in joints.items():
                self.arm[s] = self.arm[s] + np.clip(q - self.arm[s], -0.1, 0.1)
                ok &= bool(np.all(np.abs(env.data.qpos[env.arm_qadr[s]] - q) < 0.04))
            yield self.action()
            if ok and step + 1 >= min_steps:
                reached = True
                break
        self.base_cmd = np.zeros(3)
        return reached

    def wait(self, n: int, grip: dict | None = None) -> Generator[Action, None, bool]:
        if grip:
            self.grip.update(grip)
        self.base_cmd = np.zeros(3)
        for _ in range(n):
            yield self.action()
        return True
