"""`hvd-wrap explain`: the credit-assignment plots and Table 11 on a small trained run."""

import csv

import pytest

from hvd_adapters.cli import main

TINY = ["--set", "critic_preset=tiny", "--set", "critic_steps=8", "--set", "policy_steps=2",
        "--set", "critic_chunk_size=4", "--set", "policy_options={preset: tiny}", "--set",
        "progress=false", "--set", "log_freq=2"]


@pytest.fixture(scope="module")
def runs(toy_root, tmp_path_factory):
    base = tmp_path_factory.mktemp("explain")
    assert main(["--policy", "dp", "--dataset", str(toy_root), "--out", str(base / "hvd"),
                 *TINY]) == 0
    assert main(["--policy", "dp", "--dataset", str(toy_root), "--out", str(base / "flat"),
                 "--set", "hierarchy=flat", *TINY]) == 0
    return base


def test_explain_writes_plot_and_tables(runs, toy_data):
    assert main(["explain", str(runs / "hvd"), "--episode", "2", "--compare",
                 str(runs / "flat")]) == 0
    out = runs / "hvd" / "explain"
    png = (out / "episode_2.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    rows = list(csv.DictReader(open(out / "episode_2.csv")))
    length = int(toy_data.episode_end[2] - toy_data.episode_start[2])
    assert len(rows) == length
    levels = ("base", "torso", "arms")
    assert set(rows[0]) == {"frame", "stage", *levels, "flat", *(f"u_{n}" for n in levels),
                            *(f"delta_{n}" for n in levels)}
    assert all(float(r["arms"]) > 0 for r in rows)
    for r in rows:  # the increments sum to the whole-body advantage, the first is u_1
        assert sum(float(r[f"delta_{n}"]) for n in levels) == pytest.approx(
            float(r["u_arms"]), abs=1e-5)
        assert float(r["delta_base"]) == pytest.approx(float(r["u_base"]), abs=1e-6)
    table = list(csv.DictReader(open(out / "stage_weights.csv")))
    stages = {(r["task"], r["stage"]) for r in table}
    assert len(table) == 3 * len(stages)  # one row per stage and level
    assert {r["level"] for r in table} == {"base", "torso", "arms"}


def test_explain_refuses_a_missing_episode(runs, capsys):
    assert main(["explain", str(runs / "hvd"), "--episode", "999"]) == 2
    assert "episode 999 does not exist" in capsys.readouterr().err


def test_run_report_has_curves(runs):
    summary = (runs / "hvd" / "summary.md").read_text()
    assert "training curves" in summary
    assert (runs / "hvd" / "curves.png").read_bytes()[:4] == b"\x89PNG"
