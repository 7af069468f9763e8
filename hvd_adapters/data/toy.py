"""A small whole-body reaching dataset that the project makes itself (tests, quick demos).

A kinematic 21-dof robot (base 3, torso 4, arms 14, the `r1_21dof` layout) starts near its home
pose and must bring every part to one of a few goal poses, named in the state; success is every
part's mean joint error below TOLERANCE. Three sources, as in WB-50: a proportional expert,
imperfect teleoperation that gets one body part wrong (a biased or hesitant part, corrected late
or never), and noisy policy rollouts. Reward follows the paper's scheme: 1 at the frame the
single stage ends in success, -0.001 on every other step. Written with LeRobot's own
`LeRobotDataset.create`, atomically (a temp folder renamed at the end).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from hvd_adapters.data.rewards import STEP_PENALTY
from hvd_adapters.folders import mark_folder, refuse_overwrite
from hvd_adapters.hierarchy import PRESETS

ACTION_DIM = 21
STATE_DIM = 42  # joint positions (21) + goal configuration (21)
MAX_STEPS = 40
MAX_DELTA = 0.15  # joint motion per step
TOLERANCE = 0.1  # per body part: mean |q - goal| over the part's joints
TASK = "bring every body part to its goal pose"
# A few fixed goal poses (the same on every machine), so a small dataset covers the task.
GOALS = np.random.default_rng(1234).uniform(-0.9, 0.9, (4, ACTION_DIM)).astype(np.float32)
PARTS = [list(level.dims) for level in PRESETS["r1_21dof"].levels]


def _start(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    q = rng.uniform(-0.3, 0.3, ACTION_DIM).astype(np.float32)
    goal = GOALS[rng.integers(len(GOALS))] + rng.uniform(-0.05, 0.05, ACTION_DIM)
    return q, goal.astype(np.float32)


def _reached(q: np.ndarray, goal: np.ndarray) -> bool:
    return all(float(np.abs(q[p] - goal[p]).mean()) < TOLERANCE for p in PARTS)


def _move(q: np.ndarray, action: np.ndarray) -> np.ndarray:
    return (q + np.clip(action - q, -MAX_DELTA, MAX_DELTA)).astype(np.float32)


def _rollout(rng: np.random.Generator, source: int, min_frames: int = 0
             ) -> dict[str, np.ndarray]:
    """One episode; at least `min_frames` long: the robot first holds still at its start pose
    for as many frames as it lacks (no random draw, so the rest is the same episode)."""
    q, goal = _start(rng)
    bad_part = PARTS[rng.integers(len(PARTS))] if source == 1 else ()
    bias = rng.normal(0, 0.5, ACTION_DIM).astype(np.float32)
    fix_at = rng.integers(10, 60) if source == 1 else 0  # late or never corrected
    noise = np.zeros(ACTION_DIM, np.float32)
    states, actions, rewards, dones = [], [], [], []
    for t in range(MAX_STEPS):
        states.append(np.concatenate([q, goal]))
        action = q + np.clip(goal - q, -MAX_DELTA, MAX_DELTA)
        if source == 1 and t < fix_at:
            part = list(bad_part)
            action[part] = q[part] + np.clip(goal[part] + bias[part] - q[part],
                                             -MAX_DELTA, MAX_DELTA)
        elif source == 2:
            noise = 0.8 * noise + rng.normal(0, 0.02, ACTION_DIM).astype(np.float32)
            action = action + noise
        action = action.astype(np.float32)
        q = _move(q, action)
        actions.append(action)
        success = _reached(q, goal)
        rewards.append(1.0 if success else STEP_PENALTY)
        dones.append(success)
        if success:
            break
    hold = max(0, min_frames - len(actions))
    start = states[0]
    return {"state": np.stack([start] * hold + states),
            "action": np.stack([start[:ACTION_DIM]] * hold + actions),
            "reward": np.asarray([STEP_PENALTY] * hold + rewards, np.float32),
            "done": np.asarray([False] * hold + dones)}


IMAGE_SIZE = 32
CLOUD_POINTS = 64


def render_observations(state: np.ndarray) -> dict[str, np.ndarray]:
    """A camera image and a point cloud that show the state (for image / point-cloud policies):
    the image draws each joint's position (red) and goal (green) as a bar; the cloud puts one
    cluster per body part at its goal's first three coordinates (xyz, rgb by part)."""
    q, goal = state[:ACTION_DIM], state[ACTION_DIM:]
    image = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    for j in range(ACTION_DIM):
        for channel, value in ((0, q[j]), (1, goal[j])):
            height = int(np.clip((value + 1) / 2, 0, 1) * (IMAGE_SIZE - 1))
            image[IMAGE_SIZE - 1 - height:, j + 5, channel] = 255
    points = np.zeros((CLOUD_POINTS, 6), np.float32)
    offsets = np.random.default_rng(0).normal(0, 0.02, (CLOUD_POINTS, 3)).astype(np.float32)
    for i in range(CLOUD_POINTS):
        part = PARTS[i % len(PARTS)]
        points[i, :3] = goal[part[:3]] if len(part) >= 3 else goal[:3]
        points[i, :3] += offsets[i]
        points[i, 3 + i % 3] = 1.0
    return {"observation.images.head": image, "observation.point_cloud": points}


def make_toy_dataset(
    root: str | Path, episodes: tuple[int, int, int] = (12, 6, 12), seed: int = 0,
    overwrite: bool = False, images: bool = False, point_cloud: bool = False,
    tasks: tuple[str, ...] = (TASK,), min_frames: int = 0,
) -> Path:
    """Write (expert, imperfect, rollout) episodes as a LeRobotDataset v3 at `root`, with a
    head-camera image and/or a point cloud per frame when asked. With several `tasks`, the
    episodes of each source take them in turn (a multi-task dataset; the dynamics are one).
    `min_frames`: every episode at least this long (see _rollout), e.g. one chunk of the
    default critic_chunk_size, so that no episode is skipped as shorter than a chunk."""
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True or choose another folder")
    if overwrite:
        refuse_overwrite(root, "dataset")  # only a dataset folder the project made is replaced
    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "source": {"dtype": "int64", "shape": (1,), "names": None},
        "stage": {"dtype": "int64", "shape": (1,), "names": None},
    }
    if images:
        features["observation.images.head"] = {
            "dtype": "image", "shape": (IMAGE_SIZE, IMAGE_SIZE, 3),
            "names": ["height", "width", "channels"]}
    if point_cloud:
        features["observation.point_cloud"] = {"dtype": "float32", "shape": (CLOUD_POINTS, 6),
                                               "names": None}
    rng = np.random.default_rng(seed)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
    try:
        staging = tmp / "dataset"
        ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=10, features=features,
                                   root=staging, use_videos=False)
        for source, count in enumerate(episodes):
            for i in range(count):
                ep = _rollout(rng, source, min_frames)
                for t in range(len(ep["action"])):
                    frame = {
                        "observation.state": ep["state"][t], "action": ep["action"][t],
                        "next.reward": ep["reward"][t:t + 1], "next.done": ep["done"][t:t + 1],
                        "source": np.array([source]), "stage": np.array([0]),
                        "task": tasks[i % len(tasks)],
                    }
                    if images or point_cloud:
                        extra = render_observations(ep["state"][t])
                        frame.update({k: v for k, v in extra.items() if k in features})
                    ds.add_frame(frame)
                ds.save_episode()
        ds.finalize()
        mark_folder(staging, "dataset", "hvd_adapters.data.toy.make_toy_dataset")
        if root.exists():
            shutil.rmtree(root)
        staging.rename(root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root

