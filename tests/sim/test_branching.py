"""Imperfect teleoperation and stand-in rollouts branch from expert episodes: the expert's frames
up to the first mistake, one body part erring at it, and ground truth for every frame."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from hvd_adapters.sim import dataset as D
from hvd_adapters.sim import robot as R
from hvd_adapters.sim.env import WBSimEnv
from hvd_adapters.sim.expert import (
    PART_ARMS,
    PART_BASE,
    PART_TORSO,
    TELEOP_MISTAKES,
    ImperfectTeleop,
    ScriptedExpert,
)

PART_DIMS = {
    PART_BASE: list(range(R.BASE.start, R.BASE.stop)),
    PART_TORSO: list(range(R.TORSO.start, R.TORSO.stop)),
    PART_ARMS: [*range(R.LEFT_ARM.start, R.LEFT_ARM.stop), R.LEFT_GRIPPER,
                *range(R.RIGHT_ARM.start, R.RIGHT_ARM.stop), R.RIGHT_GRIPPER],
}


@pytest.fixture(scope="module")
def branched():
    """Cup Upright: 2 expert episodes, 4 teleop and 4 rollout episodes, the first 2 of each
    source branching from the experts, the others in scenes of their own."""
    episodes = []
    summaries = D.collect(["CupUpright"], episodes_per_source={0: 2, 1: 4, 2: 4},
                          sink=episodes.append, log=lambda *_: None)
    return summaries, episodes


def test_one_episode_per_expert_and_source_branches_the_others_have_scenes_of_their_own(
        branched):
    summaries, _ = branched
    experts = [s for s in summaries if s["source"] == 0]
    for source in (1, 2):
        mine = [s for s in summaries if s["source"] == source]
        branching = [s for s in mine if s["branch_of"] is not None]
        assert [s["branch_of"] for s in branching] == [
            e["episode_index"] for e in experts] * D.BRANCHES_PER_EXPERT
        assert mine[:len(branching)] == branching  # the first ones branch
    scenes = [s["seed"] for s in summaries if s["branch_of"] is None]
    assert len(set(scenes)) == len(scenes) == len(summaries) - 2 * 2 * D.BRANCHES_PER_EXPERT


def _frames(root) -> pd.DataFrame:
    return pd.concat(pd.read_parquet(f) for f in sorted((root / "data").rglob("*.parquet")))


def test_branching_episodes_repeat_their_expert_up_to_the_first_mistake(branched):
    summaries, episodes = branched
    for s, ep in zip(summaries, episodes, strict=True):
        if s["source"] == 0:
            assert s["branch_of"] is None and s["branch_frame"] is None and not s["mistakes"]
            continue
        if s["branch_of"] is None:  # a scene of its own
            continue
        expert = episodes[s["branch_of"]]
        assert summaries[s["branch_of"]]["source"] == 0 and s["seed"] == expert["seed"]
        b = s["branch_frame"]
        assert b == s["mistakes"][0]["start"]
        state, expert_state = ep["observation.state"], expert["observation.state"]
        assert np.array_equal(state[: b + 1], expert_state[: b + 1])
        assert np.array_equal(ep["action"][:b], expert["action"][:b])
        n = min(s["length"], len(expert["action"]))
        assert s["length"] != len(expert["action"]) or not np.array_equal(
            ep["action"][b:n], expert["action"][b:n])


def test_at_its_branch_frame_only_the_erring_part_acts_differently(branched):
    """The state is the expert's there, so every other part's action is the expert's too."""
    summaries, episodes = branched
    for s, ep in zip(summaries, episodes, strict=True):
        if s["branch_of"] is None:
            continue
        b, part = s["branch_frame"], s["mistakes"][0]["part"]
        others = [d for p, dims in PART_DIMS.items() if p != part for d in dims]
        expert_action = episodes[s["branch_of"]]["action"][b]
        assert np.array_equal(ep["action"][b, others], expert_action[others]), s["mistakes"][0]


def test_a_wrong_base_goal_leaves_the_torso_and_arms_acting_as_the_expert():
    env = WBSimEnv("CupUpright")
    expert = ScriptedExpert(0)
    reference = D.rollout_episode(env, expert, 5, source=0)
    policy = ImperfectTeleop(1, expert=expert.trace, kinds=("base_overshoot", "base_short"))
    ep = D.rollout_episode(env, policy, 5, source=1)
    m = ep["mistakes"][0]
    assert m["part"] == PART_BASE and m["end"] - m["start"] > 5
    frames = slice(m["start"], m["start"] + 5)  # the expert is still driving there
    assert not np.array_equal(ep["action"][frames, R.BASE], reference["action"][frames, R.BASE])
    assert np.array_equal(ep["action"][frames, R.TORSO.start:], reference["action"][frames, 3:])


