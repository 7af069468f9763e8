"""A small whole-body reaching dataset that the project makes itself (tests, quick demos).

A kinematic 21-dof robot (base 3, torso 4, arms 14, the `r1_21dof` layout) must bring every part
to a goal configuration given in the state. Three sources, as in WB-50: a proportional expert,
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
from hvd_adapters.hierarchy import PRESETS

ACTION_DIM = 21
STATE_DIM = 42  # joint positions (21) + goal configuration (21)
MAX_STEPS = 40
MAX_DELTA = 0.15  # joint motion per step
TOLERANCE = 0.08
TASK = "bring every body part to its goal pose"


def _rollout(rng: np.random.Generator, source: int) -> dict[str, np.ndarray]:
    q = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
    goal = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
    levels = PRESETS["r1_21dof"].levels
    bad_part = levels[rng.integers(len(levels))].dims if source == 1 else ()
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
        q = (q + np.clip(action - q, -MAX_DELTA, MAX_DELTA)).astype(np.float32)
        actions.append(action)
        success = bool(np.abs(q - goal).max() < TOLERANCE)
        rewards.append(1.0 if success else STEP_PENALTY)
        dones.append(success)
        if success:
            break
    return {"state": np.stack(states), "action": np.stack(actions),
            "reward": np.asarray(rewards, np.float32), "done": np.asarray(dones)}


def make_toy_dataset(
    root: str | Path, episodes: tuple[int, int, int] = (12, 6, 12), seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Write (expert, imperfect, rollout) episodes as a LeRobotDataset v3 at `root`."""
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True or choose another folder")
    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "source": {"dtype": "int64", "shape": (1,), "names": None},
        "stage": {"dtype": "int64", "shape": (1,), "names": None},
    }
    rng = np.random.default_rng(seed)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
    try:
        staging = tmp / "dataset"
        ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=10, features=features,
                                   root=staging, use_videos=False)
        for source, count in enumerate(episodes):
            for _ in range(count):
                ep = _rollout(rng, source)
                for t in range(len(ep["action"])):
                    ds.add_frame({
                        "observation.state": ep["state"][t], "action": ep["action"][t],
                        "next.reward": ep["reward"][t:t + 1], "next.done": ep["done"][t:t + 1],
                        "source": np.array([source]), "stage": np.array([0]), "task": TASK,
                    })
                ds.save_episode()
        ds.finalize()
        if root.exists():
            shutil.rmtree(root)
        staging.rename(root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root
