"""WB-Sim scene types: the kinematic task objects, the surfaces they rest on, and the rotation
helpers both the environment (env.py) and the tasks (tasks/) use.

MuJoCo is imported after the package (hvd_adapters/sim/__init__.py) has chosen its offscreen
renderer (MUJOCO_GL).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat, dtype=np.float64).reshape(9))
    return q


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


@dataclass
class KObj:
    """A kinematic task object (a mocap body)."""

    name: str
    mocap_id: int
    pos: np.ndarray
    quat: np.ndarray
    grasp_local: list[np.ndarray] = field(default_factory=lambda: [np.zeros(3)])
    firm_tol: float = 0.02
    loose_tol: float = 0.04
    graspable: bool = True
    held: str | None = None
    rel_pos: np.ndarray | None = None
    rel_quat: np.ndarray | None = None
    insecure: bool = False
    carried: float = 0.0
    ever_lifted: bool = False
    grasp_z: float = 0.0

    @property
    def mat(self) -> np.ndarray:
        return quat_to_mat(self.quat)


@dataclass
class Support:
    """An axis-aligned horizontal surface objects can rest on."""

    name: str
    center: np.ndarray  # xy
    half: np.ndarray  # xy half extents
    top: float

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> bool:
        return bool(np.all(np.abs(xy - self.center) <= self.half - margin))
