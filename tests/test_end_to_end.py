"""DP + HVD end to end on a dataset written with LeRobot's own LeRobotDataset.create."""

import json

import numpy as np
import pytest
import torch

from hvd_adapters import engine
from hvd_adapters.cli import main
from hvd_adapters.engine import batch_maker, fresh_critics
from hvd_adapters.sampling import sample_indices
from hvd_adapters.wrap import HVDPolicy, wrap_policy

FAST = dict(critic="tiny", critic_steps=12, policy_steps=6, critic_chunk_size=4, log_freq=3,
            critic_batch_size=16, policy_batch_size=8, policy_options={"preset": "tiny"},
            progress=False)


def test_wrap_policy_trains_both_phases_and_round_trips(toy_data, tmp_path):
    policy = wrap_policy("dp", **FAST)
    policy.fit(toy_data, run_dir=tmp_path / "run")
    ckpts = tmp_path / "run" / "checkpoints"
    assert (ckpts / "last").resolve().name == "policy-000006"
    final = ckpts / "policy-000006"
    for rel in ("pretrained_model/config.json", "pretrained_model/model.safetensors",
                "algorithm/hvd.json", "algorithm/q.safetensors", "algorithm/v.safetensors",
                "algorithm/q_target.safetensors", "training_state/rng.safetensors"):
        assert (final / rel).is_file(), rel
    assert not list(ckpts.glob(".*tmp*"))  # no half-written checkpoint left over
    stats = policy.state.weight_stats
    assert set(stats["levels"]) == {"base", "torso", "arms"}
    assert set(stats["levels"]["arms"]["weight_mean_by_source"]) == {
        "expert", "imperfect", "rollout"
    }
    metrics_file = tmp_path / "run/logs/metrics.jsonl"
    metrics = [json.loads(x) for x in metrics_file.read_text().splitlines()]
    phases = [m["phase"] for m in metrics]
    assert phases.count("critics") == 4 and phases.count("policy") == 2 and "weights" in phases
    assert all(np.isfinite(m["loss_q"]) for m in metrics if m["phase"] == "critics")

    restored = HVDPolicy.from_pretrained(tmp_path / "run")
    obs = {"observation.state": toy_data.state[3].numpy()}
    for p in (policy, restored):
        p.reset()
    torch.manual_seed(0)
    a = [policy.select_action(obs) for _ in range(5)]
    torch.manual_seed(0)
    b = [restored.select_action(obs) for _ in range(5)]
    assert np.allclose(np.stack(a), np.stack(b))
    assert a[0].shape == (21,) and a[0].dtype == np.float32
    assert torch.allclose(restored.state.advantages, policy.state.advantages)


def test_critics_learn_the_chunk_return(toy_data):
    """After training, Q of the last level tracks the chunk TD target better than at init."""
    policy = wrap_policy("dp", **{**FAST, "critic_steps": 150, "policy_steps": 0})
    policy.prepare(toy_data)
    fresh_critics(policy.state, toy_data)
    from hvd_adapters.weights import critic_losses

    batches = batch_maker(policy.state, toy_data)
    batch = batches.critic_batch(torch.arange(toy_data.num_frames))
    state = policy.state
    before, _ = critic_losses(state.q, state.q_target, state.v, batch, policy.config)
    policy.fit_critics(toy_data)
    state = policy.state
    after, _ = critic_losses(state.q, state.q_target, state.v, batch, policy.config)
    assert after.item() < 0.5 * before.item()


def test_advantages_are_q_target_minus_v_of_each_samples_own_chunk(toy_data):
    from hvd_adapters.weights import compute_advantages

    policy = wrap_policy("dp", **{**FAST, "policy_steps": 0})
    policy.prepare(toy_data)
    fresh_critics(policy.state, toy_data)
    batches = batch_maker(policy.state, toy_data)
    advantages, values = compute_advantages(policy.state.q_target, policy.state.v, batches,
                                            batch_size=7)
    with torch.no_grad():
        batch = batches.critic_batch(torch.arange(toy_data.num_frames))
        v = policy.state.v(batch["obs"])
        expected = policy.state.q_target(batch["obs"], batch["chunk_actions"]) - v.unsqueeze(-1)
    has_target = batches.windows.has_target
    assert not has_target.all()  # the truncated ends are in the toy data
    assert torch.allclose(advantages, expected * has_target.unsqueeze(1), atol=1e-6)
    assert torch.allclose(values, v, atol=1e-6)