def test_ground_truth_columns_match_the_mistake_ranges(tiny):
    df = _frames(tiny)
    meta = json.loads((tiny / D.EPISODES_FILE).read_text())
    assert meta["generator_version"] == D.GENERATOR_VERSION
    by_index = {e["episode_index"]: e for e in meta["episodes"]}
    assert {e["source"] for e in meta["episodes"] if e["mistakes"]} == {1, 2}
    for e in meta["episodes"]:
        g = df[df["episode_index"] == e["episode_index"]].sort_values("frame_index")
        part = g["error_part"].to_numpy()
        corrected = g["error_corrected"].to_numpy()
        expected_part = np.full(e["length"], -1)
        expected_corrected = np.full(e["length"], -1)
        for m in e["mistakes"]:
            assert set(m) == {"kind", "part", "start", "end", "corrected"}
            assert 0 <= m["start"] < m["end"] <= e["length"]
            assert m["corrected"] is False or m["end"] < e["length"]
            expected_part[m["start"]:m["end"]] = m["part"]
            expected_corrected[m["start"]:m["end"]] = int(m["corrected"])
        np.testing.assert_array_equal(part, expected_part)
        np.testing.assert_array_equal(corrected, expected_corrected)
        if e["source"] == 0:
            assert e["branch_of"] is None and not e["mistakes"]
            continue
        if e["branch_of"] is None:  # a scene of its own: no expert frames to repeat
            assert e["seed"] not in {x["seed"] for x in meta["episodes"] if x is not e}
            continue
        expert = by_index[e["branch_of"]]
        assert expert["source"] == 0 and expert["task"] == e["task"]
        assert expert["seed"] == e["seed"] and e["branch_frame"] == e["mistakes"][0]["start"]
        x = df[df["episode_index"] == e["branch_of"]].sort_values("frame_index")
        b = e["branch_frame"]
        for key in ("observation.state", "action"):
            np.testing.assert_array_equal(np.stack(g[key].to_numpy()[:b]),
                                          np.stack(x[key].to_numpy()[:b]))


@pytest.mark.parametrize(("kind", "part"), [("base_hesitation", PART_BASE),
                                            ("arms_hesitation", PART_ARMS)])
def test_hesitation_is_labelled_by_the_part_that_pauses(kind, part):
    env = WBSimEnv("PenInsert")
    expert = ScriptedExpert(0)
    reference = D.rollout_episode(env, expert, 3, source=0)
    ep = D.rollout_episode(env, ImperfectTeleop(2, expert=expert.trace, kinds=(kind,)), 3)
    (m,) = ep["mistakes"]
    assert (m["kind"], m["part"], m["corrected"]) == (kind, part, True)
    assert TELEOP_MISTAKES[kind].part == part
    frames = slice(m["start"], m["end"])
    assert (ep["error_part"][frames] == part).all()
    waiting = ep["action"][frames][:, PART_DIMS[part]]
    moving = reference["action"][frames][:, PART_DIMS[part]]
    if part == PART_BASE:  # the base stands still where the expert's drives ...
        assert (waiting == 0).all() and np.abs(moving).max() > 0.05
        # ... while the torso and arms move on as the expert's do
        np.testing.assert_array_equal(ep["action"][frames, 3:], reference["action"][frames, 3:])
    else:  # the arms hold their pose where the expert's move
        assert (waiting == waiting[0]).all() and not (moving == moving[0]).all()
        assert (ep["action"][frames, R.BASE] == 0).all()


def test_generation_is_deterministic(tmp_path):
    counts = {0: 1, 1: 1, 2: 1}
    roots = [D.make_dataset(tmp_path / name, tasks=["CupUpright"], seed=3, log=lambda *_: None,
                            episodes_per_source=counts) for name in ("a", "b")]
    a, b = (_frames(r).reset_index(drop=True) for r in roots)
    pd.testing.assert_frame_equal(a, b)
    meta_a, meta_b = (json.loads((r / D.EPISODES_FILE).read_text()) for r in roots)
    assert meta_a["episodes"] == meta_b["episodes"]
