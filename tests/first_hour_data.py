"""A user's own robot dataset, made the way a LeRobot user makes one: LeRobot's own
`LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize`, with none of hvd-adapters'
extras. Not an R1: state 10, action 7 (a 3-dof base and a 4-dof arm), 6 episodes of 30 frames,
`next.reward` (-0.001 a step, 1 on the last frame of a success) and `next.done` (on that frame),
and no `source` column, so the expert episodes are named with `--expert-episodes`.
(tests/test_first_hour.py and tests/test_docs.py run on it.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np

STATE_DIM, ACTION_DIM = 10, 7
EPISODES, FRAMES = 6, 30
SUCCEEDED = (0, 1, 2, 4)  # episodes ending in success (0 and 1 are the expert demos)
TASK = "put the cup on the shelf"


def make_user_dataset(root: str | Path, seed: int = 0) -> Path:
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()
    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id="me/my_robot", fps=10, features=features,
                                    root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for episode in range(EPISODES):
        goal = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
        q = np.zeros(ACTION_DIM, np.float32)
        for t in range(FRAMES):
            action = (q + 0.2 * (goal - q) + rng.normal(0, 0.05, ACTION_DIM)).astype(np.float32)
            last_success = t == FRAMES - 1 and episode in SUCCEEDED
            dataset.add_frame({
                "observation.state": np.concatenate([q, goal[:STATE_DIM - ACTION_DIM]]),
                "action": action,
                "next.reward": np.array([1.0 if last_success else -0.001], np.float32),
                "next.done": np.array([last_success]),
                "task": TASK,
            })
            q = action
        dataset.save_episode()
    dataset.finalize()
    return Path(root)
