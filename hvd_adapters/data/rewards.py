"""Reward labelling from subtask annotations (paper Sec. 4.1, App. B.7; ARCHITECTURE.md "Data").

Each subtask (stage) ends at an annotated frame with a rubric score of 0, 0.5 or 1; that frame's
reward is the score and every other step costs -0.001.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

STEP_PENALTY = -0.001
RUBRIC_SCORES = (0.0, 0.5, 1.0)


def label_rewards(
    episode_length: int,
    stage_end_frames: Sequence[int],
    stage_scores: Sequence[float],
    step_penalty: float = STEP_PENALTY,
) -> np.ndarray:
    """Per-step rewards float32 [episode_length] for one episode."""
    if len(stage_end_frames) != len(stage_scores):
        raise ValueError(
            f"{len(stage_end_frames)} stage end frames but {len(stage_scores)} scores; "
            "give one score per annotated stage"
        )
    rewards = np.full(episode_length, step_penalty, dtype=np.float32)
    previous = -1
    for frame, score in zip(stage_end_frames, stage_scores, strict=True):
        if not 0 <= frame < episode_length:
            raise ValueError(
                f"stage end frame {frame} is outside the episode (0..{episode_length - 1})"
            )
        if frame <= previous:
            raise ValueError(f"stage end frames must increase; got {list(stage_end_frames)}")
        if score not in RUBRIC_SCORES:
            raise ValueError(f"stage score {score} is not a rubric score {RUBRIC_SCORES}")
        rewards[frame] = score
        previous = frame
    return rewards
