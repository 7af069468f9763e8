"""The README's main job (`hvd-wrap demo`, run by scripts/run.sh) at the smallest sizes: the
whole path (generate WB-Sim's scarce regime, train IL and HVD side by side as child
`hvd-wrap train` processes, roll each out on the same scenes, print stage score and success
with intervals and HVD's paired differences) must keep working as the CLI and the engine move.
The full job trains the evidence cell's 16,000 policy steps; these train 3."""

import json
import os
import subprocess
from pathlib import Path

from hvd_adapters.cli import main

SMALL = ["--expert-episodes", "1", "--imperfect-episodes", "1", "--rollout-episodes", "1",
         "--critic-steps", "3", "--policy-steps", "3", "--eval-episodes", "2"]


def test_demo_trains_il_and_hvd_rolls_them_out_on_the_same_scenes_and_prints_pairs(
        tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), *SMALL, "--workers", "2"]) == 0
    demo = json.loads((out / "demo.json").read_text())
    assert demo["episodes_per_source"] == {"0": 1, "1": 1, "2": 1}
    assert set(demo["rows"]) == {"il_expert", "hvd"} and demo["too_short"] is True
    scenes = {}
    for method, row in demo["rows"].items():
        assert row["rollouts"] == 2 and row["seeds"] == [[0]]
        for key in ("success_rate", "stage_score"):
            lo, hi = row[f"{key}_ci95"]
            assert 0.0 <= lo <= row[key] <= hi <= 1.0
        run = out / method
        assert (run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
        report = json.loads((run / "eval_report.json").read_text())
        scenes[method] = [e["seed"] for e in report["tasks"]["CupUpright"]["episodes"]]
        assert json.loads((run / "config.json").read_text())["method"] == method
    assert scenes["hvd"] == scenes["il_expert"]  # paired: the same scenes for both
    d = demo["differences"]["il_expert"]
    assert d["pairs"] == [2] and d["seeds"] == [[0]]
    hvd, il = demo["rows"]["hvd"], demo["rows"]["il_expert"]
    assert abs(d["stage_score_difference"] - (hvd["stage_score"] - il["stage_score"])) < 1e-9
    # only the HVD run trained critics
    assert (out / "hvd" / "checkpoints" / "last" / "algorithm" / "q.safetensors").is_file()
    assert not (out / "il_expert" / "checkpoints" / "last" / "algorithm" / "q.safetensors").exists()
    printed = capsys.readouterr().out
    assert "stage score [95 % CI]" in printed and "HVD - IL (expert part), paired" in printed
    assert "too short to tell the methods apart" in printed


def test_demo_names_the_log_of_a_run_that_failed(tmp_path, capsys, monkeypatch):
    from hvd_adapters.sim import demo

    out = tmp_path / "demo"
    commands = demo.commands

    def refused(*args, **kwargs):  # a setting the child's config refuses: it exits 2
        train, evaluate = commands(*args, **kwargs)
        return [*train, "--set", "critic_lr=-1"], evaluate

    # (the demo's own counts are checked before any data are made: tests/test_probe_defects.py)
    monkeypatch.setattr(demo, "commands", refused)
    assert main(["demo", "--out", str(out), *SMALL, "--workers", "1"]) == 1
    err = capsys.readouterr().err
    assert "exited 2" in err and ".train.log" in err


def test_demo_refuses_a_folder_that_is_not_empty(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("user's file")
    assert main(["demo", "--out", str(out)]) != 0
    assert (out / "keep.txt").read_text() == "user's file"
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_run_sh_runs_the_evidence_cell_and_a_quick_smoke_run_on_request(tmp_path):
    """scripts/run.sh passes no counts (the demo's defaults: the evidence cell's) unless
    HVD_DEMO_QUICK is set; its `hvd-wrap demo` line seen through a stand-in venv."""
    root = Path(__file__).resolve().parents[1]
    fake = tmp_path / "repo"
    (fake / "scripts").mkdir(parents=True)
    (fake / "scripts" / "run.sh").write_text((root / "scripts" / "run.sh").read_text())
    (fake / "scripts" / "env.sh").write_text("true\n")
    (fake / ".venv" / "bin").mkdir(parents=True)
    hvd_wrap = fake / ".venv" / "bin" / "hvd-wrap"
    hvd_wrap.write_text('#!/usr/bin/env bash\necho "$@"\n')
    hvd_wrap.chmod(0o755)

    def args(**env) -> str:
        return subprocess.run(["bash", str(fake / "scripts" / "run.sh"), "OUT"], check=True,
                              capture_output=True, text=True,
                              env={**{k: v for k, v in os.environ.items()
                                      if k != "HVD_DEMO_QUICK"}, **env}).stdout.strip()

    assert args() == "demo --out OUT"
    assert args(HVD_DEMO_QUICK="1") == ("demo --out OUT --critic-steps 200 --policy-steps 1000 "
                                        "--eval-episodes 20")
