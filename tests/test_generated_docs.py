"""The generated pages are their generators' output over the committed inputs: docs/EVIDENCE.md,
docs/EVIDENCE_CREDIT.md, benchmarks/results/INDEX.md and README.md's generated blocks
(benchmarks/report.py, from benchmarks/results/*.json), and docs/SETTINGS.md
(scripts/settings_reference.py, from the config dataclasses). Each is regenerated in-process
and compared as text with the committed file, so a new result, a changed setting or a hand
edit of a generated page fails here until the generator is run again. Every results JSON
records the commit, command and defaults' digest that produced it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO / "scripts"))

import common  # noqa: E402
import report  # noqa: E402
import settings_reference  # noqa: E402


def stale(path: str, generated: str, command: str) -> str | None:
    committed = (REPO / path).read_text()
    if committed == generated:
        return None
    lines = [(n, a, b) for n, (a, b) in enumerate(
        zip(committed.splitlines(), generated.splitlines(), strict=False), 1) if a != b]
    where = (f"first difference at line {lines[0][0]}:\n  committed: {lines[0][1][:160]}\n"
             f"  generated: {lines[0][2][:160]}" if lines else "the lengths differ")
    return f"{path} is stale: run {command} ({where})"


def test_the_evidence_pages_are_report_py_output(tmp_path):
    assert report.main(["--root", str(tmp_path)]) == 0
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert written == sorted([report.EVIDENCE, report.CREDIT, report.INDEX, report.PERFORMANCE,
                              report.README])
    problems = [stale(path, (tmp_path / path).read_text(), report.COMMAND) for path in written]
    assert not any(problems), "\n".join(p for p in problems if p)


def test_the_settings_reference_is_settings_reference_py_output():
    problem = stale("docs/SETTINGS.md", settings_reference.page(), settings_reference.COMMAND)
    assert problem is None, problem


def test_the_settings_reference_lists_every_setting_of_train_help():
    page = (REPO / "docs" / "SETTINGS.md").read_text()
    from hvd_adapters.config import setting_rows

    names = [name for name, *_ in setting_rows()]
    assert {"method", "weighting", "policy_sampling", "policy.device", "critic.dropout"} <= set(
        names)
    assert all(f"| `{name}` |" in page for name in names)


def test_a_stale_or_hand_edited_page_is_caught():
    """The comparison is not vacuous: a changed figure in a generated block or page differs."""
    readme = (REPO / "README.md").read_text()
    pages = report.pages()
    edited = readme.replace("<!-- report.py: end evidence -->",
                            "| HVD | 0.99 |\n<!-- report.py: end evidence -->")
    assert stale("README.md", pages["README.md"], report.COMMAND) is None
    assert "run python benchmarks/report.py" in stale("README.md", edited, report.COMMAND)
    assert report.with_blocks(edited, report.readme_blocks()) == pages["README.md"]
    changed = pages[report.EVIDENCE].replace("0.26 [0.18, 0.35]", "0.29 [0.18, 0.35]", 1)
    assert "run python benchmarks/report.py" in stale(report.EVIDENCE, changed, report.COMMAND)


def test_a_readme_without_the_block_markers_is_refused():
    with pytest.raises(SystemExit, match="report.py: evidence"):
        report.with_blocks("# README without blocks\n", {"evidence": "table"})


def test_a_results_file_no_section_reads_is_refused(tmp_path, monkeypatch):
    results = tmp_path / "results"
    shutil.copytree(report.RESULTS, results)
    (results / "new_benchmark.json").write_text(json.dumps({"command": "python x.py"}))
    monkeypatch.setattr(report, "RESULTS", results)
    with pytest.raises(SystemExit, match="new_benchmark.json"):
        report.pages()


def test_the_readme_calls_only_todays_generator_figures_todays(tmp_path, monkeypatch):
    results = tmp_path / "results"
    shutil.copytree(report.RESULTS, results)
    path = results / report.GENERATOR3_REPORT
    data = json.loads(path.read_text())
    for run in data["runs"]:
        run["data_version"] = 2
    path.write_text(json.dumps(data))
    monkeypatch.setattr(report, "RESULTS", results)
    with pytest.raises(SystemExit, match="generator version"):
        report.todays_report()


def test_seeds_to_exclude_zero_scales_the_interval_by_one_over_root_seeds():
    def diff(value, lo, hi, seeds=(1, 2)):
        return {"difference": value, "ci95_bootstrap": [lo, hi], "seeds": [list(seeds)],
                "minus_seeds": [list(seeds)]}
    # half-width 0.2 over a difference of 0.1 at 2 seeds: 2 x (0.2 / 0.1)^2 = 8 seeds
    assert "about 8 seeds" in report.seeds_to_exclude_zero(diff(0.1, -0.1, 0.3))
    assert "about 8 seeds" in report.seeds_to_exclude_zero(diff(-0.1, -0.3, 0.1))
    assert report.seeds_to_exclude_zero(diff(0.2, 0.05, 0.35)) == "excludes 0"
    assert report.seeds_to_exclude_zero(diff(-0.2, -0.35, -0.05)) == "excludes 0"
    assert "no difference" in report.seeds_to_exclude_zero(diff(0.0, -0.1, 0.1))
    assert "lower bound" in report.seeds_to_exclude_zero(diff(0.1, -0.1, 0.3, seeds=(1,)))


@pytest.mark.parametrize("path", sorted((REPO / "benchmarks" / "results").glob("*.json")),
                         ids=lambda p: p.name)
def test_every_results_file_records_what_produced_it(path):
    data = json.loads(path.read_text())
    assert len(data.get("commit", "").split("+")[0]) == 40, "commit: a full git hash"
    assert data.get("command", "").startswith(("python ", "hvd-wrap ")), data.get("command")
    assert len(data.get("settings_digest", "")) == 12


def test_write_results_records_commit_command_and_defaults_digest(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["benchmarks/x.py", "--flag", "a b"])
    out = tmp_path / "sub" / "x.json"
    common.write_results(out, {"rows": [1]})
    data = json.loads(out.read_text())
    assert data["rows"] == [1]
    assert data["command"] == "python benchmarks/x.py --flag 'a b'"
    assert data["settings_digest"] == common.defaults_digest()
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    if head.returncode == 0:
        assert data["commit"].split("+")[0] == head.stdout.strip()
    common.write_results(out, {"command": "python given.py"})  # the payload's own wins
    assert json.loads(out.read_text())["command"] == "python given.py"


def _partial_grid() -> dict:
    """The grid's results file (evidence.grid_payload) with DP's Cup Upright IL, HVD and flat
    critic measured on seeds 1-2 only: HVD's stage score +0.1 on every scene."""
    import evidence

    jobs = evidence.grid_jobs("all")
    results = {}
    for j in jobs:
        row, task = j.labels["method"], j.labels["task"]
        if task != "CupUpright" or j.labels["backbone"] != "dp" or j.seed == 3 or row not in (
                "il_expert", "hvd", "hvd_flat"):
            continue
        eps = [{"seed": k, "success": k % 4 == 0, "score": 0.2 + 0.1 * (row == "hvd")}
               for k in range(100)]
        results[j.key] = {"key": j.key, "tasks": {task: {"episodes": 100,
                                                         "episode_records": eps}}}
    return {**common.provenance(), **evidence.grid_payload(jobs, results, "evidence", (1, 2, 3))}


def test_the_grid_renders_with_cells_not_run_and_is_a_section_of_the_evidence_page():
    data = _partial_grid()
    section = report.grid_section(data)
    assert "### Every cell" in section and report.GRID_COMMAND in section
    assert "dp CupUpright il_expert (seed 3)" in section  # named as not run yet
    assert "dp WipeBoard hvd (seeds 1-3)" in section
    assert "| CupUpright | advantage-conditioned, per part | - | - | - |" in section
    table = report.grid_default_table(data, "dp")
    assert "| **HVD, per-part weights (increment credit) - IL (expert part)**, stage score, " \
           "paired | +0.10 [+0.10, +0.10] | - | - |" in table
    assert "| mean of CupUpright, WipeBoard |" in table
    assert "WB-VIMA" in report.grid_default_table(data, "wbvima_state")
    # the committed grid file is a section's: the evidence page and the index read it
    assert report.GRID_REPORT not in report.unread_results()
    assert f"`{report.GRID_REPORT}`" in report.index_page()
    assert "### Defaults chosen by the grid" in report.section_grid()
