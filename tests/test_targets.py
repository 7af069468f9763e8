"""Chunk TD targets at episode ends (docs/ARCHITECTURE.md "The method, precisely", item 1),
computed by hand on 3-6 frame episodes, and the weighting settings that turn advantages into
weights (items 4-5)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hvd_adapters import objectives
from hvd_adapters.config import ConfigError, HVDConfig
from hvd_adapters.data.offline import OfflineData
from hvd_adapters.data.select import top_return_frames
from hvd_adapters.data.windows import build_chunk_windows
from hvd_adapters.weights import effective_sample_size, level_weights, weight_diagnostics


def _episodes(rewards: list[list[float]], terminal: list[bool], tasks=None) -> OfflineData:
    lengths = torch.tensor([len(r) for r in rewards])
    n = int(lengths.sum())
    end = torch.cumsum(lengths, 0)
    done = torch.zeros(n, dtype=torch.bool)
    for e, is_terminal in enumerate(terminal):
        done[end[e] - 1] = is_terminal
    episode = torch.repeat_interleave(torch.arange(len(rewards)), lengths)
    task_of_episode = torch.tensor(tasks if tasks is not None else [0] * len(rewards))
    return OfflineData(
        state=torch.arange(n, dtype=torch.float32).unsqueeze(1),
        action=torch.arange(n, dtype=torch.float32).unsqueeze(1),
        reward=torch.tensor([x for r in rewards for x in r], dtype=torch.float32),
        done=done, episode=episode, source=torch.zeros(n, dtype=torch.long),
        task_index=task_of_episode[episode], tasks=["a", "b"],
        episode_start=end - lengths, episode_end=end)


def _targets(data: OfflineData, k: int, gamma: float, value: torch.Tensor) -> torch.Tensor:
    """Eq. 4's target for every frame with V given per frame."""
    w = build_chunk_windows(data, k, gamma)
    return objectives.chunk_td_target(w.chunk_return, value[w.next_row], w.terminal,
                                      w.discount_to_next)


REWARDS = [0.1, 0.2, 0.3, 0.4, 1.0]  # one 5-frame episode; e = frame 4
VALUE = torch.tensor([10.0, 20.0, 30.0, 40.0, 50.0])


def test_terminal_end_sums_every_reward_and_does_not_bootstrap():
    data = _episodes([REWARDS], [True])
    y = _targets(data, k=3, gamma=0.5, value=VALUE)
    # h=0: full chunk 0..2, bootstrap V(s_3) with 0.5^3
    assert y[0].item() == pytest.approx(0.1 + 0.5 * 0.2 + 0.25 * 0.3 + 0.125 * 40.0)
    # h=2: chunk 2..4 reaches the terminal frame: r_2 + g r_3 + g^2 r_4, no bootstrap
    assert y[2].item() == pytest.approx(0.3 + 0.5 * 0.4 + 0.25 * 1.0)
    # h=3, h=4: chunks longer than what is left are cut at e
    assert y[3].item() == pytest.approx(0.4 + 0.5 * 1.0)
    assert y[4].item() == pytest.approx(1.0)
    assert build_chunk_windows(data, 3, 0.5).has_target.all()


def test_a_time_out_ending_on_a_partial_score_is_a_terminal_end():
    # a fixed-horizon failure: -0.001 a step, the stage's partial score 0.5 paid on the time-out
    # frame (WB-Sim and `hvd-wrap label` write it done). Every target reaching it holds the 0.5
    # and nothing after it: the critic learns what the failure scored
    rewards = [-0.001, -0.001, -0.001, -0.001, 0.5]
    data = _episodes([rewards], [True])
    y = _targets(data, k=2, gamma=1.0, value=torch.full((5,), 9.0))
    assert y[0].item() == pytest.approx(-0.002 + 9.0)  # frames 0-1, then V(s_2)
    assert y[3].item() == pytest.approx(-0.001 + 0.5)  # frames 3-4: the score, no bootstrap
    assert y[4].item() == pytest.approx(0.5)  # the last frame has a target: its own score
    w = build_chunk_windows(data, 2, 1.0)
    assert w.has_target.all() and w.mc_return[0].item() == pytest.approx(0.496)
    # the same episode written not-done drops the score from every target
    cut = _targets(_episodes([rewards], [False]), k=2, gamma=1.0, value=torch.full((5,), 9.0))
    assert cut[3].item() == pytest.approx(-0.001 + 9.0)


