"""Evaluation harness (parallel rollouts, report) and the hvd-wrap sub-commands."""

from __future__ import annotations

import argparse
import json

from hvd_adapters.sim import commands
from hvd_adapters.sim.evaluate import ScriptedPolicyFactory, evaluate, format_report


def test_evaluate_expert_in_parallel_processes():
    rep = evaluate(
        ScriptedPolicyFactory("expert"), tasks=["CupUpright"], episodes_per_task=2, num_workers=2
    )
    t = rep["tasks"]["CupUpright"]
    assert t["success_rate"] == 1.0 and t["stage_score"] == 1.0 and len(t["episodes"]) == 2
    assert rep["average"]["success_rate"] == 1.0
    assert "CupUpright" in format_report(rep)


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
    assert args.func(args) == 1  # exists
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
