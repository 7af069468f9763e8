"""The README's main job (`hvd-wrap demo`, run by scripts/run.sh) at the smallest sizes: the
whole path (generate WB-Sim, train IL and HVD through the training CLI, roll both out, print the
table) must keep working as the CLI and the engine move."""

import json

from hvd_adapters.cli import main


def test_demo_trains_both_methods_rolls_them_out_and_writes_the_table(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--episodes", "2", "--critic-steps", "3",
                 "--policy-steps", "3", "--eval-episodes", "1", "--workers", "1"]) == 0
    results = json.loads((out / "demo.json").read_text())
    assert set(results) == {"il_expert", "hvd"}
    for method, result in results.items():
        assert 0.0 <= result["success_rate"] <= 1.0
        assert len(result["episodes"]) == 1
        run = out / method
        assert (run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
        assert (run / "eval_report.json").is_file()
    # the HVD run trained its critics, the IL run did not
    assert (out / "hvd" / "checkpoints" / "last" / "algorithm").is_dir()
    printed = capsys.readouterr().out
    assert "il_expert" in printed and "hvd" in printed and "success" in printed


def test_demo_refuses_a_folder_that_is_not_empty(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("user's file")
    assert main(["demo", "--out", str(out)]) != 0
    assert (out / "keep.txt").read_text() == "user's file"
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