def test_truncated_end_cuts_before_the_last_frame_and_bootstraps_from_it():
    data = _episodes([REWARDS], [False])
    w = build_chunk_windows(data, 3, 0.5)
    y = _targets(data, k=3, gamma=0.5, value=VALUE)
    assert y[0].item() == pytest.approx(0.1 + 0.5 * 0.2 + 0.25 * 0.3 + 0.125 * 40.0)
    assert y[1].item() == pytest.approx(0.2 + 0.5 * 0.3 + 0.25 * 0.4 + 0.125 * 50.0)
    # h=2: frames 2..3 then V(s_4) with gamma^(e-h) = 0.25; r_4 is not added
    assert y[2].item() == pytest.approx(0.3 + 0.5 * 0.4 + 0.25 * 50.0)
    assert y[3].item() == pytest.approx(0.4 + 0.5 * 50.0)
    assert w.has_target.tolist() == [True, True, True, True, False]
    assert w.chunk_is_pad[3].tolist() == [False, True, True]


def test_truncated_end_with_gamma_one_has_a_fixed_point():
    # V(s_h) = sum of the rewards before e + V(s_e) for every h: the last reward never enters
    data = _episodes([REWARDS], [False])
    value = torch.tensor([1.0 + 5, 0.9 + 5, 0.7 + 5, 0.4 + 5, 5.0])
    y = _targets(data, k=2, gamma=1.0, value=value)
    assert torch.allclose(y[:4], value[:4])


def test_a_chunk_longer_than_the_episode():
    data = _episodes([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5]], [True, False])
    w = build_chunk_windows(data, 6, 1.0)
    y = _targets(data, 6, 1.0, value=torch.arange(6, dtype=torch.float32))
    assert y[:3].tolist() == pytest.approx([0.6, 0.5, 0.3])
    assert y[3].item() == pytest.approx(1.0 + 5.0) and y[4].item() == pytest.approx(0.5 + 5.0)
    assert w.chunk_rows[3].tolist() == [3, 4, 4, 4, 4, 4]
    assert w.has_target.tolist() == [True] * 5 + [False]


def test_reward_scale_scales_returns():
    data = _episodes([REWARDS], [True])
    base = build_chunk_windows(data, 2, 1.0)
    scaled = build_chunk_windows(data, 2, 1.0, reward_scale=10.0)
    assert torch.allclose(scaled.chunk_return, 10 * base.chunk_return)


# ---- weighting --------------------------------------------------------------------------
def _cfg(**kw) -> HVDConfig:
    return HVDConfig.from_dict(kw)


def test_the_default_weighting_is_normalized_and_paper_is_eq7_exactly():
    assert HVDConfig().weighting_settings() == {
        "state_value_share": 0.5, "advantage_normalization": "standardize",
        "weight_function": "exp", "weight_temperature": None, "target_ess": 0.5,
        "weight_normalization": "mean", "level_credit": "increment"}
    assert HVDConfig(weighting="paper").weighting_settings()["level_credit"] == "paper"
    u = torch.randn(50, 3) * 0.3
    w, stats = level_weights(u, _cfg(weighting="paper", alpha=2.0, weight_clip=1e9))
    assert torch.allclose(w, objectives.eq7_weights(u, 2.0, 1e9))
    assert stats["weight_function"] == "eq7"


