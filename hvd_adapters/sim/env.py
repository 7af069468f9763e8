"""WB-Sim gymnasium environment: robot simulation, assisted grasp, stages, rewards, cameras.

Physics split (documented in docs/SIM.md):
- the robot is simulated by MuJoCo with position servos (torso, arms, fingers) and velocity
  servos (base); its base collides with the furniture;
- task objects are kinematic (mocap) bodies. A gripper-closing event grasps the object whose grasp
  point lies between the fingers (assisted grasp: the object is then rigidly attached to the
  gripper, as BEHAVIOR's assisted grasp does); an off-centre grasp is *insecure* and slips after a
  short carry; on release the task decides where the object comes to rest (on the support below,
  into a holder, onto the floor ...).
"""

from __future__ import annotations

import math
import os
from typing import Any

import gymnasium as gym
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

from hvd_adapters.sim import robot as R  # noqa: E402
from hvd_adapters.sim.scene import KObj, Support, mat_to_quat, quat_mul, rot_z  # noqa: E402
from hvd_adapters.sim.tasks import Task, make_task  # noqa: E402

STEP_PENALTY = -0.001
POLICY_DT = 0.1  # 10 Hz
N_TASK_POINTS = 4
N_TASK_SCALARS = 4
TASK_NAMES = ("PenInsert", "CupUpright", "WipeBoard", "BasketCarry", "TrashDispose")
# observation.state layout (constant across the five tasks).
STATE_LAYOUT = {
    "base_odom": slice(0, 3),  # x, y, yaw of the base in the episode's start frame
    "torso_q": slice(3, 7),
    "left_arm_q": slice(7, 13),
    "left_gripper": slice(13, 14),  # closure 0 open .. 1 closed (measured)
    "right_arm_q": slice(14, 20),
    "right_gripper": slice(20, 21),
    "base_vel": slice(21, 24),  # vx, vy, wz in the robot frame
    "holding": slice(24, 26),  # left, right holds an object (0/1)
    "task_points": slice(26, 38),  # 4 task-relevant points, xyz in the robot (base) frame
    "object_axis": slice(38, 41),  # main object's axis in the robot frame
    "task_scalars": slice(41, 45),  # task-specific progress flags (see each task)
    "task_onehot": slice(45, 50),
}
STATE_DIM = 50


