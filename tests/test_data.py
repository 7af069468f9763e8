import json

import pytest
import torch

from hvd_adapters.adapter import AdapterSpec
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import DatasetError, OfflineData, load_lerobot_dataset, validate
from hvd_adapters.data.rewards import label_rewards
from hvd_adapters.data.windows import BatchMaker, build_chunk_windows


def _tiny(rewards, dones, lengths):
    n = sum(lengths)
    end = torch.cumsum(torch.tensor(lengths), 0)
    return OfflineData(
        state=torch.arange(n, dtype=torch.float32).unsqueeze(1),
        action=torch.arange(n, dtype=torch.float32).unsqueeze(1) * 10,
        reward=torch.tensor(rewards, dtype=torch.float32),
        done=torch.tensor(dones), episode=torch.repeat_interleave(torch.arange(len(lengths)),
                                                                  torch.tensor(lengths)),
        source=torch.zeros(n, dtype=torch.long), task_index=torch.zeros(n, dtype=torch.long),
        tasks=["t"], episode_start=end - torch.tensor(lengths), episode_end=end)


def test_chunk_returns_and_bootstrap_states():
    # episode 0: 4 frames, terminal at the end; episode 1: 3 frames, truncated.
    data = _tiny([-0.001, -0.001, -0.001, 1.0, -0.001, -0.001, 0.5],
                 [False, False, False, True, False, False, False], [4, 3])
    w = build_chunk_windows(data, chunk_size=2, gamma=0.9)
    assert w.chunk_return[0].item() == pytest.approx(-0.001 - 0.0009)
    assert w.next_row[0].item() == 2 and not w.terminal[0]
    assert w.discount_to_next[0].item() == pytest.approx(0.81)
    # frame 2: chunk (2, 3) reaches the terminal end
    assert w.chunk_return[2].item() == pytest.approx(-0.001 + 0.9)
    assert w.terminal[2]
    # frame 3: cut at the end (n = 1), terminal
    assert w.chunk_is_pad[3].tolist() == [False, True]
    assert w.chunk_rows[3].tolist() == [3, 3]
    assert w.discount_to_next[3].item() == pytest.approx(0.9) and w.terminal[3]
    # frame 5: the truncated episode's chunk is cut before its last frame and bootstraps from it
    assert w.chunk_rows[5].tolist() == [5, 5] and w.chunk_is_pad[5].tolist() == [False, True]
    assert w.next_row[5].item() == 6 and not w.terminal[5]
    assert w.chunk_return[5].item() == pytest.approx(-0.001)
    # frame 6: the last frame of a truncated episode has no TD target
    assert not w.has_target[6] and w.has_target[:6].all()
    # chunks never cross episodes
    assert w.chunk_rows[4].tolist() == [4, 5]


def test_policy_window_offsets_and_padding():
    data = _tiny([0.0] * 5, [False] * 5, [5])
    spec = AdapterSpec(action_dim=1, state_dim=1, horizon=4, n_action_steps=2, n_obs_steps=2,
                       action_offset=-1)
    norm = Normalizer(modes={})
    batches = BatchMaker(data, norm, build_chunk_windows(data, 2, 1.0), spec)
    b = batches.policy_batch(torch.tensor([0, 4]))
    assert b["observation.state"][:, :, 0].tolist() == [[0.0, 0.0], [3.0, 4.0]]
    assert b["action"][:, :, 0].tolist() == [[0.0, 0.0, 10.0, 20.0], [30.0, 40.0, 40.0, 40.0]]
    assert b["action_is_pad"].tolist() == [[True, False, False, False], [False, False, True, True]]


def test_toy_dataset_round_trips_through_lerobot(toy_root, toy_data):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="local/toy", root=toy_root)
    assert len(ds) == toy_data.num_frames
    item = ds[5]
    assert torch.allclose(item["observation.state"], toy_data.state[5])
    comp = toy_data.composition()
    assert comp["expert"]["episodes"] == 6 and comp["imperfect"]["episodes"] == 3
    assert toy_data.done[toy_data.episode_end - 1].any()
    assert set(toy_data.reward.unique().tolist()) <= {-0.001, 1.0} or \
        torch.isclose(toy_data.reward, torch.tensor(-0.001)).any()


