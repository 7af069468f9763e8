"""wb50-sim: the tiny dataset round-trips through LeRobot's own loader; the writer is atomic."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hvd_adapters.sim import dataset as D
from hvd_adapters.sim.env import STATE_DIM, WBSimEnv
from hvd_adapters.sim.expert import ImperfectTeleop, ScriptedExpert, StandInRolloutPolicy

TASKS = ["PenInsert", "CupUpright"]  # the once-per-run fixture ``tiny`` (conftest.py) holds these


def test_tiny_dataset_round_trips_through_lerobot_loader(tiny):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(D.REPO_ID, root=tiny)
    meta = json.loads((tiny / D.EPISODES_FILE).read_text())
    assert ds.num_episodes == len(meta["episodes"]) >= 6
    assert ds.num_frames == sum(e["length"] for e in meta["episodes"])
    assert ds.fps == 10
    item = ds[0]
    assert item["observation.state"].shape == (STATE_DIM,)
    assert item["action"].shape == (21,)
    assert item["task"] in {
        "pick the pen and put it into the holder",
        "pick the cup and put it onto the coaster",
    }
    for key in ("next.reward", "next.done", "source", "stage", "error_part"):
        assert key in ds.features
    assert ds.features["next.done"]["dtype"] == "bool"
    assert ds.features["source"]["dtype"] == "int64"


def test_tiny_dataset_content_matches_the_episodes(tiny):
    import pandas as pd

    df = pd.concat(pd.read_parquet(f) for f in sorted((tiny / "data").rglob("*.parquet")))
    meta = json.loads((tiny / D.EPISODES_FILE).read_text())
    assert set(df["source"]) == {0, 1, 2}
    for e in meta["episodes"]:
        g = df[df["episode_index"] == e["episode_index"]].sort_values("frame_index")
        rew = g["next.reward"].to_numpy()
        assert len(g) == e["length"] and (g["source"] == e["source"]).all()
        np.testing.assert_allclose(rew[e["stage_end_steps"]], e["stage_scores"], atol=1e-6)
        assert np.isclose(rew, -0.001).sum() == e["length"] - len(e["stage_end_steps"])
        done = g["next.done"].to_numpy()
        assert done[:-1].sum() == 0 and done[-1]  # every end, a time-out included, is done


def test_existing_root_is_refused(tiny):
    with pytest.raises(FileExistsError):
        D.make_dataset(tiny, size="tiny", tasks=TASKS)


def test_writer_is_atomic_on_failure(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = D.rollout_episode

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("simulated crash mid-dataset")
        return real(*a, **k)

    monkeypatch.setattr(D, "rollout_episode", flaky)
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="simulated crash"):
        D.make_dataset(root, size="tiny", tasks=["PenInsert"], log=lambda *_: None)
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary leftovers either


def test_composition_follows_wb50_by_frames():
    summaries = D.collect(["CupUpright"], size=10, seed=0, log=lambda *_: None)
    frames = {s: sum(e["length"] for e in summaries if e["source"] == s) for s in (0, 1, 2)}
    total = sum(frames.values())
    for s, target in D.COMPOSITION.items():
        assert abs(frames[s] / total - target) < 0.06


def test_rollout_hook_accepts_any_policy():
    class Still:
        def reset(self):
            self.n = 0

        def select_action(self, obs):
            assert obs["observation.state"].shape == (STATE_DIM,)
            self.n += 1
            return np.zeros(21, np.float32)

    env = WBSimEnv("PenInsert", max_steps=7)
    ep = D.rollout_episode(env, Still(), seed=0, source=2)
    assert ep["length"] == 7 and ep["action"].shape == (7, 21) and not ep["success"]
    assert (ep["error_part"] == -1).all()


def test_scripted_policy_needs_bind():
    with pytest.raises(RuntimeError, match="bind"):
        ScriptedExpert(0).reset()


def test_imperfect_teleop_records_which_part_erred():
    env = WBSimEnv("BasketCarry")
    parts, outcomes = set(), []
    for seed in range(6):
        ep = D.rollout_episode(env, ImperfectTeleop(seed), seed, source=1)
        parts |= set(np.unique(ep["error_part"]).tolist())
        outcomes.append(ep["success"])
        assert ep["mistakes"] or (ep["error_part"] == -1).all()
    assert len(parts - {-1}) >= 2  # mistakes by more than one body part


def test_stand_in_rollouts_are_worse_than_the_expert():
    env = WBSimEnv("PenInsert")
    si = np.mean([D.rollout_episode(env, StandInRolloutPolicy(s), s)["score"] for s in range(6)])
    ex = np.mean([D.rollout_episode(env, ScriptedExpert(s), s)["score"] for s in range(6)])
    assert si < ex


def _write_copy(root, meta: dict) -> None:
    """The files resolve_sim_dataset looks at, as a generated copy leaves them."""
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text("{}")
    (root / D.EPISODES_FILE).write_text(json.dumps(meta))


def test_resolve_sim_dataset_generates_once(tmp_path, monkeypatch):
    made = []

    def fake_make(root, size, overwrite, log, cameras=False, point_cloud=False):
        made.append((size, cameras, point_cloud))
        _write_copy(root, {"generator_version": D.GENERATOR_VERSION})
        return root

    monkeypatch.setattr(D, "make_dataset", fake_make)
    a = D.resolve_sim_dataset("wb50-sim-tiny", tmp_path, log=lambda *_: None)
    b = D.resolve_sim_dataset("wb50-sim-tiny", tmp_path, log=lambda *_: None)
    assert a == b == tmp_path / "wb50-sim-tiny" and made == [("tiny", False, False)]
    assert D.resolve_sim_dataset("wb50-sim", tmp_path, log=lambda *_: None).name == "wb50-sim-small"
    rgb = D.resolve_sim_dataset("wb50-sim-tiny-rgb", tmp_path, log=lambda *_: None)
    pcd = D.resolve_sim_dataset("wb50-sim-pcd", tmp_path, log=lambda *_: None)
    assert rgb.name == "wb50-sim-tiny-rgb" and pcd.name == "wb50-sim-small-pcd"
    assert made[-2:] == [("tiny", True, False), ("small", False, True)]
    with pytest.raises(ValueError, match="unknown simulated dataset"):
        D.resolve_sim_dataset("wb50-sim-tiny-small", tmp_path)
    with pytest.raises(ValueError, match="unknown simulated dataset"):
        D.resolve_sim_dataset("wb50-sim-huge", tmp_path)


def test_resolve_sim_dataset_regenerates_a_copy_of_another_generator_version(
    tmp_path, monkeypatch
):
    """A cached copy written in an older format is replaced, never silently reused."""
    made = []

    def fake_make(root, size, overwrite, log, cameras=False, point_cloud=False):
        made.append(overwrite)
        _write_copy(root, {"generator_version": D.GENERATOR_VERSION})
        return root

    stale = tmp_path / "wb50-sim-tiny"
    _write_copy(stale, {"generator": "hvd_adapters.sim.make_dataset"})  # before versions
    assert D.generator_version(stale) is None
    monkeypatch.setattr(D, "make_dataset", fake_make)
    D.resolve_sim_dataset("wb50-sim-tiny", tmp_path, log=lambda *_: None)
    D.resolve_sim_dataset("wb50-sim-tiny", tmp_path, log=lambda *_: None)
    assert made == [True] and D.generator_version(stale) == D.GENERATOR_VERSION


def test_fixed_episode_counts_per_source():
    """Table 14's expert-fraction datasets: fixed counts, and the smaller set's episodes are the
    first of the larger one's (shared seeds)."""
    small = D.collect(["CupUpright"], episodes_per_source={0: 1, 1: 1, 2: 0}, log=lambda *_: None)
    large = D.collect(["CupUpright"], episodes_per_source={0: 2, 1: 1, 2: 1}, log=lambda *_: None)
    assert [e["source"] for e in small] == [0, 1]
    assert [e["source"] for e in large] == [0, 0, 1, 2]
    assert small[0]["length"] == large[0]["length"] and small[1]["length"] == large[2]["length"]
    with pytest.raises(ValueError, match="episodes_per_source"):
        D.collect(["CupUpright"], episodes_per_source={0: 0, 1: 0})
    with pytest.raises(ValueError, match="episodes_per_source"):
        D.collect(["CupUpright"], episodes_per_source={3: 1})
