"""The five WB-Sim tasks reset and step under every perturbation; observation and info shapes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import hvd_adapters.sim as wbsim
from hvd_adapters.sim import robot as R
from hvd_adapters.sim.env import STATE_DIM, STEP_PENALTY, TASK_NAMES, WBSimEnv

PERTURBATIONS = [(), ("pose",), ("object",), ("distractor",), ("pose", "object", "distractor")]


def test_all_five_tasks_registered():
    assert sorted(wbsim.ENV_IDS) == sorted(TASK_NAMES)
    env = gym.make("WBSim/PenInsert-v0")
    obs, info = env.reset(seed=0)
    assert obs["observation.state"].shape == (STATE_DIM,)
    env.close()


def test_action_layout_matches_r1_21dof():
    from hvd_adapters.hierarchy import PRESETS

    h = PRESETS["r1_21dof"]
    assert h.validate(R.ACTION_DIM) is not None
    low, high = R.action_low_high()
    assert low.shape == (21,) and np.all(low < high)
    assert (R.BASE, R.TORSO) == (slice(0, 3), slice(3, 7))
    assert (R.LEFT_ARM, R.LEFT_GRIPPER, R.RIGHT_ARM, R.RIGHT_GRIPPER) == (
        slice(7, 13),
        13,
        slice(14, 20),
        20,
    )


@pytest.mark.parametrize("task", TASK_NAMES)
@pytest.mark.parametrize("perturbations", PERTURBATIONS)
def test_task_resets_and_steps_under_perturbation(task, perturbations):
    env = WBSimEnv(task, perturbations=perturbations)
    obs, info = env.reset(seed=3)
    st = obs["observation.state"]
    assert st.dtype == np.float32 and st.shape == (STATE_DIM,) and np.all(np.isfinite(st))
    assert st[45 + TASK_NAMES.index(task)] == 1.0
    assert info["stage"] == 0 and len(info["stage_scores"]) == env.task.n_stages
    rng = np.random.default_rng(0)
    low, high = env.action_low, env.action_high
    for _ in range(5):
        a = rng.uniform(low, high).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        assert np.all(np.isfinite(obs["observation.state"]))
        assert r == STEP_PENALTY or info["stages_done"] > 0
        assert 0.0 <= info["score"] <= 1.0
    env.close()


def test_perturbations_change_the_layout():
    a = WBSimEnv("PenInsert")
    b = WBSimEnv("PenInsert", perturbations=("object",))
    pa = [a.reset(seed=s)[0]["observation.state"][26:29] for s in range(8)]
    pb = [b.reset(seed=s)[0]["observation.state"][26:29] for s in range(8)]
    assert np.ptp(np.array(pb)[:, 1]) > np.ptp(np.array(pa)[:, 1])
    with pytest.raises(ValueError, match="unknown perturbations"):
        WBSimEnv("PenInsert", perturbations=("lighting",))


def test_same_seed_same_episode():
    env = WBSimEnv("CupUpright", perturbations=("pose", "object"))
    s1 = env.reset(seed=11)[0]["observation.state"]
    s2 = env.reset(seed=11)[0]["observation.state"]
    np.testing.assert_array_equal(s1, s2)


def test_truncation_at_time_limit_scores_unfinished_stage():
    env = WBSimEnv("WipeBoard", max_steps=4)
    env.reset(seed=0)
    hold = np.zeros(21, np.float32)
    hold[R.TORSO] = env.data.qpos[env.torso_qadr]
    for _ in range(4):
        _, r, term, trunc, info = env.step(hold)
    assert trunc and not term
    assert info["stages_done"] == 3 and info["stage_scores"] == [0.0, 0.0, 0.0]
    assert r == 0.0  # the unfinished stage ends at the last step with its (zero) score


def test_cameras_and_point_cloud():
    env = WBSimEnv("PenInsert", cameras=True, point_cloud=True, image_size=(48, 64), n_points=256)
    obs, _ = env.reset(seed=0)
    for cam in ("head", "left_wrist", "right_wrist"):
        img = obs[f"observation.images.{cam}"]
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 0
    pc = obs["observation.point_cloud"]
    assert pc.shape == (256, 6) and pc.dtype == np.float32
    assert np.all(pc[:, 3:] >= 0) and np.all(pc[:, 3:] <= 1)
    # points are in the robot frame: in front of the robot, below the head
    assert np.median(pc[:, 0]) > 0 and pc[:, 2].max() < 2.0
    env.close()


def test_wrong_action_size_is_a_clear_error():
    env = WBSimEnv("PenInsert")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="21 values"):
        env.step(np.zeros(23))
