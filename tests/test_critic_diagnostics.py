"""Phase 1's held-out episodes and critic diagnostics (hvd_adapters/critic_diagnostics.py),
computed by hand on small episodes."""

from __future__ import annotations

import pytest
import torch

from hvd_adapters.critic_diagnostics import (
    critic_diagnostics,
    ends_on_full_score,
    holdout_episodes,
)
from hvd_adapters.data.offline import OfflineData
from hvd_adapters.data.windows import build_chunk_windows


def _data(rewards: list[list[float]], sources: list[int], done_last: list[bool]) -> OfflineData:
    lengths = torch.tensor([len(r) for r in rewards])
    end = torch.cumsum(lengths, 0)
    n = int(end[-1])
    done = torch.zeros(n, dtype=torch.bool)
    for e, d in enumerate(done_last):
        done[end[e] - 1] = d
    episode = torch.repeat_interleave(torch.arange(len(rewards)), lengths)
    return OfflineData(
        state=torch.zeros(n, 2), action=torch.zeros(n, 1),
        reward=torch.tensor([x for r in rewards for x in r]), done=done, episode=episode,
        source=torch.tensor(sources)[episode], task_index=torch.zeros(n, dtype=torch.long),
        tasks=["t"], episode_start=end - lengths, episode_end=end)


def test_holdout_takes_a_share_of_each_source_and_follows_the_seed():
    data = _data([[0.0, 1.0]] * 20, [0] * 10 + [1] * 10, [True] * 20)
    held = holdout_episodes(data, 0.2, seed=3)
    assert held[:10].sum() == 2 and held[10:].sum() == 2
    assert torch.equal(held, holdout_episodes(data, 0.2, seed=3))
    assert not torch.equal(held, holdout_episodes(data, 0.2, seed=4))
    assert not holdout_episodes(data, 0.0, seed=3).any()
    # a source with one episode keeps it; a tiny share still holds one out of two or more
    one = _data([[1.0]] * 3, [0, 1, 1], [True] * 3)
    assert holdout_episodes(one, 0.1, seed=0).tolist()[0] is False
    assert int(holdout_episodes(one, 0.1, seed=0).sum()) == 1


def test_diagnostics_by_hand():
    # episode 0 succeeds (ends done on 1.0), episode 1 times out on 0.5, episode 2 is held out
    # and times out on 0
    data = _data([[-0.001, 1.0], [-0.001, 0.5], [-0.001, 0.0]], [0, 1, 1], [True] * 3)
    assert ends_on_full_score(data).tolist() == [True, False, False]
    windows = build_chunk_windows(data, chunk_size=1, gamma=1.0)
    values = torch.tensor([0.9, 1.0, 0.6, 0.4, 0.2, 0.1])
    u = torch.tensor([[0.1, 0.0], [0.0, 0.0], [-0.1, 0.1], [0.1, 0.2], [0.0, 0.0], [0.0, 0.0]])
    held = torch.tensor([False, False, True])
    d = critic_diagnostics(u, values, windows, data, held, ("base", "arms"), first_frames=1)
    train, out = d["splits"]["train"], d["splits"]["held_out"]
    # train frames 0-3: Q_i = V + u_i; targets y_0 = -0.001 + V(s_1) = 0.999, y_1 = 1.0,
    # y_2 = -0.001 + 0.4 = 0.399, y_3 = 0.5
    q = values[:4].unsqueeze(1) + u[:4]
    y = torch.tensor([0.999, 1.0, 0.399, 0.5])
    assert train["td_loss"] == pytest.approx(float((y.unsqueeze(1) - q).pow(2).sum(1).mean()),
                                             abs=1e-5)
    # V's AUC on first frames: the full-score episode's 0.9 over the other's 0.6
    assert train["v_success_auc_first_frames"] == 1.0
    # the failed train episode's last frame: V 0.4 against its reward 0.5
    assert train["failed_last_frame"]["v_minus_reward_abs_mean"] == pytest.approx(0.1, abs=1e-4)
    assert out["frames"] == 2 and out["failed_last_frame"]["v_minus_reward_abs_max"] == \
        pytest.approx(0.1, abs=1e-4)
    assert train["credit_by_source"]["imperfect"]["arms"]["delta_mean"] == pytest.approx(0.15)
    assert d["held_out_episodes"] == 1 and "overfits" in d


def test_a_run_summary_reports_the_held_out_critic(tmp_path, toy_data):
    import json

    from hvd_adapters.wrap import wrap_policy

    policy = wrap_policy("dp", hierarchy="r1_21dof", critic="tiny",
                         policy_options={"preset": "tiny"}, critic_steps=4, policy_steps=2,
                         critic_chunk_size=4, progress=False)
    policy.fit(toy_data, run_dir=tmp_path / "run")
    d = policy.state.critic_stats
    assert d["held_out_episodes"] >= 1 and {"train", "held_out"} <= set(d["splits"])
    # phase 1's pool is the train episodes' frames with a target, none of the held-out ones
    from hvd_adapters import engine

    held = holdout_episodes(toy_data, policy.config.critic_holdout, policy.config.seed)
    batches = engine.batch_maker(policy.state, toy_data)
    state = policy.state
    pool = engine.critic_phase(state.q, state.q_target, state.v, batches, policy.config,
                               held).pool
    expected = batches.windows.has_target & ~held[toy_data.episode]
    assert torch.equal(pool, expected.nonzero().squeeze(1)) and int(held.sum()) >= 1
    reloaded = type(policy).from_pretrained(tmp_path / "run")
    assert reloaded.state.critic_stats == json.loads(json.dumps(d))