def test_separate_weight_temperature():
    u = torch.randn(50, 2)
    w, _ = level_weights(u, _cfg(weighting="paper", alpha=1.0, weight_temperature=3.0,
                                     weight_clip=1e9))
    assert torch.allclose(w, objectives.eq7_weights(u, 3.0, 1e9))


def test_normalized_weighting_reaches_the_target_ess_with_mean_one():
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(4000, 3, generator=gen) * torch.tensor([0.01, 0.1, 1.0]) + 5.0
    for target in (0.3, 0.7):
        w, stats = level_weights(u, _cfg(weighting="normalized", target_ess=target,
                                             state_value_share=1.0))
        assert torch.allclose(w.mean(0), torch.ones(3), atol=1e-5)
        # standardised: the level's scale does not matter, every level reaches the target
        assert effective_sample_size(w).tolist() == pytest.approx([target] * 3, abs=0.01)
        assert stats["advantage_normalization"] == "standardize"


def test_a_sharp_target_ess_is_reached_when_one_mode_has_high_advantages():
    # WB-Sim's advantages are bimodal (expert-like chunks high, the rest low). With the clip on
    # the raw scale, the whole top mode hit weight_clip and the ESS stuck at its share (0.30 here).
    gen = torch.Generator().manual_seed(0)
    u = torch.cat([3.0 + 0.1 * torch.randn(1200, 1, generator=gen),
                   0.1 * torch.randn(2800, 1, generator=gen)])
    for target in (0.2, 0.1):
        for function in ("exp", "eq7"):
            w, stats = level_weights(u, _cfg(target_ess=target, state_value_share=1.0,
                                                 weight_function=function))
            assert effective_sample_size(w).item() == pytest.approx(target, abs=0.01)
            assert w.mean().item() == pytest.approx(1.0, abs=1e-5)
            assert stats["fraction_clipped"] == 0.0


def test_with_mean_normalization_weight_clip_bounds_a_weight_over_the_mean_weight():
    u = torch.tensor([[0.0]] * 9 + [[10.0]])
    w, stats = level_weights(u, _cfg(weight_function="exp", weight_temperature=1.0,
                                         weight_clip=5.0, state_value_share=1.0,
                                         advantage_normalization="none", target_ess=None))
    assert w.max().item() == pytest.approx(5.0) and w.mean().item() == pytest.approx(1.0)
    assert w[:9, 0].tolist() == pytest.approx([5 / 9] * 9)
    assert stats["fraction_clipped"] == pytest.approx(0.1)


def test_weights_rank_by_advantage_under_every_function():
    u = torch.linspace(-1, 1, 11).unsqueeze(1)
    for function in ("eq7", "exp"):
        w, _ = level_weights(u, _cfg(weight_function=function, weight_temperature=2.0,
                                         state_value_share=1.0))
        assert (w[1:] > w[:-1]).all()


def test_standardize_centres_and_std_does_not():
    u = torch.tensor([[1.0], [1.1], [1.2]])
    centred, _ = level_weights(u, _cfg(advantage_normalization="standardize",
                                           weight_function="exp", weight_temperature=1.0,
                                           state_value_share=1.0, weight_normalization="none"))
    assert centred[1].item() == pytest.approx(1.0)  # the mean advantage gets weight exp(0)
    divided, _ = level_weights(u, _cfg(advantage_normalization="std", weight_clip=1e9,
                                           weight_function="exp", weight_temperature=1.0,
                                           state_value_share=1.0, weight_normalization="none"))
    assert divided[1].item() == pytest.approx(torch.exp(torch.tensor(11.0)).item(), rel=1e-4)


def test_clipping_counts_the_clipped_share():
    u = torch.tensor([[0.0], [10.0]])
    w, stats = level_weights(u, _cfg(weight_function="exp", weight_temperature=1.0,
                                         weight_clip=5.0, state_value_share=1.0,
                                         weight_normalization="none",
                                         advantage_normalization="none"))
    assert w[:, 0].tolist() == [1.0, 5.0] and stats["fraction_clipped"] == 0.5


