"""The README's main job (`hvd-wrap demo`, run by scripts/run.sh) at the smallest sizes: the
whole path (generate WB-Sim's scarce regime, train IL, %BC and HVD as child `hvd-wrap train`
processes, roll each out, print the table with intervals) must keep working as the CLI and the
engine move."""

import json

from hvd_adapters.cli import main

SMALL = ["--expert-episodes", "1", "--imperfect-episodes", "1", "--rollout-episodes", "1",
         "--critic-steps", "3", "--policy-steps", "3", "--eval-episodes", "1"]


def test_demo_trains_three_methods_rolls_them_out_and_prints_intervals(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), *SMALL, "--workers", "2"]) == 0
    demo = json.loads((out / "demo.json").read_text())
    assert demo["episodes_per_source"] == {"0": 1, "1": 1, "2": 1}
    assert set(demo["rows"]) == {"il_expert", "pct_bc", "hvd"}
    for method, row in demo["rows"].items():
        assert row["rollouts"] == 1 and row["successes"] in (0, 1)
        lo, hi = row["ci95"]
        assert 0.0 <= lo <= row["success_rate"] <= hi <= 1.0 and hi - lo > 0.5
        run = out / method
        assert (run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
        assert (run / "eval_report.json").is_file()
        assert json.loads((run / "config.json").read_text())["method"] == method
    # only the HVD run trained critics
    assert (out / "hvd" / "checkpoints" / "last" / "algorithm" / "q.safetensors").is_file()
    assert not (out / "il_expert" / "checkpoints" / "last" / "algorithm" / "q.safetensors").exists()
    printed = capsys.readouterr().out
    assert "95 % CI" in printed and "%BC" in printed and "HVD (all data)" in printed


def test_demo_names_the_log_of_a_run_that_failed(tmp_path, capsys):
    out = tmp_path / "demo"
    # a step count the config refuses makes the child `hvd-wrap train` exit 2
    assert main(["demo", "--out", str(out), *SMALL, "--critic-steps", "-1",
                 "--workers", "1"]) == 1
    err = capsys.readouterr().err
    assert "exited 2" in err and ".train.log" in err


def test_demo_refuses_a_folder_that_is_not_empty(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("user's file")
    assert main(["demo", "--out", str(out)]) != 0
    assert (out / "keep.txt").read_text() == "user's file"
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
