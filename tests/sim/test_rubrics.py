"""Rubric scores for hand-made episodes: success, partial and failure of every stage kind."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from hvd_adapters.sim import robot as R
from hvd_adapters.sim.env import WBSimEnv
from hvd_adapters.sim.scene import yaw_quat


def _hold(env: WBSimEnv) -> np.ndarray:
    a = np.zeros(21, np.float32)
    a[R.TORSO] = env.data.qpos[env.torso_qadr]
    for s in R.SIDES:
        a[R.ARM_SLICE[s]] = env.data.qpos[env.arm_qadr[s]]
    return a


def _run_out(env: WBSimEnv):
    a = _hold(env)
    while True:
        _, r, term, trunc, info = env.step(a)
        if term or trunc:
            return r, term, trunc, info


def _pen_env(max_steps=3):
    env = WBSimEnv("PenInsert", max_steps=max_steps)
    env.reset(seed=0)
    return env, env.task, env.objects["pen"]


def test_pen_inserted_scores_one_and_terminates():
    env, task, pen = _pen_env()
    pen.ever_lifted = True
    pen.pos = task.holder + [0, 0, task.HOLDER_H - 0.03 + task.PEN_HALF]
    pen.quat = np.array([1.0, 0, 0, 0])
    task.on_release(env, pen, "right")
    r, term, trunc, info = _run_out(env)
    assert term and not trunc and r == 1.0
    assert info["stage_scores"] == [1.0] and info["success"] and info["score"] == 1.0


def test_pen_grasped_but_dropped_beside_the_holder_scores_half():
    env, task, pen = _pen_env()
    pen.ever_lifted = True
    pen.pos = task.holder + [0.0, 0.08, 0.3]
    pen.quat = np.array([1.0, 0, 0, 0])
    task.on_release(env, pen, "right")
    assert not task.inserted and abs(pen.pos[2] - (task.TABLE_TOP + task.PEN_R)) < 1e-9
    r, term, trunc, info = _run_out(env)
    assert trunc and r == 0.5 and info["stage_scores"] == [0.5] and not info["success"]


def test_pen_never_grasped_scores_zero():
    env, _, _ = _pen_env()
    r, term, trunc, info = _run_out(env)
    assert trunc and r == 0.0 and info["stage_scores"] == [0.0]


def test_pen_dropped_off_the_table_is_an_irrecoverable_failure():
    env, task, pen = _pen_env(max_steps=50)
    pen.ever_lifted = True
    pen.pos = np.array([0.3, -1.5, 0.9])
    task.on_release(env, pen, "right")
    r, term, trunc, info = _run_out(env)
    assert term and info["failure"] == "pen fell to the floor" and info["stage_scores"] == [0.5]


def test_pen_lowered_onto_the_rim_is_knocked_out_of_the_gripper():
    env, task, pen = _pen_env()
    env.attach(pen, "right")
    env.step(_hold(env))
    assert pen.held == "right"
    # put the holder so that the held pen's lower end sits on its rim
    bottom = task._pen_bottom(pen)
    task.holder = np.array([bottom[0] + task.HOLDER_R, bottom[1], bottom[2] - task.HOLDER_H + 0.01])
    env.step(_hold(env))
    assert pen.held is None and not task.inserted


@pytest.mark.parametrize(
    ("tilt_deg", "on_coaster", "expected"), [(0, True, 1.0), (0, False, 0.5), (60, True, 0.5)]
)
def test_cup_rubric(tilt_deg, on_coaster, expected):
    env = WBSimEnv("CupUpright", max_steps=3)
    env.reset(seed=1)
    task, cup = env.task, env.objects["cup"]
    cup.ever_lifted = True
    xy = task.coaster[:2] if on_coaster else task.coaster[:2] + [0.0, 0.15]
    t = math.radians(tilt_deg)
    cup.quat = np.array([math.cos(t / 2), math.sin(t / 2), 0, 0])
    cup.pos = np.array([*xy, task.TABLE_TOP + 0.01 + task.CUP_HALF])
    task.on_release(env, cup, "right")
    r, term, trunc, info = _run_out(env)
    assert info["stage_scores"] == [expected] and r == expected
    assert info["success"] == (expected == 1.0)


def _wipe_env():
    env = WBSimEnv("WipeBoard", max_steps=6)
    env.reset(seed=2)
    env.data.qpos[env.base_qadr] = [env.task.front - 0.7, env.task.board[1], 0.0]
    mujoco.mj_forward(env.model, env.data)
    return env, env.task, env.objects["eraser"]


def test_wipe_board_full_marks():
    env, task, er = _wipe_env()
    env.attach(er, "right")
    _, r, *_ = env.step(_hold(env))
    assert env.stage_scores[0] == 1.0 and r == 1.0
    task.erased[:] = True
    _, r, *_ = env.step(_hold(env))
    assert env.stage_scores[1] == 1.0 and r == 1.0
    env.detach(er)
    er.pos = task.slot + [0.005, 0.01, task.ER_HALF[2] + 0.01]
    er.quat = yaw_quat(math.pi / 2)
    task.on_release(env, er, "right")
    _, r, term, trunc, info = env.step(_hold(env))
    assert info["stage_scores"] == [1.0, 1.0, 1.0] and term and info["success"]


def test_wipe_board_partial_marks():
    env, task, er = _wipe_env()
    env.attach(er, "right", insecure=True)  # unstable grasp
    env.step(_hold(env))
    assert env.stage_scores[0] == 0.5
    task.erased[:2] = True
    env.detach(er)
    er.pos = task.slot + [0.0, 0.08, 0.1]  # dropped near the slot, not in it
    task.on_release(env, er, "right")
    assert env.stage_scores[1] == 0.5 and env.stage_scores[2] == 0.5


def test_wipe_board_failure_never_reaches_the_board():
    env = WBSimEnv("WipeBoard", max_steps=3)
    env.reset(seed=2)
    r, term, trunc, info = _run_out(env)
    assert trunc and info["stage_scores"] == [0.0, 0.0, 0.0]


def test_wipe_pressing_too_hard_tilts_the_board():
    env, task, er = _wipe_env()
    env.attach(er, "right")
    er.rel_pos = np.zeros(3)
    task.tilted = True
    task.erased[:] = True
    env.step(_hold(env))
    env.step(_hold(env))
    assert env.stage_scores[:2] == [1.0, 0.5]


@pytest.mark.parametrize(
    ("offset", "expected"), [((0, 0), 1.0), ((0.0, 0.1), 0.5), ((0.4, 0.4), 0.0)]
)
def test_basket_approach_rubric(offset, expected):
    env = WBSimEnv("BasketCarry")
    env.reset(seed=0)
    task, b = env.task, env.objects["basket"]
    yaw = task._basket_yaw(b)
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-fwd[1], fwd[0]])
    xy = b.pos[:2] - task.APPROACH * fwd + offset[0] * fwd + offset[1] * left
    env.data.qpos[env.base_qadr] = [xy[0], xy[1], yaw]
    mujoco.mj_forward(env.model, env.data)
    task.on_close(env, "left")
    assert env.stage_scores[0] == expected


@pytest.mark.parametrize(
    ("dxy", "lid_open", "expected"),
    [(0.0, True, 1.0), (0.09, True, 0.5), (0.0, False, 0.0), (0.4, True, 0.0)],
)
def test_trash_dispose_rubric(dxy, lid_open, expected):
    env = WBSimEnv("TrashDispose")
    env.reset(seed=0)
    task, towel = env.task, env.objects["towel"]
    env.stage = 2
    env.stage_scores[:2] = [1.0, 1.0]
    if lid_open:
        task.state, task.angle = "open", task.OPEN_ANGLE
    towel.pos = np.array([task.bin[0] + dxy, task.bin[1], task.rim + 0.1])
    task.on_release(env, towel, "right")
    assert env.stage_scores[2] == expected


def test_trash_lid_closed_but_not_locked_scores_half():
    env = WBSimEnv("TrashDispose", max_steps=2)
    env.reset(seed=0)
    task = env.task
    env.stage = 3
    env.stage_scores[:3] = [1.0, 1.0, 1.0]
    task.state = "unlatched"
    r, term, trunc, info = _run_out(env)
    assert info["stage_scores"][3] == 0.5 and not info["success"]