def test_il_expert_baseline_uses_expert_data_only(toy_data):
    policy = wrap_policy("dp", method="il_expert", **FAST)
    policy.fit(toy_data)
    assert policy.state.q is None and policy.state.weight_stats == {}


def test_weighted_sample_stream_resumes_and_follows_the_probabilities():
    pool = torch.arange(10, 20)
    probabilities = torch.tensor([0.0, 1, 1, 2, 0, 0, 4, 0, 1, 1])
    stream = sample_indices(pool, 4, 0, "policy", 0, probabilities)
    first = [next(stream) for _ in range(7)]
    resumed = sample_indices(pool, 4, 0, "policy", 3, probabilities)  # as a resume at step 3
    assert all(torch.equal(a, next(resumed)) for a in first[3:])
    drawn = torch.cat([next(stream) for _ in range(5000)]) - 10
    share = torch.bincount(drawn, minlength=10).float() / len(drawn)
    assert share[probabilities == 0].sum() == 0
    assert torch.allclose(share, probabilities / probabilities.sum(), atol=0.01)
    with pytest.raises(ValueError, match="one per sample"):
        next(sample_indices(pool, 4, 0, "policy", 0, probabilities[:5]))


def test_weighted_policy_sampling_draws_by_the_eq10_weight(toy_data, monkeypatch):
    drawn = {}

    def spy(pool, batch_size, seed, phase, start_step=0, probabilities=None):
        drawn[phase] = probabilities
        return sample_indices(pool, batch_size, seed, phase, start_step, probabilities)

    monkeypatch.setattr(engine, "sample_indices", spy)
    policy = wrap_policy("dp", policy_sampling="weighted", **FAST)
    policy.fit(toy_data)
    assert drawn["critics"] is None  # phase 1 is unchanged
    p = drawn["policy"]
    assert len(p) == toy_data.num_frames and torch.isclose(p.mean(), torch.tensor(1.0))
    # the experts carry Eq. 10's BC term on top of their weights
    assert p[toy_data.is_expert].mean() > p[~toy_data.is_expert].mean() + 1
    assert policy.config.policy_sampling == "weighted"
    il = wrap_policy("dp", method="il_expert", policy_sampling="weighted", **FAST)
    il.fit(toy_data)
    assert drawn["policy"] is None  # weights 1: the IL baselines sample as before


def test_cli_main_form_writes_run_folder(toy_root, tmp_path, capsys):
    out = tmp_path / "cli-run"
    code = main(["--policy", "dp", "--dataset", str(toy_root), "--out", str(out),
                 "--set", "critic_preset=tiny", "--set", "critic_steps=6", "--set",
                 "policy_steps=4", "--set", "critic_chunk_size=4", "--set", "log_freq=2",
                 "--set", "policy_options={preset: tiny}", "--set", "progress=false"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "hvd" and summary["policy_steps"] == 4
    assert summary["policy_sampling"] == "weighted"  # the default
    assert summary["device"] == f"cpu ({torch.get_num_threads()} thread" + (
        "" if torch.get_num_threads() == 1 else "s") + ")"  # where its seconds ran
    text = (out / "summary.md").read_text()
    assert text.startswith("# HVD run: dp / hvd") and "batch drawn by weight" in text
    assert json.loads((out / "config.json").read_text())["critic_steps"] == 6
    printed = capsys.readouterr().out
    assert "- weights (state_value_share 0.5" in printed and "ESS" in printed


@pytest.mark.parametrize("args,message", [
    (["--policy", "nope"], "unknown policy 'nope'; registered adapters: "),
    (["--policy", "dp", "--set", "critc_steps=3"], "unknown setting(s) ['critc_steps']"),
    (["--policy", "dp", "--set", "alpha=abc"], "alpha must be float"),
    (["--policy", "dp", "--set", "hierarchy={a: '0:3'}"], "belong to no level"),
])
def test_cli_bad_input_exits_2_and_writes_nothing(toy_root, tmp_path, capsys, args, message):
    out = tmp_path / "never"
    code = main([*args, "--dataset", str(toy_root), "--out", str(out)])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_cli_unknown_dataset_names_the_fix(tmp_path, capsys):
    code = main(["--policy", "dp", "--dataset", "wb50", "--out", str(tmp_path / "x")])
    assert code == 2
    err = capsys.readouterr().err
    assert "WB-50 is not on this machine" in err and "wb50-sim" in err


def test_cli_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "dp" in out and "r1_21dof" in out and "paper" in out
