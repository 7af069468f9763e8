"""Evaluation harness (parallel rollouts, report) and the hvd-wrap sub-commands."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from hvd_adapters.sim import commands
from hvd_adapters.sim.evaluate import (
    ScriptedPolicyFactory,
    evaluate,
    format_report,
    hierarchical_means,
    paired_differences,
    paired_scenes,
    row_statistics,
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


# ---- paired statistics over (training seed, scene) -----------------------------------------
def _row(values_by_seed: dict[int, list[tuple[bool, float]]]) -> dict[int, list[dict]]:
    """{training seed: episode records}, scene k of seed s at episode seed 1000 * s + k."""
    return {s: [{"seed": 1000 * s + k, "success": won, "score": score}
                for k, (won, score) in enumerate(values)] for s, values in values_by_seed.items()}


def test_identical_rows_differ_by_zero_with_a_zero_width_interval():
    rng = np.random.default_rng(3)
    row = _row({s: [(bool(rng.random() < 0.3), float(rng.random())) for _ in range(50)]
                for s in (1, 2, 3)})
    d = paired_differences([(row, row)])
    assert d["success_difference"] == 0.0 and d["success_difference_ci95"] == [0.0, 0.0]
    assert d["stage_score_difference"] == 0.0 and d["stage_score_difference_ci95"] == [0.0, 0.0]
    assert d["seeds"] == [[1, 2, 3]] and d["pairs"] == [150]


def test_a_constant_stage_difference_is_measured_exactly_whatever_the_scenes_spread():
    rng = np.random.default_rng(4)
    b = {s: [(bool(rng.random() < 0.2), float(rng.random()) * 0.8) for _ in range(40)]
         for s in (1, 2)}
    a = {s: [(won, score + 0.1) for won, score in values] for s, values in b.items()}
    d = paired_differences([(_row(a), _row(b))])
    assert d["stage_score_difference"] == pytest.approx(0.1)
    assert d["stage_score_difference_ci95"] == pytest.approx([0.1, 0.1])
    assert d["success_difference"] == 0.0
    # unpaired, the same rows' intervals hold the scenes' spread
    stats = row_statistics([_row(a)])
    lo, hi = stats["stage_score_ci95"]
    assert lo < stats["stage_score"] < hi and hi - lo > 0.1


def test_pairs_are_formed_by_training_seed_and_scene_only():
    a = _row({1: [(True, 1.0), (False, 0.5)], 2: [(True, 1.0)]})
    b = _row({1: [(False, 0.0)], 3: [(False, 0.0)]})
    pairs = paired_scenes(a, b)
    assert list(pairs) == [1]  # seed 2 and 3 are one row's only; seed 1 shares scene 1000
    assert pairs[1].tolist() == [[1.0, 1.0]]
    assert paired_differences([(a, _row({3: [(False, 0.0)]}))]) is None


def test_the_hierarchical_bootstrap_counts_the_spread_between_training_seeds():
    """Seeds that disagree widen the interval past the one of seeds that agree, at the same
    pooled rate."""
    agree = _row({s: [(k % 2 == 0, 0.5) for k in range(60)] for s in (1, 2, 3)})
    disagree = _row({1: [(True, 0.9)] * 60, 2: [(False, 0.1)] * 60,
                     3: [(k % 2 == 0, 0.5) for k in range(60)]})
    one, spread = row_statistics([agree]), row_statistics([disagree])
    assert one["success_rate"] == spread["success_rate"] == pytest.approx(0.5)
    width = [s["success_rate_ci95"][1] - s["success_rate_ci95"][0] for s in (one, spread)]
    assert width[1] > 2 * width[0]
    assert spread["stage_score_ci95"][1] - spread["stage_score_ci95"][0] > 0.3
    assert one["stage_score_ci95"] == [0.5, 0.5]
    assert row_statistics([disagree]) == spread  # deterministic: a seeded generator
    lo, hi = one["success_ci95_wilson"]
    assert lo < 0.5 < hi
    draws = hierarchical_means([np.ones((3, 2)), np.zeros((1, 2))], np.random.default_rng(0),
                               reps=500)
    assert draws.shape == (500, 2) and 0 < draws.mean() < 1
    # two tasks: the mean over them, each bootstrapped on its own
    both = row_statistics([agree, disagree])
    assert both["stage_score"] == pytest.approx(0.5) and both["seeds"] == [[1, 2, 3]] * 2
    assert "success_ci95_wilson" not in both
    assert row_statistics([{}]) is None


def test_two_policies_rolled_out_with_one_seed_meet_the_same_scenes():
    """evaluate's episode records name their scene's seed: the same for every policy given the
    same evaluation seed, so their episodes pair by it."""
    reps = [evaluate(ScriptedPolicyFactory(kind), tasks=["CupUpright"], episodes_per_task=2,
                     num_workers=1, seed=5, max_steps=5)["tasks"]["CupUpright"]["episodes"]
            for kind in ("expert", "stand-in")]
    assert [e["seed"] for e in reps[0]] == [e["seed"] for e in reps[1]]
    assert len(paired_scenes({5: reps[0]}, {5: reps[1]})[5]) == 2
    other = evaluate(ScriptedPolicyFactory("expert"), tasks=["CupUpright"], episodes_per_task=2,
                     num_workers=1, seed=6, max_steps=5)["tasks"]["CupUpright"]["episodes"]
    assert not {e["seed"] for e in other} & {e["seed"] for e in reps[0]}