def test_normalisation_stats_from_expert_subset(toy_data):
    expert = toy_data.is_expert
    norm = Normalizer.fit({"action": toy_data.action[expert]}, {"action": "min_max"})
    x = norm.normalize("action", toy_data.action[expert])
    assert x.min().item() == pytest.approx(-1.0, abs=1e-5)
    assert x.max().item() == pytest.approx(1.0, abs=1e-5)
    back = norm.unnormalize("action", x)
    assert torch.allclose(back, toy_data.action[expert], atol=1e-5)
    again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert torch.allclose(again.normalize("action", toy_data.action),
                          norm.normalize("action", toy_data.action))


def test_label_rewards_scheme():
    r = label_rewards(6, [2, 5], [0.5, 1.0])
    assert r.tolist() == pytest.approx([-0.001, -0.001, 0.5, -0.001, -0.001, 1.0])


@pytest.mark.parametrize("ends,scores,msg", [
    ([7], [1.0], "outside the episode"),
    ([3, 2], [1.0, 1.0], "must increase"),
    ([2], [0.7], "not a rubric score"),
    ([2, 3], [1.0], "one score per annotated stage"),
])
def test_label_rewards_refuses_bad_annotations(ends, scores, msg):
    with pytest.raises(ValueError, match=msg):
        label_rewards(6, ends, scores)


def test_nan_in_actions_is_refused():
    data = _tiny([0.0] * 3, [False] * 3, [3])
    data.action[1, 0] = float("nan")
    with pytest.raises(DatasetError, match="action holds NaN or inf .*episode 0"):
        validate(data)


def test_not_a_dataset_folder(tmp_path):
    with pytest.raises(DatasetError, match="not a LeRobotDataset v3 folder"):
        load_lerobot_dataset(tmp_path)


def test_label_command_writes_rewards(toy_root, toy_data, tmp_path):
    from hvd_adapters.data.labeling import label_dataset

    notes = {}
    for e in range(toy_data.num_episodes):
        n = int(toy_data.episode_end[e] - toy_data.episode_start[e])
        notes[str(e)] = {"stage_end_frames": [n - 1], "stage_scores": [1.0 if e % 2 else 0.0]}
    path = tmp_path / "notes.json"
    path.write_text(json.dumps(notes))
    out = label_dataset(toy_root, path, tmp_path / "labelled")
    labelled = load_lerobot_dataset(out)
    last = labelled.episode_end - 1
    assert labelled.reward[last].tolist() == [
        1.0 if e % 2 else 0.0 for e in range(toy_data.num_episodes)
    ]
    # every episode ends done, the failed ones (score 0) too: their task is over
    assert labelled.done[last].tolist() == [True] * toy_data.num_episodes
    assert torch.equal(labelled.action, toy_data.action)
    # a bad annotation writes nothing
    notes["0"]["stage_scores"] = [0.3]
    path.write_text(json.dumps(notes))
    with pytest.raises(ValueError, match="rubric"):
        label_dataset(toy_root, path, tmp_path / "labelled2")
    assert not (tmp_path / "labelled2").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["labelled", "notes.json"]


def test_a_dim_the_experts_never_move_takes_its_scale_from_all_data():
    expert = torch.zeros(50, 2)
    expert[:, 0] = torch.linspace(-1, 1, 50)  # dim 1 never moves in the expert data
    everyone = torch.cat([expert, torch.randn(50, 2) * 0.01])
    norm = Normalizer.fit({"action": expert}, {"action": "min_max"}, fallback={"action": everyone})
    x = norm.normalize("action", everyone)
    assert x[:, 1].abs().max().item() <= 1.0 + 1e-5  # not 1e4
    assert x[:50, 0].min().item() == pytest.approx(-1.0)
    assert x[:50, 0].max().item() == pytest.approx(1.0)
    alone = Normalizer.fit({"action": expert}, {"action": "min_max"})
    assert alone.normalize("action", everyone)[:, 1].abs().max().item() > 100  # the old failure


def test_extra_columns_follow_the_frames_and_a_missing_one_is_named(toy_root, toy_data):
    data = load_lerobot_dataset(toy_root, columns=("source",))
    assert torch.equal(data.columns["source"], data.source)
    kept = data.select_episodes(torch.arange(data.num_episodes) % 2 == 0)
    assert torch.equal(kept.columns["source"], kept.source)
    with pytest.raises(DatasetError, match=r"no column \['error_part'\]"):
        load_lerobot_dataset(toy_root, columns=("error_part",))
