"""The extraction seam (hvd_adapters/extraction/): one file per method in one registry, the
factorisation rule of HVD's weights, advantage-conditioned extraction, and bit-identical
training of every earlier method."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from hvd_adapters.config import HVDConfig
from hvd_adapters.extraction import get_method, method_names, run_level_weights, trains_critics
from hvd_adapters.extraction.conditioned import (
    advantage_indicators,
    indicator_diagnostics,
    sample_indicators,
)
from hvd_adapters.report import indicator_lines
from hvd_adapters.weights import level_weights, whole_body_weights
from hvd_adapters.wrap import HVDPolicy, wrap_policy

REPO = Path(__file__).resolve().parent.parent
TINY = {"critic": "tiny", "critic_steps": 20, "policy_steps": 12, "critic_batch_size": 16,
        "policy_batch_size": 8, "policy_options": {"preset": "tiny"}, "progress": False,
        "seed": 3}


def test_every_method_is_one_file_of_the_registry():
    files = sorted(p.stem for p in (REPO / "hvd_adapters" / "extraction").glob("*.py")
                   if p.stem not in ("__init__", "base"))
    assert list(method_names()) == files
    assert set(files) >= {"il_expert", "il_all", "pct_bc", "filtered_bc", "hvd", "conditioned"}
    for name in files:
        assert get_method(name).name == name
        assert get_method(name).summary
    assert [m for m in files if trains_critics(m)] == ["conditioned", "filtered_bc", "hvd"]
    with pytest.raises(ValueError, match="is not one of"):
        get_method("hvdd")


def test_no_method_name_is_compared_as_a_string_outside_the_registry():
    names = "|".join(method_names())
    compared = re.compile(rf"""method\w*\s*(==|!=|\bin\b|\bnot in\b)\s*[(\[{{]?\s*["']({names})""")
    hits = [f"{p.relative_to(REPO)}:{i}" for p in (REPO / "hvd_adapters").rglob("*.py")
            if "extraction" not in p.parts
            for i, line in enumerate(p.read_text().splitlines(), 1) if compared.search(line)]
    assert not hits, hits


def test_earlier_methods_train_bit_identically(toy_data):
    """Advantages, weights and the final policy of a tiny run of every earlier method sum as
    they did with the code the evidence was measured with (tests/bit_identity.py: exactly on
    the machine that wrote them, to float rounding on another)."""
    from bit_identity import FIXTURE, RUNS, run_hashes

    expected = json.loads(FIXTURE.read_text())
    assert set(expected) == set(RUNS)
    for name in RUNS:
        got = run_hashes(toy_data, name)
        assert set(got) == set(expected[name]), name
        for what, sums in got.items():
            assert sums == pytest.approx(expected[name][what], rel=1e-4, abs=1e-6), (name, what)


def _advantages(n: int = 200, levels: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, levels, generator=g) * 0.1, torch.randn(n, generator=g) * 0.1


def test_whole_body_weight_is_the_flat_formula_on_the_top_levels_credit():
    advantages, values = _advantages()
    cfg = HVDConfig(awr_weights="whole_body")
    whole, stats = whole_body_weights(advantages, cfg, values)
    flat, _ = level_weights(advantages[:, -1:], cfg, values)  # one level: u_L = Q_L - V
    assert whole.shape == advantages.shape
    for i in range(advantages.shape[1]):  # the same sums, in another order: to rounding
        assert torch.allclose(whole[:, i], flat[:, 0], rtol=1e-5, atol=1e-7)
        assert torch.equal(whole[:, i], whole[:, 0])
    assert len(stats["weight_alpha_by_level"]) == advantages.shape[1]
    assert torch.equal(run_level_weights(cfg, advantages, values, False)[0], whole)
    per_part = HVDConfig(awr_weights="per_part")
    assert torch.equal(run_level_weights(per_part, advantages, values, False)[0],
                       level_weights(advantages, per_part, values)[0])


@pytest.mark.parametrize("factorises, mode", [(True, "per_part"), (False, "whole_body")])
def test_auto_follows_the_backbones_factorisation(factorises, mode):
    from hvd_adapters.extraction.hvd import weight_mode

    assert weight_mode("auto", factorises) == mode
    assert weight_mode("per_part", not factorises) == "per_part"
    described = get_method("hvd").describe(HVDConfig(), factorises)
    assert described["awr_weights"] == mode and described["why"]


def test_per_part_and_whole_body_train_identically_when_every_levels_credit_is_equal(toy_data):
    """With u_i equal on every level and credit u_i itself, a part's weight is the whole body's:
    the two modes train the same policy, bit for bit."""
    states = []
    for mode in ("per_part", "whole_body"):
        policy = wrap_policy("dp", **TINY, level_credit="paper", awr_weights=mode)
        policy.fit_critics(toy_data)
        top = policy.state.advantages[:, -1:]
        policy.state.advantages = top.expand(-1, policy.state.advantages.shape[1]).contiguous()
        policy.fit_policy(toy_data)
        states.append(policy.adapter.state_dict())
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_indicators_mark_the_tasks_top_share_and_every_expert_frame():
    g = torch.Generator().manual_seed(1)
    credit = torch.randn(1000, 3, generator=g)
    task = torch.arange(1000) % 2
    credit[task == 1] += 5.0  # task 1 gains more: its threshold is its own
    indicators = advantage_indicators(credit, task, 0.3)
    assert set(indicators.unique().tolist()) == {-1.0, 1.0}
    for t in (0, 1):
        share = (indicators[task == t] > 0).float().mean(0)
        assert torch.allclose(share, torch.full((3,), 0.3), atol=1 / 500)
        # positive means above the task's own quantile, level by level
        rows = credit[task == t]
        for i in range(3):
            positive = indicators[task == t][:, i] > 0
            assert rows[positive, i].min() > rows[~positive, i].max()


class _Data:
    def __init__(self, n: int):
        self.task_index = torch.zeros(n, dtype=torch.long)
        self.is_expert = torch.arange(n) < n // 4


def test_expert_samples_are_positive_unless_told_otherwise():
    advantages, _ = _advantages(400)
    data = _Data(400)
    rows = torch.arange(400)
    forced = sample_indicators(HVDConfig(method="conditioned"), advantages, data, rows)
    assert (forced[data.is_expert] == 1).all()
    plain = sample_indicators(HVDConfig(method="conditioned", condition_expert_positive=False),
                              advantages, data, rows)
    assert (plain[data.is_expert] == -1).any()
    assert torch.equal(forced[~data.is_expert], plain[~data.is_expert])
    flat = sample_indicators(HVDConfig(method="conditioned", condition_levels="flat"),
                             advantages, data, rows)
    assert flat.shape == (400, 1)


def test_diagnostics_say_when_all_positive_is_mostly_expert_frames():
    # 20 expert frames, positive on every indicator; 80 others with 3 independent-looking
    # indicators of which every one is positive together on 2 (0.025 < 0.05): inference's
    # condition is then 20 / 22 expert frames
    source = torch.cat([torch.zeros(20), torch.ones(40), torch.full((40,), 2)]).long()
    indicators = -torch.ones(100, 3)
    indicators[:20] = 1.0
    indicators[20:22] = 1.0
    indicators[22:50, 0] = 1.0
    indicators[50:80, 1] = 1.0
    rare = indicator_diagnostics(indicators, source, ("base", "torso", "arms"))
    assert rare["all_positive_share"] == pytest.approx(0.22)
    assert rare["all_positive_share_outside_expert"] == pytest.approx(0.025)
    assert rare["expert_share_of_all_positive"] == pytest.approx(20 / 22)
    assert rare["all_positive_rare"]
    assert any("91% of what inference conditions on" in line for line in indicator_lines(rare))
    flat = indicator_diagnostics(indicators[:, :1], source, ("whole_body",))
    assert flat["all_positive_share_outside_expert"] == pytest.approx(30 / 80)
    assert not flat["all_positive_rare"]
    assert not any("try condition_levels=flat" in line for line in indicator_lines(flat))
    # no sample positive on every indicator (experts not forced positive): said, not a crash
    none = indicator_diagnostics(-torch.ones(100, 3), source, ("base", "torso", "arms"))
    assert none["expert_share_of_all_positive"] is None and none["all_positive_rare"]
    assert any("a combination the data lacks" in line for line in indicator_lines(none))
    flat_rare = indicator_diagnostics(-torch.ones(100, 1), source, ("whole_body",))
    assert any("higher condition_positive_share" in line for line in indicator_lines(flat_rare))


def test_dropout_drops_a_samples_indicators_together_at_its_rate(toy_data, monkeypatch):
    policy = wrap_policy("dp", **{**TINY, "policy_steps": 40, "policy_batch_size": 16},
                         method="conditioned", condition_dropout=0.5)
    seen = []
    policy.fit_critics(toy_data)
    original = type(policy.adapter).per_element_loss

    def recording(self, batch):
        seen.append(batch["condition"].clone())
        return original(self, batch)

    monkeypatch.setattr(type(policy.adapter), "per_element_loss", recording)
    policy.fit_policy(toy_data)
    conditions = torch.cat(seen)  # [steps * batch, L]
    dropped = (conditions == 0).all(dim=1)
    partly = ((conditions == 0).any(dim=1) & ~dropped).sum()
    assert partly == 0  # a sample's indicators are dropped together or not at all
    assert abs(dropped.float().mean().item() - 0.5) < 0.1  # 640 draws: 4 standard errors
    assert conditions.shape[1] == policy.hierarchy.num_levels


def test_a_conditioned_run_saves_loads_and_rolls_out_with_every_indicator_positive(
        toy_data, tmp_path):
    policy = wrap_policy("dp", **TINY, method="conditioned")
    policy.fit(toy_data, run_dir=tmp_path / "run")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["extraction"]["method"] == "conditioned"
    indicators = summary["weights"]["indicators"]
    assert set(indicators["levels"]) == set(policy.hierarchy.names)
    loaded = HVDPolicy.from_pretrained(tmp_path / "run")
    assert loaded.adapter.features.condition_dim == policy.hierarchy.num_levels
    state = torch.zeros(toy_data.state.shape[1])
    outputs = []
    for p in (policy, loaded):
        p.reset(seed=4)
        outputs.append(p.select_action({"observation.state": state}))
    assert (outputs[0] == outputs[1]).all()
    batch = loaded._history_batch()
    torch.manual_seed(0)
    given = loaded.adapter.sample_actions({**batch, "condition": torch.ones(1, 3)})
    torch.manual_seed(0)
    assert torch.equal(loaded._sample(batch), given)  # inference feeds every indicator +1
    guided = loaded.configure_guidance()
    guided.config.condition_guidance = 2.0
    torch.manual_seed(0)
    assert not torch.equal(guided._sample(batch), given)