def test_filtered_bc_keeps_positive_advantages_per_level():
    u = torch.tensor([[0.5, -0.1], [-0.2, 0.3], [0.1, 0.2], [-0.4, -0.1]])
    w, _ = level_weights(u, _cfg(method="filtered_bc"))
    kept = (u > 0).float()
    assert torch.allclose(w, kept / kept.mean(0))
    # a level without a positive advantage keeps no sample (weights 0, not NaN)
    w, stats = level_weights(torch.tensor([[0.5, -0.1], [-0.2, -0.3]]),
                                 _cfg(method="filtered_bc", advantage_normalization="none"))
    assert w[:, 1].tolist() == [0.0, 0.0] and w[:, 0].tolist() == [2.0, 0.0]
    assert stats["fraction_clipped"] == 0.0
    # fewer kept samples than N / weight_clip: no cap can hold, the kept ones keep 1 / share each
    u = torch.tensor([[1.0]] + [[-1.0]] * 199)
    w, stats = level_weights(u, _cfg(method="filtered_bc", advantage_normalization="none"))
    assert w[0, 0].item() == pytest.approx(200.0) and w[1:].abs().max().item() == 0.0
    assert stats["fraction_clipped"] == 0.0


def test_weighting_settings_are_validated():
    with pytest.raises(ConfigError, match="weighting 'magic'"):
        _cfg(weighting="magic")
    with pytest.raises(ConfigError, match="target_ess"):
        _cfg(target_ess=1.5)
    with pytest.raises(ConfigError, match="weight_function"):
        _cfg(weight_function="softmax")


def test_diagnostics_report_ess_and_flat_weights():
    u = torch.randn(100, 2) * 0.01
    source = torch.tensor([0, 1, 2, 0] * 25)
    w, stats = level_weights(u, _cfg(weighting="paper"))
    diag = weight_diagnostics(u, w, source, ("base", "arms"), stats)
    assert diag["nearly_flat"]
    assert diag["levels"]["base"]["ess"] == pytest.approx(1.0, abs=1e-3)
    w, stats = level_weights(u, _cfg(weighting="normalized", target_ess=0.5,
                                         state_value_share=1.0))
    diag = weight_diagnostics(u, w, source, ("base", "arms"), stats)
    assert not diag["nearly_flat"]
    assert diag["levels"]["arms"]["ess"] == pytest.approx(0.5, abs=0.02)


def test_pct_bc_keeps_each_tasks_best_episodes():
    data = _episodes([[1.0], [3.0], [2.0], [0.0], [9.0, 1.0], [5.0]], [True] * 6,
                     tasks=[0, 0, 0, 0, 1, 1])
    keep = top_return_frames(data, 0.5)
    kept_episodes = sorted(set(data.episode[keep].tolist()))
    assert kept_episodes == [1, 2, 4]


def test_monte_carlo_returns_follow_the_episode_end_rule():
    data = _episodes([REWARDS, REWARDS], [True, False])
    w = build_chunk_windows(data, 2, 0.5)
    g = [0.1 + 0.5 * 0.2 + 0.25 * 0.3 + 0.125 * 0.4 + 0.0625 * 1.0]
    assert w.mc_return[0].item() == pytest.approx(g[0]) and w.mc_discount[0].item() == 0.0
    # truncated: r_0..r_3, then V(s_4) with 0.5^4
    assert w.mc_return[5].item() == pytest.approx(0.1 + 0.5 * 0.2 + 0.25 * 0.3 + 0.125 * 0.4)
    assert w.mc_discount[5].item() == pytest.approx(0.0625)
    assert w.mc_return[8].item() == pytest.approx(0.4) and w.mc_discount[8].item() == 0.5
    y = objectives.mixed_target(torch.tensor([1.0]), w.mc_return[5:6], w.mc_discount[5:6],
                                torch.tensor([8.0]), 0.25)
    assert y.item() == pytest.approx(0.75 + 0.25 * (w.mc_return[5].item() + 0.5))


