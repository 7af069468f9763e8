"""Evaluation harness (parallel rollouts, report) and the hvd-wrap sub-commands."""

from __future__ import annotations

import argparse
import json

import pytest

from hvd_adapters.sim import commands
from hvd_adapters.sim.evaluate import (
    ScriptedPolicyFactory,
    evaluate,
    format_report,
    wilson_interval,
)


def test_evaluate_expert_in_parallel_processes():
    rep = evaluate(
        ScriptedPolicyFactory("expert"), tasks=["CupUpright"], episodes_per_task=2, num_workers=2
    )
    t = rep["tasks"]["CupUpright"]
    assert t["success_rate"] == 1.0 and t["stage_score"] == 1.0 and len(t["episodes"]) == 2
    assert rep["average"]["success_rate"] == 1.0
    lo, hi = t["success_ci95"]  # 2 of 2: the interval still admits a lower rate
    assert lo == pytest.approx(0.342, abs=1e-3) and hi == 1.0
    assert "CupUpright" in format_report(rep) and "[0.34, 1.00]" in format_report(rep)


def test_wilson_interval_stays_in_0_1_and_is_not_zero_width_at_the_ends():
    assert wilson_interval(0, 30) == (0.0, pytest.approx(0.1135, abs=1e-3))
    lo, hi = wilson_interval(11, 30)
    assert lo < 11 / 30 < hi and hi - lo == pytest.approx(0.334, abs=0.01)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_evaluate_reports_per_stage_means():
    rep = evaluate(
        ScriptedPolicyFactory("stand-in", seed=1),
        tasks=["WipeBoard"],
        episodes_per_task=2,
        num_workers=1,
    )
    t = rep["tasks"]["WipeBoard"]
    assert len(t["stage_means"]) == 3 and len(t["stage_names"]) == 3
    assert 0.0 <= t["stage_score"] <= 1.0


def _parser():
    p = argparse.ArgumentParser()
    commands.register(p.add_subparsers(dest="cmd", required=True))
    return p


def test_cli_make_dataset_stats_and_eval(tmp_path, capsys):
    p = _parser()
    out = tmp_path / "ds"
    args = p.parse_args(
        ["make-dataset", "wb50-sim", "--size", "tiny", "--out", str(out), "--tasks", "CupUpright"]
    )
    assert args.func(args) == 0 and (out / "meta" / "info.json").exists()
    args = p.parse_args(["make-dataset", "wb50-sim", "--size", "tiny", "--out", str(out)])
    assert args.func(args) == 2  # exists: bad input, as every hvd-wrap command reports it
    args = p.parse_args(
        ["stats", str(out), "--plot", str(tmp_path / "s.png"), "--json", str(tmp_path / "s.json")]
    )
    assert args.func(args) == 0 and (tmp_path / "s.png").exists()
    assert "C_final" in capsys.readouterr().out
    rep = tmp_path / "ev.json"
    args = p.parse_args(
        [
            "eval",
            "--policy",
            "expert",
            "--tasks",
            "CupUpright",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--out",
            str(rep),
        ]
    )
    assert args.func(args) == 0
    assert json.loads(rep.read_text())["tasks"]["CupUpright"]["success_rate"] == 1.0


def test_trained_checkpoint_rolls_out_and_its_summary_shows_it(tmp_path):
    """hvd-wrap on a simulated dataset, then `hvd-wrap eval --policy-checkpoint RUN`."""
    import json

    from hvd_adapters.cli import main

    data = tmp_path / "ds"
    assert main(["make-dataset", "wb50-sim", "--size", "tiny", "--out", str(data),
                 "--tasks", "CupUpright"]) == 0
    run = tmp_path / "run"
    assert main(["--policy", "dp", "--dataset", str(data), "--out", str(run),
                 "--set", "critic_preset=tiny", "--set", "critic_steps=2", "--set",
                 "policy_steps=2", "--set", "critic_chunk_size=4",
                 "--set", "policy_options={preset: tiny}",
                 "--set", "progress=false"]) == 0
    assert main(["eval", "--policy-checkpoint", str(run), "--tasks", "CupUpright",
                 "--episodes", "1", "--workers", "1"]) == 0
    report = json.loads((run / "eval_report.json").read_text())
    assert len(report["tasks"]["CupUpright"]["episodes"]) == 1
    summary = json.loads((run / "summary.json").read_text())
    assert 0.0 <= summary["evaluation"]["success_rate"] <= 1.0
    assert "evaluation: success_rate" in (run / "summary.md").read_text()


def test_point_cloud_policy_gets_a_point_cloud_env(tmp_path):
    """A policy that reads a point cloud (WB-VIMA) says so, and the evaluator builds the env
    with it; without one, the policy names the missing key instead of a shape error."""
    import numpy as np
    import pytest

    from hvd_adapters.cli import main
    from hvd_adapters.sim.commands import _CheckpointPolicyFactory
    from hvd_adapters.sim.dataset import make_dataset
    from hvd_adapters.sim.env import WBSimEnv
    from hvd_adapters.wrap import load_policy_for_rollout

    data = make_dataset(tmp_path / "ds", size=1, tasks=["CupUpright"], point_cloud=True,
                        n_points=128, episodes_per_source={0: 1, 1: 0, 2: 1}, log=lambda *_: None)
    run = tmp_path / "run"
    assert main(["--policy", "wbvima", "--dataset", str(data), "--out", str(run),
                 "--set", "method=il_all", "--set", "policy_steps=2", "--set",
                 "critic_chunk_size=4",
                 "--set", "policy_options={preset: tiny}", "--set", "progress=false"]) == 0
    policy = load_policy_for_rollout(str(run))
    needs = policy.observation_requirements()
    assert needs == {"cameras": False, "point_cloud": True, "n_points": 128}
    env = WBSimEnv("CupUpright")
    obs, _ = env.reset(seed=0)
    policy.reset()
    with pytest.raises(KeyError, match="observation.point_cloud"):
        policy.select_action(obs)
    report = evaluate(_CheckpointPolicyFactory(str(run)), tasks=["CupUpright"], episodes_per_task=1,
                      num_workers=1, max_steps=3)
    assert report["tasks"]["CupUpright"]["episodes"][0]["length"] == 3
    assert np.isfinite(report["tasks"]["CupUpright"]["stage_score"])


def test_cli_make_dataset_with_fixed_episode_counts(tmp_path, capsys):
    import pytest

    from hvd_adapters.cli import main

    out = tmp_path / "ds"
    assert main(["make-dataset", "wb50-sim", "--out", str(out), "--tasks", "CupUpright",
                 "--episodes-per-source", "0=1,1=0,2=1"]) == 0
    meta = json.loads((out / "meta" / "wbsim_episodes.json").read_text())
    assert [e["source"] for e in meta["episodes"]] == [0, 2]
    with pytest.raises(SystemExit):
        main(["make-dataset", "wb50-sim", "--out", str(tmp_path / "x"), "--size", "huge"])
    assert "a number of expert episodes" in capsys.readouterr().err
