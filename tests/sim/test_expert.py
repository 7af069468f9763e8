"""The scripted whole-body expert succeeds on >= 90 % of seeds of every task."""

from __future__ import annotations

import numpy as np
import pytest

from hvd_adapters.sim.dataset import rollout_episode
from hvd_adapters.sim.env import TASK_NAMES, WBSimEnv
from hvd_adapters.sim.expert import ScriptedExpert


def _success_rate(task, seeds, perturbations):
    env = WBSimEnv(task, perturbations=perturbations)
    return np.mean([rollout_episode(env, ScriptedExpert(s), s, source=0)["success"] for s in seeds])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_succeeds_on_a_few_seeds(task):
    assert _success_rate(task, [101, 102], ("pose", "object", "distractor")) == 1.0


@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
@pytest.mark.parametrize("perturbations", [(), ("pose", "object", "distractor")])
def test_expert_meets_its_success_bar(task, perturbations):
    assert _success_rate(task, range(1000, 1040), perturbations) >= 0.9


def test_expert_episode_rewards_follow_the_rubric_scheme():
    env = WBSimEnv("TrashDispose")
    ep = rollout_episode(env, ScriptedExpert(0), 0, source=0)
    assert ep["success"] and ep["done"][-1] and not ep["done"][:-1].any()
    ends = ep["stage_end_steps"]
    assert len(ends) == 4
    np.testing.assert_allclose(ep["reward"][ends], ep["stage_scores"])
    others = np.setdiff1d(np.arange(ep["length"]), ends)
    np.testing.assert_allclose(ep["reward"][others], -0.001)
    # the stage label advances exactly after each stage end
    for k, e in enumerate(ends[:-1]):
        assert ep["stage"][e] == k and ep["stage"][e + 1] == k + 1


@pytest.mark.parametrize("task", TASK_NAMES)
def test_env_rewards_equal_the_labelling_of_the_stage_annotations(task):
    """The env's rewards are exactly what labelling the stage ends would give (one rubric
    reward per step at most, strictly increasing stage end frames)."""
    from hvd_adapters.data.rewards import label_rewards
    from hvd_adapters.sim.expert import ImperfectTeleop, StandInRolloutPolicy

    env = WBSimEnv(task, perturbations=("pose", "object"))
    for k, cls in enumerate((ScriptedExpert, ImperfectTeleop, StandInRolloutPolicy)):
        ep = rollout_episode(env, cls(k), 50 + k, source=k)
        ends = ep["stage_end_steps"]
        expected = label_rewards(ep["length"], ends, ep["stage_scores"][: len(ends)])
        np.testing.assert_allclose(ep["reward"], expected, atol=1e-7)
        assert not ep["done"][:-1].any()


def test_two_stages_ending_in_one_step_are_rewarded_on_consecutive_steps():
    import mujoco

    from hvd_adapters.sim import robot as R

    env = WBSimEnv("WipeBoard")
    env.reset(seed=2)
    task, er = env.task, env.objects["eraser"]
    env.data.qpos[env.base_qadr] = [task.front - 0.7, task.board[1], 0.0]
    mujoco.mj_forward(env.model, env.data)
    hold = np.zeros(21, np.float32)
    hold[R.TORSO] = env.data.qpos[env.torso_qadr]
    for s in R.SIDES:
        hold[R.ARM_SLICE[s]] = env.data.qpos[env.arm_qadr[s]]
    env.attach(er, "right")
    _, r0, *_ = env.step(hold)  # stage 1 ends: firm grasp at the board
    task.erased[:3] = True
    env.detach(er)
    er.pos = task.slot + [0.0, 0.0, task.ER_HALF[2] + 0.005]
    er.quat = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    task.on_release(env, er, "right")  # ends stage 2 (half wiped) and stage 3 (in the slot)
    _, r1, t1, _, _ = env.step(hold)
    _, r2, t2, _, info = env.step(hold)
    assert (r0, r1, r2) == (1.0, 0.5, 1.0) and not t1 and t2
    assert info["stage_end_steps"] == [0, 1, 2]