def test_value_baseline_compares_q_with_the_mean_value():
    u = torch.tensor([[0.0], [0.0], [0.0]])
    values = torch.tensor([1.0, 2.0, 3.0])
    cfg = _cfg(weight_function="exp", weight_temperature=1.0, state_value_share=0.0,
               weight_normalization="none", advantage_normalization="none")
    w, _ = level_weights(u, cfg, values)
    assert w[:, 0].tolist() == pytest.approx(torch.exp(torch.tensor([-1.0, 0.0, 1.0])).tolist())
    half, _ = level_weights(u, dataclasses.replace(cfg, state_value_share=0.5), values)
    assert half[2, 0].item() == pytest.approx(torch.exp(torch.tensor(0.5)).item())
    with pytest.raises(ValueError, match="cached"):
        level_weights(u, cfg)


def test_reweighted_resets_every_weighting_setting_then_applies_the_changes():
    cfg = _cfg(weighting="paper", advantage_normalization="std", weight_temperature=3.0)
    other = cfg.reweighted(weighting="normalized")
    assert other.weighting_settings() == HVDConfig().weighting_settings()
    assert other.alpha == cfg.alpha and cfg.weight_temperature == 3.0


# ---- level credit -----------------------------------------------------------------------
def test_increments_sum_to_the_whole_body_advantage_and_credit_each_level_alone():
    # u_i = Q_i - V: Q = (V - 0.5, V - 0.5, V - 0.2): the base errs, the torso adds nothing,
    # the arms win back 0.3
    u = torch.tensor([[-0.5, -0.5, -0.2], [0.1, 0.3, 0.6]])
    delta = objectives.level_credit(u, "increment")
    assert torch.allclose(delta, torch.tensor([[-0.5, 0.0, 0.3], [0.1, 0.2, 0.3]]))
    assert torch.allclose(delta.sum(1), u[:, -1])
    assert torch.equal(objectives.level_credit(u, "paper"), u)
    rand = torch.randn(100, 4)
    assert torch.allclose(objectives.level_credit(rand, "increment").sum(1), rand[:, -1],
                          atol=1e-6)
    assert torch.equal(objectives.level_credit(rand[:, :1], "increment"), rand[:, :1])


def test_level_advantage_setting_chooses_what_the_weights_read():
    u = torch.tensor([[-0.5, -0.5, -0.2], [0.1, 0.3, 0.6]])
    paper, _ = level_weights(u, _cfg(weighting="paper", weight_clip=1e9))
    inc, stats = level_weights(u, _cfg(weighting="paper", weight_clip=1e9,
                                           level_credit="increment"))
    assert torch.allclose(paper, objectives.eq7_weights(u, 1.0, 1e9))
    assert torch.allclose(inc, objectives.eq7_weights(
        objectives.level_credit(u, "increment"), 1.0, 1e9))
    assert stats["level_credit"] == "increment"
    # the torso's weight under a base mistake: below 1 by the paper's u, exactly alpha^2 = 1
    # by its own increment (it did nothing wrong)
    assert paper[0, 1] < 0.9 and inc[0, 1].item() == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="level_credit"):
        _cfg(level_credit="sum")


def test_a_checkpoint_from_before_level_advantage_keeps_the_papers_credit():
    saved = HVDConfig().to_dict()
    del saved["level_credit"]
    old = HVDConfig.from_checkpoint(saved, "hvd.json")
    assert old.weighting_settings()["level_credit"] == "paper"
    assert HVDConfig.from_checkpoint(HVDConfig().to_dict(), "hvd.json").weighting_settings()[
        "level_credit"] == "increment"