class WBSimEnv(gym.Env):
    """One WB-Sim task as a gymnasium environment (10 Hz, 21-dim actions).

    Args:
        task: a task name ("PenInsert", ...) or a Task instance.
        perturbations: any of "pose" (robot initial pose), "object" (object/task region),
            "distractor" (distractor objects and background colours); each widens or adds
            randomisation beyond the nominal (training) distribution.
        cameras: render head + wrist RGB (and depth) images into the observation.
        point_cloud: add "observation.point_cloud" [n_points, 6] (xyz in the robot frame + rgb)
            from the head camera's depth (implies rendering).
        image_size: (height, width) of every camera image.
        max_steps: override the task's time limit (policy steps).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str | Task = "PenInsert",
        perturbations: tuple[str, ...] | list[str] = (),
        cameras: bool = False,
        point_cloud: bool = False,
        image_size: tuple[int, int] = (96, 128),
        n_points: int = 1024,
        max_steps: int | None = None,
        substeps: int = 5,
        render_mode: str | None = None,
    ):
        self.task: Task = make_task(task) if isinstance(task, str) else task
        bad = set(perturbations) - {"pose", "object", "distractor"}
        if bad:
            raise ValueError(
                f"unknown perturbations {sorted(bad)}; choose from 'pose', 'object', 'distractor'"
            )
        self.perturbations = frozenset(perturbations)
        self.cameras = bool(cameras)
        self.point_cloud = bool(point_cloud)
        self.image_size = tuple(image_size)
        self.n_points = int(n_points)
        self.max_steps = int(max_steps or self.task.max_steps)
        self.substeps = int(substeps)
        self.render_mode = render_mode
        self.model = mujoco.MjModel.from_xml_string(
            R.scene_xml(self.task.world_xml(), timestep=POLICY_DT / self.substeps)
        )
        self.data = mujoco.MjData(self.model)
        self._index_model()
        low, high = R.action_low_high()
        self.action_low, self.action_high = low.astype(np.float64), high.astype(np.float64)
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        spaces: dict[str, gym.Space] = {
            "observation.state": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        }
        h, w = self.image_size
        if self.cameras:
            for cam in ("head", "left_wrist", "right_wrist"):
                spaces[f"observation.images.{cam}"] = gym.spaces.Box(0, 255, (h, w, 3), np.uint8)
        if self.point_cloud:
            spaces["observation.point_cloud"] = gym.spaces.Box(
                -np.inf, np.inf, (self.n_points, 6), np.float32
            )
        self.observation_space = gym.spaces.Dict(spaces)
        self._renderer = None
        self._depth_renderer = None
        self.objects: dict[str, KObj] = {}
        self.supports: list[Support] = []

    # ------------------------------------------------------------------ model indexing
    def _index_model(self) -> None:
        m = self.model
        jq = lambda n: m.jnt_qposadr[m.joint(n).id]  # noqa: E731
        jv = lambda n: m.jnt_dofadr[m.joint(n).id]  # noqa: E731
        self.base_qadr = np.array([jq("base_x"), jq("base_y"), jq("base_yaw")])
        self.base_vadr = np.array([jv("base_x"), jv("base_y"), jv("base_yaw")])
        self.torso_qadr = np.array([jq(j) for j in R.TORSO_JOINTS])
        self.arm_qadr = {s: np.array([jq(f"{s[0]}_arm_{k}") for k in range(1, 7)]) for s in R.SIDES}
        self.arm_vadr = {s: np.array([jv(f"{s[0]}_arm_{k}") for k in range(1, 7)]) for s in R.SIDES}
        self.torso_vadr = np.array([jv(j) for j in R.TORSO_JOINTS])
        self.finger_qadr = {
            s: np.array([jq(f"{s[0]}_finger_a"), jq(f"{s[0]}_finger_b")]) for s in R.SIDES
        }
        act = lambda n: m.actuator(n).id  # noqa: E731
        self.act_base = np.array([act("base_x"), act("base_y"), act("base_yaw")])
        self.act_torso = np.array([act(j) for j in R.TORSO_JOINTS])
        self.act_arm = {s: np.array([act(f"{s[0]}_arm_{k}") for k in range(1, 7)]) for s in R.SIDES}
        self.act_finger = {
            s: np.array([act(f"{s[0]}_finger_a"), act(f"{s[0]}_finger_b")]) for s in R.SIDES
        }
        self.site_id = {s: m.site(f"{s}_grasp").id for s in R.SIDES}
        self.base_body = m.body("base").id

    def mocap_id(self, body: str) -> int:
        return int(self.model.body_mocapid[self.model.body(body).id])

    # ------------------------------------------------------------------ robot state helpers
    @property
    def base_pose(self) -> np.ndarray:
        return self.data.qpos[self.base_qadr].copy()

    def base_to_world(self, p_robot: np.ndarray) -> np.ndarray:
        x, y, yaw = self.base_pose
        return rot_z(yaw) @ np.asarray(p_robot) + np.array([x, y, 0.0])

    def world_to_base(self, p_world: np.ndarray) -> np.ndarray:
        x, y, yaw = self.base_pose
        return rot_z(yaw).T @ (np.asarray(p_world) - np.array([x, y, 0.0]))

    def site_pos(self, side: str) -> np.ndarray:
        return self.data.site_xpos[self.site_id[side]].copy()

    def site_mat(self, side: str) -> np.ndarray:
        return self.data.site_xmat[self.site_id[side]].reshape(3, 3).copy()

    def gripper_closure(self, side: str) -> float:
        q = self.data.qpos[self.finger_qadr[side]].mean()
        return float(1.0 - q / R.FINGER_OPEN)

    def holding(self, side: str) -> KObj | None:
        for o in self.objects.values():
            if o.held == side or (o.held == "both" and side in ("left", "right")):
                return o
        return None

    # ------------------------------------------------------------------ objects
    def add_object(self, name: str, pos, quat=(1, 0, 0, 0), **kw) -> KObj:
        obj = KObj(
            name=name,
            mocap_id=self.mocap_id(name),
            pos=np.array(pos, dtype=float),
            quat=np.array(quat, dtype=float),
            **kw,
        )
        self.objects[name] = obj
        return obj

    def place_support(self, name: str, xy, half, top: float) -> Support:
        """Put the box body `name` (its box_body of xy half extents `half`) with its top at
        `top` over `xy`, and register that top as a surface objects rest on."""
        self.place_body(name, [xy[0], xy[1], top])
        support = Support(name, np.array(xy), np.array(half), top)
        self.supports.append(support)
        return support

    def place_body(self, name: str, pos, quat=(1, 0, 0, 0)) -> None:
        mid = self.mocap_id(name)
        self.data.mocap_pos[mid] = pos
        self.data.mocap_quat[mid] = quat

    def sync_mocap(self) -> None:
        for o in self.objects.values():
            self.data.mocap_pos[o.mocap_id] = o.pos
            self.data.mocap_quat[o.mocap_id] = o.quat

    def grasp_distance(self, side: str, obj: KObj) -> float:
        sp = self.site_pos(side)
        Rm = obj.mat
        return min(float(np.linalg.norm(obj.pos + Rm @ g - sp)) for g in obj.grasp_local)

    def try_grasp(self, side: str, candidates: list[KObj]) -> KObj | None:
        """Assisted grasp at a gripper-closing event: attach the nearest candidate whose grasp
        point lies within its tolerance of the grasp site (firm) or within the loose tolerance
        (insecure: it slips after a short carry)."""
        if self.holding(side) is not None:
            return None
        best, best_d = None, np.inf
        for obj in candidates:
            if obj.held is not None:
                continue
            dist = self.grasp_distance(side, obj)
            if dist < best_d:
                best, best_d = obj, dist
        self.grasp_attempts[side] += 1
        self.last_grasp_distance = float(best_d)
        if best is None or best_d > best.loose_tol:
            return None
        self.attach(best, side, insecure=best_d > best.firm_tol)
        return best

    def attach(self, obj: KObj, side: str, insecure: bool = False) -> None:
        sp, sm = self.site_pos(side), self.site_mat(side)
        obj.held = side
        obj.rel_pos = sm.T @ (obj.pos - sp)
        obj.rel_quat = quat_mul(mat_to_quat(sm.T), obj.quat)
        obj.insecure = insecure
        obj.carried = 0.0
        obj.grasp_z = float(obj.pos[2])

    def detach(self, obj: KObj) -> None:
        obj.held = None
        obj.rel_pos = obj.rel_quat = None
        obj.insecure = False

    def _follow(self) -> None:
        for obj in self.objects.values():
            if obj.held in ("left", "right"):
                sp, sm = self.site_pos(obj.held), self.site_mat(obj.held)
                new = sp + sm @ obj.rel_pos
                obj.carried += float(np.linalg.norm(new - obj.pos))
                obj.pos = new
                obj.quat = quat_mul(mat_to_quat(sm), obj.rel_quat)
                if obj.pos[2] > obj.grasp_z + 0.03:
                    obj.ever_lifted = True
                if obj.insecure and obj.carried > 0.15:
                    side = obj.held
                    self.detach(obj)
                    self.task.on_slip(self, obj, side)

    def support_below(self, xy: np.ndarray, z: float, margin: float = 0.0) -> Support | None:
        best = None
        for s in self.supports:
            if s.contains(xy, margin) and s.top <= z + 0.03 and (best is None or s.top > best.top):
                best = s
        return best

    def drop_to_support(
        self, obj: KObj, bottom_offset: float = 0.0, lay_flat=None
    ) -> Support | None:
        """Let a released object fall onto the highest support below it (the floor otherwise).
        ``bottom_offset``: height of the object's centre above the surface it rests on.
        ``lay_flat``: optional callable(obj) fixing its resting orientation."""
        sup = self.support_below(obj.pos[:2], obj.pos[2] - bottom_offset)
        top = sup.top if sup is not None else 0.0
        self.last_drop_height = float(obj.pos[2] - bottom_offset - top)
        if lay_flat is not None:
            lay_flat(obj)
        obj.pos = np.array([obj.pos[0], obj.pos[1], top + bottom_offset])
        return sup

    # ------------------------------------------------------------------ stages
    def end_stage(self, score: float) -> None:
        """End the current stage with its rubric score. The stage index advances at once; the
        reward is emitted at this step, or at the next free one when several stages end in the
        same step (so every step carries at most one rubric reward, as in labelled data)."""
        if self.stage >= self.task.n_stages:
            return
        self.stage_scores[self.stage] = float(score)
        self._pending.append(float(score))
        self.stage += 1

    def fail(self, reason: str) -> None:
        """An irrecoverable failure: the episode terminates (after pending stage rewards)."""
        if self.failure is None:
            self.failure = reason

    @property
    def success(self) -> bool:
        return self.stage >= self.task.n_stages and self.task.is_success(self.stage_scores)

    def normalized_score(self) -> float:
        return float(sum(s for s in self.stage_scores if s is not None) / self.task.n_stages)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = np.random.default_rng(seed) if seed is not None else self.np_random
        self.rng = rng
        mujoco.mj_resetData(self.model, self.data)
        self.objects = {}
        self.supports = []
        self.t = 0
        self.stage = 0
        self.stage_scores: list[float | None] = [None] * self.task.n_stages
        self.stage_end_steps: list[int] = []
        self._pending: list[float] = []
        self._timed_out = False
        self.failure: str | None = None
        self.grasp_attempts = {"left": 0, "right": 0}
        self.last_drop_height = 0.0
        self._prev_grip = {"left": 0.0, "right": 0.0}
        # nominal pose, widened by the "pose" perturbation
        wide = "pose" in self.perturbations
        d = self.data
        xy_noise = 0.25 if wide else 0.05
        yaw_noise = 0.45 if wide else 0.1
        base = np.array(
            [
                rng.uniform(-xy_noise, xy_noise),
                rng.uniform(-xy_noise, xy_noise),
                rng.uniform(-yaw_noise, yaw_noise),
            ]
        )
        torso = R.TORSO_HOME + rng.uniform(-1, 1, 4) * (
            np.array([0.15, 0.15, 0.15, 0.3]) if wide else np.array([0.03, 0.03, 0.03, 0.05])
        )
        torso[1] = -torso[0] + (torso[1] - R.TORSO_HOME[1])
        d.qpos[self.base_qadr] = base
        d.qpos[self.torso_qadr] = np.clip(torso, R.TORSO_RANGE[:, 0], R.TORSO_RANGE[:, 1])
        for s in R.SIDES:
            arm = R.ARM_HOME[s] + rng.uniform(-1, 1, 6) * (0.1 if wide else 0.02)
            d.qpos[self.arm_qadr[s]] = np.clip(arm, R.ARM_RANGE[:, 0], R.ARM_RANGE[:, 1])
            d.qpos[self.finger_qadr[s]] = R.FINGER_OPEN
        d.ctrl[:] = 0.0
        d.ctrl[self.act_torso] = d.qpos[self.torso_qadr]
        for s in R.SIDES:
            d.ctrl[self.act_arm[s]] = d.qpos[self.arm_qadr[s]]
            d.ctrl[self.act_finger[s]] = R.FINGER_OPEN
        self.start_pose = base.copy()
        self.task.reset(self, rng)
        self._apply_background(rng)
        self.sync_mocap()
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), self._info()

    def _apply_background(self, rng: np.random.Generator) -> None:
        m = self.model
        if not hasattr(self, "_rgba0"):
            self._rgba0 = m.geom_rgba.copy()
        m.geom_rgba[:] = self._rgba0
        distract = "distractor" in self.perturbations
        for k in range(4):
            name = f"distractor_{k}"
            try:
                mid = self.mocap_id(name)
            except KeyError:
                continue
            if distract and self.supports:
                sup = self.supports[rng.integers(len(self.supports))]
                xy = sup.center + rng.uniform(-1, 1, 2) * sup.half * 0.9
                self.data.mocap_pos[mid] = [xy[0], xy[1], sup.top + 0.04]
                gid = m.body_geomadr[m.body(name).id]
                m.geom_rgba[gid, :3] = rng.uniform(0, 1, 3)
            else:
                self.data.mocap_pos[mid] = [0, 0, -5.0]
        if distract:
            floor = m.geom("floor").id
            m.geom_rgba[floor, :3] = rng.uniform(0.3, 0.95, 3)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.size != R.ACTION_DIM:
            raise ValueError(
                f"WB-Sim actions have {R.ACTION_DIM} values (base 3, torso 4, left arm 6 + "
                f"gripper, right arm 6 + gripper); got shape {a.shape}"
            )
        a = np.clip(a.reshape(R.ACTION_DIM), self.action_low, self.action_high)
        d = self.data
        yaw = d.qpos[self.base_qadr[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        d.ctrl[self.act_base] = (c * a[0] - s * a[1], s * a[0] + c * a[1], a[2])
        d.ctrl[self.act_torso] = a[R.TORSO]
        for side in R.SIDES:
            d.ctrl[self.act_arm[side]] = a[R.ARM_SLICE[side]]
            d.ctrl[self.act_finger[side]] = R.FINGER_OPEN * (1.0 - a[R.GRIPPER_INDEX[side]])
        mujoco.mj_step(self.model, d, nstep=self.substeps)
        n = self.task.n_stages
        if self.stage < n and self.failure is None:
            for side in R.SIDES:
                g = a[R.GRIPPER_INDEX[side]]
                if self._prev_grip[side] < 0.5 <= g:
                    self.task.on_close(self, side)
                elif self._prev_grip[side] >= 0.5 > g:
                    self.task.on_open(self, side)
                self._prev_grip[side] = g
            self._follow()
            self.task.update(self)
        self.t += 1
        ending = self.failure is not None or self.t >= self.max_steps
        if ending and not self._pending and self.stage < n:
            # the episode ends inside a stage: that stage ends with its partial score, the
            # stages never reached score 0 (and have no end frame)
            self._timed_out = self.failure is None
            score = float(self.task.partial_score(self))
            self.stage_scores[self.stage] = score
            self._pending.append(score)
            for k in range(self.stage + 1, n):
                self.stage_scores[k] = 0.0
            self.stage = n
        if self._pending:
            reward = self._pending.pop(0)
            self.stage_end_steps.append(self.t - 1)
        else:
            reward = STEP_PENALTY
        finished = self.stage >= n and not self._pending
        terminated = finished and not self._timed_out
        truncated = finished and self._timed_out
        self.sync_mocap()
        return self._obs(), reward, terminated, truncated, self._info()

    # ------------------------------------------------------------------ observation
    def _state(self) -> np.ndarray:
        d = self.data
        st = np.zeros(STATE_DIM, dtype=np.float32)
        x, y, yaw = self.base_pose
        x0, y0, yaw0 = self.start_pose
        rel = rot_z(yaw0).T @ np.array([x - x0, y - y0, 0.0])
        st[0:3] = (rel[0], rel[1], (yaw - yaw0 + math.pi) % (2 * math.pi) - math.pi)
        st[3:7] = d.qpos[self.torso_qadr]
        st[7:13] = d.qpos[self.arm_qadr["left"]]
        st[13] = self.gripper_closure("left")
        st[14:20] = d.qpos[self.arm_qadr["right"]]
        st[20] = self.gripper_closure("right")
        v = d.qvel[self.base_vadr]
        vr = rot_z(yaw).T @ np.array([v[0], v[1], 0.0])
        st[21:24] = (vr[0], vr[1], v[2])
        st[24] = self.holding("left") is not None
        st[25] = self.holding("right") is not None
        pts = self.task.task_points(self)[:N_TASK_POINTS]
        for k, p in enumerate(pts):
            st[26 + 3 * k : 29 + 3 * k] = self.world_to_base(p)
        ax = self.task.object_axis(self)
        st[38:41] = rot_z(yaw).T @ ax
        sc = self.task.task_scalars(self)[:N_TASK_SCALARS]
        st[41 : 41 + len(sc)] = sc
        st[45 + TASK_NAMES.index(self.task.name)] = 1.0
        return st

    def _obs(self) -> dict[str, np.ndarray]:
        obs = {"observation.state": self._state()}
        if self.cameras or self.point_cloud:
            obs.update(self._render_cameras())
        return obs

    def _info(self) -> dict[str, Any]:
        return {
            "stage": int(self.stage),
            "stage_scores": [0.0 if s is None else float(s) for s in self.stage_scores],
            "stages_done": int(sum(s is not None for s in self.stage_scores)),
            "success": bool(self.success),
            "score": self.normalized_score(),
            "failure": self.failure,
            "stage_end_steps": list(self.stage_end_steps),
        }

    # ------------------------------------------------------------------ cameras
    def _render_cameras(self) -> dict[str, np.ndarray]:
        h, w = self.image_size
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, h, w)
            self._scene_opt = mujoco.MjvOption()
            if self.point_cloud:
                self._depth_renderer = mujoco.Renderer(self.model, h, w)
                self._depth_renderer.enable_depth_rendering()
        out: dict[str, np.ndarray] = {}
        for cam in ("head", "left_wrist", "right_wrist"):
            if not self.cameras and cam != "head":
                continue
            self._renderer.update_scene(self.data, camera=cam, scene_option=self._scene_opt)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            rgb = self._renderer.render()
            if self.cameras:
                out[f"observation.images.{cam}"] = rgb.copy()
            if cam == "head" and self.point_cloud:
                self._depth_renderer.update_scene(self.data, camera=cam)
                depth = self._depth_renderer.render()
                out["observation.point_cloud"] = self._depth_to_cloud(depth, rgb, cam)
        return out

    def _depth_to_cloud(self, depth: np.ndarray, rgb: np.ndarray, cam: str) -> np.ndarray:
        h, w = depth.shape
        cid = self.model.camera(cam).id
        fovy = math.radians(self.model.cam_fovy[cid])
        f = 0.5 * h / math.tan(fovy / 2)
        if not hasattr(self, "_pix"):
            u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            self._pix = ((u - w / 2) / f, -(v - h / 2) / f)
        px, py = self._pix
        valid = depth.reshape(-1) < 8.0
        pts_cam = np.stack([px * depth, py * depth, -depth], -1).reshape(-1, 3)[valid]
        cols = rgb.reshape(-1, 3)[valid].astype(np.float32) / 255.0
        cam_pos = self.data.cam_xpos[cid]
        cam_mat = self.data.cam_xmat[cid].reshape(3, 3)
        world = pts_cam @ cam_mat.T + cam_pos
        x, y, yaw = self.base_pose
        robot = (world - np.array([x, y, 0.0])) @ rot_z(yaw)
        n = len(robot)
        out = np.zeros((self.n_points, 6), dtype=np.float32)
        if n:
            idx = self.rng.choice(n, self.n_points, replace=n < self.n_points)
            out[:, :3] = robot[idx]
            out[:, 3:] = cols[idx]
        return out

    def render(self):
        h, w = self.image_size
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, h, w)
            self._scene_opt = mujoco.MjvOption()
        self._renderer.update_scene(self.data, camera="head", scene_option=self._scene_opt)
        return self._renderer.render()

    def close(self):
        for r in (self._renderer, self._depth_renderer):
            if r is not None:
                r.close()
        self._renderer = self._depth_renderer = None
