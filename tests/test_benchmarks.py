"""The benchmark machinery (benchmarks/common.py, tables.py): mixes, job scripts, reuse, reports."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import common  # noqa: E402
import tables  # noqa: E402


@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.8])
def test_expert_fraction_mix_keeps_the_total_and_wb50_ratio(fraction):
    mix = dict(common.expert_fraction_mix(100, fraction))
    assert sum(mix.values()) == 100 and mix[0] == round(100 * fraction)
    assert abs(mix[1] / (mix[1] + mix[2]) - 0.146 / (0.146 + 0.417)) < 0.02


def test_tables_share_runs_and_differ_in_settings():
    t1, t2, ab = (tables.table1_jobs("cpu"), tables.table2_jobs("cpu"), tables.ablation_jobs("cpu"))
    hvd = [j for j in t1 if j.policy == "dp" and j.labels["method"] == "hvd"][0]
    assert hvd.key in {j.key for j in t2} and hvd.key in {j.key for j in ab}
    keys = [j.key for j in t1 + tables.table14_jobs("cpu")]
    assert len(keys) == len(set(keys))
    flat = [j for j in t2 if j.labels["method"] == "hvd_flat"][0]
    assert flat.settings["hierarchy"] == "flat" and flat.fingerprint() != hvd.fingerprint()
    pi0 = [j for j in t1 if j.policy == "pi0"][0]
    assert pi0.data.cameras and not pi0.data.point_cloud
    assert {j.data.name for j in tables.table14_jobs("cpu")} == {
        "CupUpright_n100_x20",
        "CupUpright_n100_x50",
        "CupUpright_n100_x80",
    }


def test_a_run_on_another_generators_data_is_not_reused(monkeypatch):
    from hvd_adapters.sim import dataset

    job = tables.table1_jobs("quick", ("dp",), ("hvd",))[0]
    now = job.fingerprint()
    monkeypatch.setattr(dataset, "GENERATOR_VERSION", dataset.GENERATOR_VERSION + 1)
    assert job.fingerprint() != now


def test_job_script_quotes_paths_and_reuse_needs_the_same_settings(tmp_path):
    work = tmp_path / "work dir"
    job = tables.table1_jobs("quick", ("dp",), ("hvd",))[0]
    script = job.script(work)
    assert (
        f"'{work}/runs/{job.key}'" in script and "--set 'policy_options.preset=\"cpu\"'" in script
    )
    runs = work / "runs"
    runs.mkdir(parents=True)
    (runs / f"{job.key}.job.json").write_text(json.dumps({"fingerprint": job.fingerprint()}))
    (runs / f"{job.key}.times").write_text("0 10 15\n")
    episodes = [{"score": 0.5, "failure": None}, {"score": 1.0, "failure": None}]
    (runs / f"{job.key}.eval.json").write_text(
        json.dumps(
            {
                "tasks": {
                    "CupUpright": {
                        "success_rate": 0.5,
                        "stage_score": 0.75,
                        "stage_means": [1.0, 0.5],
                        "episodes": episodes,
                    }
                }
            }
        )
    )
    res = common.job_result(job, work)
    assert res["train_wall_s"] == 10 and res["eval_wall_s"] == 5
    assert common.cell(res, "CupUpright") == "0.75 ± 0.25"
    other = tables.table1_jobs("quick", ("dp",), ("hvd_flat",))[0]
    other.key = job.key  # same folder, other settings: not a finished result of `other`
    assert common.job_result(other, work) is None
    assert common.cell({"skipped": "budget"}, "CupUpright") == "skipped"
    assert common.cell({"error": "exit 1"}, "CupUpright") == "failed"


def _tiny_wbsim_run(tmp_path) -> tuple[Path, Path]:
    """(dataset, HVD run folder): a tiny dp run on a 4-episode WB-Sim dataset of every source."""
    from hvd_adapters.cli import main
    from hvd_adapters.sim.dataset import make_dataset

    data = make_dataset(tmp_path / "ds", tasks=["CupUpright"],
                        episodes_per_source={0: 1, 1: 2, 2: 1}, log=lambda *_: None)
    run = tmp_path / "run"
    assert main(["--policy", "dp", "--dataset", str(data), "--out", str(run),
                 "--set", "critic_preset=tiny", "--set", "critic_steps=2",
                 "--set", "policy_steps=1",
                 "--set", "critic_chunk_size=4", "--set", "policy_options={preset: tiny}",
                 "--set", "progress=false"]) == 0
    return data, run


def test_credit_assignment_report_on_a_tiny_run(tmp_path):
    """benchmarks/credit.py reads the sim's ground truth in the run's own frame order, for both
    level credits."""
    import credit
    import numpy as np

    data, run = _tiny_wbsim_run(tmp_path)
    out = credit.analyse(run)
    assert out["levels"] == ["base", "torso", "arms"]
    assert out["chunks_clean"] > 0
    for mode in credit.MODES:
        for level in out["levels"]:
            for value in out["credit"][mode]["auc"][level].values():
                assert value is None or 0.0 <= value <= 1.0
    # the base level's two credits are one (delta_1 = u_1)
    assert out["credit"]["paper"]["auc"]["base"] == out["credit"]["increment"]["auc"]["base"]
    # every branching episode's twin chunks pair rows of the same frame at the same state
    pairs = credit.branch_pairs(credit.run_frames(run)[1], chunk=4)
    frames = credit.run_frames(run)[1]
    for mistake, twin in pairs.values():
        assert torch.equal(frames.state[mistake], frames.state[twin])
    assert set(out["paired"]["increment"]) == set(out["levels"])
    # by episode outcome: WB-Sim's per-episode record, matched through the dataset's indices
    frames = credit.run_frames(run)[1]
    succeeded = credit.episode_success(frames)
    assert succeeded is not None and len(succeeded) == frames.num_frames
    record = {e["episode_index"]: e["success"] for e in json.loads(
        (data / "meta" / "wbsim_episodes.json").read_text())["episodes"]}
    for e in range(frames.num_episodes):
        rows = slice(int(frames.episode_start[e]), int(frames.episode_end[e]))
        assert set(succeeded[rows].tolist()) == {record[int(frames.episode_index[e])]}
    outcome = out["outcome"]
    assert sum(outcome["episodes"].values()) == 3  # the non-expert episodes
    assert set(outcome["auc_weight_run"]) == set(out["levels"])
    # the ground-truth credit's AUC is the one of -1 on chunks holding an uncorrected mistake
    holds, _, _ = credit.mistake_chunks(credit.read_run(run)[1], chunk=4)
    won = (frames.source.numpy() != 0) & succeeded
    lost = (frames.source.numpy() != 0) & ~succeeded
    expected = credit.auc(-holds[won].any(1).astype(float), -holds[lost].any(1).astype(float))
    assert outcome["auc_ground_truth"]["every_mistake_chunk"] == credit._round(expected)
    assert "ground-truth credit" in credit.table([out])
    assert "AUC" in credit.table([out])
    (data / "meta" / "wbsim_episodes.json").unlink()
    assert credit.episode_success(credit.run_frames(run)[1]) is None
    assert credit.analyse(run)["outcome"] is None
    assert credit.auc(np.array([1.0, 2.0]), np.array([0.0])) == 1.0
    assert credit.auc(np.array([1.0]), np.array([1.0])) == 0.5


def test_chunk_holds_reads_a_chunk_of_frames_within_its_episode():
    import credit
    import numpy as np

    class Episodes:  # two episodes of 4 frames
        num_episodes = 2
        episode_start = np.array([0, 4])
        episode_end = np.array([4, 8])

    flags = np.zeros((8, 1), bool)
    flags[2] = flags[4] = True
    held = credit.chunk_holds(flags, Episodes, chunk=2)[:, 0]
    assert held.tolist() == [False, True, True, False, True, False, False, False]


def test_mistake_chunks_count_a_corrected_mistake_as_neither_clean_nor_erring():
    """credit.mistake_chunks, which credit.py and weighting.py both read: a chunk that holds a
    corrected mistake is neither clean nor erring; an uncorrected one errs from its onset on."""
    import credit
    import numpy as np

    class Episodes:  # one episode of 8 frames: arms err at 1 (corrected), base errs from 5 on
        num_episodes = 1
        episode_start = np.array([0])
        episode_end = np.array([8])
        columns = {"error_part": torch.tensor([-1, 2, -1, -1, -1, 0, 0, 0]),
                   "error_corrected": torch.tensor([-1, 1, -1, -1, -1, 0, 0, 0])}

    holds, onset, clean = credit.mistake_chunks(Episodes, chunk=2)
    assert clean.tolist() == [False, False, True, True, False, False, False, False]
    assert holds[:, 0].tolist() == [False] * 4 + [True] * 4
    assert not holds[:, 1:].any()  # the corrected arms mistake is not counted
    assert onset[:, 0].tolist() == [False, False, False, False, True, True, False, False]
    del Episodes.columns["error_corrected"]  # older data: every mistake counts as uncorrected
    assert credit.mistake_chunks(Episodes, chunk=2)[0][:, 2].tolist() == [True, True] + [False] * 6


def test_critic_probe_scores_alternatives_at_the_same_states(tmp_path):
    """benchmarks/critic_probe.py: every alternative is scored at its own state; noise on one
    level's dims leaves every earlier level's Q exactly as it was (Q_j reads a_<=j only)."""
    import critic_probe

    _, run = _tiny_wbsim_run(tmp_path)
    out = critic_probe.probe(run, states=8, policy_samples=2)
    assert out["levels"] == ["base", "torso", "arms"]
    assert set(out["sources"]) == {"expert", "imperfect", "rollout"}
    for res in out["sources"].values():
        assert {"noise 0.3", "offset 1.0", "later chunk", "other episode",
                "policy sample"} <= set(res["win"])
        for name in res["win"]:
            assert all(0.0 <= w <= 1.0 for w in res["win"][name].values())
        for j, level in enumerate(out["levels"]):
            for earlier in out["levels"][:j]:
                assert res["win"][f"{level} only"][earlier] == 0.5
                assert res["gap"][f"{level} only"][earlier] == 0.0
    assert "policy sample" in critic_probe.table([out])
    # "<level> only" changes that level's dims and no others
    import torch

    policy, data = critic_probe.run_frames(run)
    batches = critic_probe.batch_maker(policy, data)
    rows = torch.arange(4)
    a = batches.chunk_actions(rows)
    dims = [list(lv.dims) for lv in policy.hierarchy.levels]
    alts = critic_probe.alternatives(a, rows, batches, dims, out["levels"],
                                     torch.Generator().manual_seed(0))
    for level, level_dims in zip(out["levels"], dims, strict=True):
        changed = (alts[f"{level} only"] != a).any(dim=(0, 1))
        assert sorted(torch.nonzero(changed).flatten().tolist()) == sorted(level_dims)


def test_evidence_cells_pool_seeds_with_a_wilson_interval():
    import evidence

    lo, hi = evidence.wilson(0, 30)
    assert lo == 0.0 and hi == pytest.approx(0.1135, abs=1e-3)
    lo, hi = evidence.wilson(11, 30)
    assert lo < 11 / 30 < hi and hi - lo == pytest.approx(0.334, abs=0.01)
    jobs = evidence.jobs_for(["CupUpright"], ["scarce", "plentiful"], evidence.CORE, (1, 2, 3))
    assert len(jobs) == 2 * len(evidence.CORE) * 3 and len({j.key for j in jobs}) == len(jobs)
    scarce = [j for j in jobs if j.labels["regime"] == "scarce"]
    assert all(dict(j.data.episodes_per_source or ()) == {0: 10, 1: 30, 2: 40} for j in scarce)
    paper = next(j for j in jobs if j.labels["method"] == "hvd_paper")
    assert paper.settings["weighting"] == "paper"
    results = {j.key: {"tasks": {"CupUpright": {"success_rate": 0.5, "episodes": 30,
                                                "stage_score": 0.6}}}
               for j in jobs if j.labels["method"] == "il_expert"}
    cells = {(c["regime"], c["row"]): c for c in evidence.pooled(jobs, results)}
    pooled = cells[("scarce", "il_expert")]
    assert pooled["successes"] == 45 and pooled["rollouts"] == 90 and pooled["seeds"] == [1, 2, 3]
    assert pooled["by_seed"][2] == {"successes": 15, "rollouts": 30}
    lo, hi = pooled["ci95_bootstrap"]
    assert lo < 0.5 < hi
    # seeds that disagree widen the bootstrap interval past the pooled Wilson one
    wide = evidence.bootstrap_interval([(0, 30), (30, 30), (15, 30)])
    assert wide[1] - wide[0] > evidence.wilson(45, 90)[1] - evidence.wilson(45, 90)[0]
    text = evidence.table(list(cells.values()))
    assert "0.50 / 0.50 / 0.50" in text and "Not run (no finished run of these seeds): " in text
    assert "CupUpright scarce hvd;" in text and "| CupUpright | scarce | HVD" not in text
    assert cells[("scarce", "hvd")]["success_rate"] is None
    assert evidence.differences(list(cells.values())) == []  # no HVD cell to compare yet
    # HVD's seeds at 0.2, 0.5 and 0.8: HVD - IL 0.0 on the mean, an interval wide with the seeds
    rates = iter([0.2, 0.5, 0.8] * 2)
    results.update({j.key: {"tasks": {"CupUpright": {"success_rate": next(rates), "episodes": 30,
                                                     "stage_score": 0.6}}}
                    for j in jobs if j.labels["method"] == "hvd"})
    diffs = evidence.differences(evidence.pooled(jobs, results))
    assert {(d["regime"], d["row"], d["minus"]) for d in diffs} == {
        ("scarce", "hvd", "il_expert"), ("plentiful", "hvd", "il_expert")}
    d = diffs[0]
    assert d["difference"] == pytest.approx(0.0, abs=1e-9)
    lo, hi = d["ci95_bootstrap"]
    assert lo < -0.1 and hi > 0.1
    assert "+0.00" in evidence.difference_table(diffs)


def test_evidence_reports_the_mean_difference_over_the_preset_tasks():
    import evidence

    tasks = evidence.PRESETS["evidence"]["tasks"]
    jobs = evidence.jobs_for(list(tasks), ["scarce"], ("il_expert", "hvd"), (1, 2))
    rate = {("il_expert", tasks[0]): 0.1, ("hvd", tasks[0]): 0.3,
            ("il_expert", tasks[1]): 0.2, ("hvd", tasks[1]): 0.2}
    results = {j.key: {"tasks": {j.labels["task"]: {
        "success_rate": rate[j.labels["method"], j.labels["task"]], "episodes": 30,
        "stage_score": 0.5}}} for j in jobs}
    diffs = evidence.differences(evidence.pooled(jobs, results))
    mean = next(d for d in diffs if d["task"].startswith("mean of"))
    assert mean["task"] == "mean of " + ", ".join(tasks) and mean["regime"] == "scarce"
    assert mean["difference"] == pytest.approx(0.1)
    width = [d["ci95_bootstrap"][1] - d["ci95_bootstrap"][0] for d in diffs]
    # the tasks' draws are independent, so the mean's interval is narrower than either task's
    assert width[-1] < 0.8 * min(width[:-1])
    one_task = [j for j in jobs if j.labels["task"] == tasks[0]]
    assert not any(d["task"].startswith("mean of")
                   for d in evidence.differences(evidence.pooled(one_task, results)))


def test_evidence_compares_rows_that_ran_different_seeds_on_the_seeds_both_ran():
    import evidence

    jobs = evidence.jobs_for(["CupUpright"], ["plentiful"], ("il_expert", "hvd", "hvd_flat"),
                             (1, 2, 3))
    rate = {("hvd", 1): 0.5, ("hvd", 2): 0.5, ("hvd", 3): 0.9, ("hvd_flat", 1): 0.5,
            ("hvd_flat", 2): 0.5, ("il_expert", 1): 0.4, ("il_expert", 2): 0.4,
            ("il_expert", 3): 0.4}
    results = {j.key: {"tasks": {"CupUpright": {
        "success_rate": rate[j.labels["method"], j.seed], "episodes": 30, "stage_score": 0.5}}}
        for j in jobs if (j.labels["method"], j.seed) in rate}  # the flat critic lacks seed 3
    diffs = evidence.differences(evidence.pooled(jobs, results))
    flat = [d for d in diffs if d["minus"] == "hvd_flat"]
    pooled, matched = flat
    assert not pooled["matched"] and pooled["seeds"] == [[1, 2, 3]]
    assert pooled["minus_seeds"] == [[1, 2]]
    assert pooled["difference"] == pytest.approx(0.63 - 0.5, abs=0.01)
    # over seeds 1-2 only, HVD's good seed 3 no longer counts
    assert matched["matched"] and matched["seeds"] == matched["minus_seeds"] == [[1, 2]]
    assert matched["difference"] == pytest.approx(0.0, abs=1e-9)
    assert [evidence.seeds_label(d) for d in flat] == ["1-3 vs 1-2", "1-2, matched"]
    # rows with the same seeds get no matched row
    assert [d["matched"] for d in diffs if d["minus"] == "il_expert"] == [False]
    text = evidence.difference_table(diffs)
    assert "| 1-2, matched | +0.00 |" in text and "| 1-3 | +0.23 |" in text


def test_the_main_job_runs_the_evidence_benchmarks_scarce_cell(tmp_path):
    """`hvd-wrap demo` trains and rolls out exactly what benchmarks/evidence.py's evidence
    preset does for the scarce regime: the same data, the same `hvd-wrap train` and `hvd-wrap
    eval` arguments (but where the eval report is written), save that the grid's HVD row pins
    the per-part weights the demo leaves to `method: hvd`'s default."""
    import shlex

    import evidence
    from common import BIN

    from hvd_adapters.sim import demo, evidence_cell

    assert evidence_cell.PRESET == "evidence" and set(demo.METHODS) == {"hvd", "il_expert"}
    preset = tables.PRESETS[evidence_cell.PRESET]
    assert (preset["critic_steps"], preset["policy_steps"]) == (2000, 16000)
    assert preset["eval_episodes"] == 100 and preset["eval_batch_size"] == 50
    work = tmp_path / "evidence"
    for method in demo.METHODS:
        pinned = set(tables.METHODS[method][1]) - set(evidence_cell.METHODS[method])
        assert pinned <= {"awr_weights"}
        for seed in (0, 2):
            job = evidence.jobs_for(["CupUpright"], ["scarce"], (method,), (seed,),
                                    evidence_cell.PRESET)[0]
            assert dict(job.data.episodes_per_source) == evidence_cell.SCARCE_EPISODES
            assert job.data.seed == evidence_cell.DATA_SEED
            assert job.eval_episodes == evidence_cell.EVAL_EPISODES and job.eval_max_steps is None
            tokens = shlex.split(job.script(work))
            starts = [i for i, t in enumerate(tokens) if t == str(BIN / "hvd-wrap")]
            train, evaluate = (tokens[i + 1:tokens.index(">", i)] for i in starts)
            drop = {i for i, t in enumerate(train)
                    if t.split("=")[0] in pinned and train[i - 1] == "--set"}
            train = [t for i, t in enumerate(train) if i not in drop | {i - 1 for i in drop}]
            mine = demo.commands(work / "runs" / job.key, job.data.root(work),
                                 evidence_cell.train_settings(method, seed), "CupUpright",
                                 evidence_cell.EVAL_EPISODES, seed)
            assert mine[0] == train
            out = evaluate.index("--out") + 1
            assert mine[1][:out] + mine[1][out + 1:] == evaluate[:out] + evaluate[out + 1:]


def _episodes(seed: int, successes, scores) -> list[dict]:
    """Episode records of the scenes of training seed `seed` (one per value)."""
    return [{"seed": 7_000_000 + seed * 10_000 + k, "success": bool(won), "score": score,
             "stage_scores": [score]}
            for k, (won, score) in enumerate(zip(successes, scores, strict=True))]


def _grid_results(jobs, records) -> dict:
    """Finished results of `jobs` (common.job_result's shape): records[(row, task, seed)]."""
    out = {}
    for j in jobs:
        eps = records.get((j.labels["method"], j.labels["task"], j.seed))
        if eps is not None:
            out[j.key] = {"key": j.key, "reevaluated": j.seed == 3, "tasks": {j.labels["task"]: {
                "episodes": len(eps), "episode_records": eps,
                "success_rate": sum(e["success"] for e in eps) / len(eps),
                "stage_score": sum(e["score"] for e in eps) / len(eps)}}}
    return out


def test_the_main_job_prints_the_grids_paired_figures():
    """The demo's rows and HVD - IL are the grid's for the same episodes: one implementation
    of the statistics (hvd_adapters/sim/evaluate.py)."""
    import evidence
    import numpy as np

    from hvd_adapters.sim import demo

    rng = np.random.default_rng(0)
    episodes = {"hvd": {0: _episodes(0, rng.random(100) < 0.1, rng.random(100) * 0.6)},
                "il_expert": {0: _episodes(0, rng.random(100) < 0.05, rng.random(100) * 0.3)}}
    mine = demo.hvd_differences(episodes)
    jobs = evidence.grid_jobs("dp", seeds=(0,), tasks=["CupUpright"], rows=("il_expert", "hvd"))
    results = _grid_results(jobs, {(m, "CupUpright", 0): e[0] for m, e in episodes.items()})
    data = evidence.grid_payload(jobs, results, "evidence", (0,))
    grid = next(d for d in data["differences"] if d["row"] == "hvd" and d["minus"] == "il_expert")
    assert set(mine) == {"il_expert"}
    for key in ("stage_score_difference", "success_difference"):
        assert mine["il_expert"][key] == pytest.approx(grid[key])
        assert mine["il_expert"][f"{key}_ci95"] == pytest.approx(grid[f"{key}_ci95"])
    rows = {m: {"label": label, **next(c["statistics"] for c in data["cells"] if c["row"] == m),
                "rollouts": 100, "settings": {"critic_steps": 3, "policy_steps": 3}}
            for m, label in demo.METHODS.items()}
    text = demo.format_table("CupUpright", rows, mine)
    d = mine["il_expert"]
    assert "HVD - IL (expert part), paired" in text and "100 perturbed scenes" in text
    assert f"{d['stage_score_difference']:+.2f} [{d['stage_score_difference_ci95'][0]:+.2f}" in text
    assert "SMOKE RUN" not in text
    assert "SMOKE RUN" in demo.format_table("CupUpright", rows, mine, smoke=True)
    assert demo.too_short(2000, 15999, 100) and not demo.too_short(2000, 16000, 100)


def test_the_grid_runs_its_most_telling_cells_first():
    import evidence

    jobs = evidence.grid_jobs("all")
    assert len(jobs) == 2 * 3 * 7 + 3 * 4 and len({j.key for j in jobs}) == len(jobs)
    cells = [(j.labels["backbone"], j.labels["task"], j.labels["method"], j.seed) for j in jobs]
    first = ("il_expert", "hvd", "hvd_whole", "hvd_flat", "cond_part")
    assert cells[:10] == ([("dp", "CupUpright", r, 1) for r in first]
                          + [("dp", "WipeBoard", r, 1) for r in first])
    assert cells[10][3] == 2 and cells[29] == ("dp", "WipeBoard", "cond_part", 3)
    assert cells[30:34] == [("dp", "CupUpright", "hvd_u_credit", 1),
                            ("dp", "CupUpright", "cond_flat", 1),
                            ("dp", "WipeBoard", "hvd_u_credit", 1),
                            ("dp", "WipeBoard", "cond_flat", 1)]
    assert cells[42:] == [("wbvima_state", "CupUpright", r, s) for s in (1, 2, 3)
                          for r in ("il_expert", "hvd", "hvd_flat", "cond_part")]
    assert all(j.labels["regime"] == "scarce" and j.eval_episodes == 100 for j in jobs)
    by = {(b, r): j for j, (b, t, r, _) in zip(jobs, cells, strict=True) if t == "CupUpright"}
    assert by["dp", "hvd"].settings["awr_weights"] == "per_part"
    assert by["dp", "hvd_u_credit"].settings["awr_weights"] == "per_part"
    assert by["dp", "hvd_whole"].settings["awr_weights"] == "whole_body"
    assert by["dp", "cond_part"].settings["condition_levels"] == "per_part"
    assert by["dp", "cond_flat"].settings == {**by["dp", "cond_part"].settings,
                                              "condition_levels": "flat"}
    assert "awr_weights" not in by["dp", "hvd_flat"].settings
    # WB-VIMA on the state: DP's dataset, no point cloud read; its critics train on the state
    wbvima = by["wbvima_state", "cond_part"]
    assert wbvima.policy == "wbvima" and wbvima.data == by["dp", "hvd"].data
    assert wbvima.settings["policy_options.use_point_cloud"] is False
    assert wbvima.settings["critic.use_point_cloud"] is False
    assert "critic.use_point_cloud" not in by["wbvima_state", "il_expert"].settings
    assert "_wbvima_state_" in wbvima.key
    # narrowed by seed and row, in the same order
    one = evidence.grid_jobs("dp", seeds=(2,), rows=("hvd", "cond_flat"))
    assert [(j.labels["task"], j.labels["method"]) for j in one] == [
        ("CupUpright", "hvd"), ("WipeBoard", "hvd"), ("CupUpright", "cond_flat"),
        ("WipeBoard", "cond_flat")]


def test_the_grid_report_pairs_scenes_and_marks_cells_not_run():
    import evidence

    jobs = evidence.grid_jobs("all")
    scores = [0.1 * (k % 5) for k in range(100)]
    won = [k % 10 == 0 for k in range(100)]
    records = {}
    for task in ("CupUpright", "WipeBoard"):
        for s in (1, 2, 3):
            records["il_expert", task, s] = _episodes(s, won, scores)
            records["hvd", task, s] = _episodes(s, won, [x + 0.1 for x in scores])
            records["hvd_flat", task, s] = _episodes(s, won, scores)
    del records["hvd_flat", "WipeBoard", 3]
    data = evidence.grid_payload(jobs, _grid_results(jobs, records), "evidence", (1, 2, 3))
    diffs = {(d["task"], d["row"], d["minus"]): d for d in data["differences"]}
    d = diffs["CupUpright", "hvd", "il_expert"]
    assert d["stage_score_difference"] == pytest.approx(0.1)
    assert d["stage_score_difference_ci95"] == pytest.approx([0.1, 0.1])
    assert d["success_difference"] == 0 and d["success_difference_ci95"] == [0.0, 0.0]
    assert d["seeds"] == [[1, 2, 3]] and d["pairs"] == [300]
    mean = diffs["mean", "hvd", "il_expert"]
    assert mean["tasks"] == ["CupUpright", "WipeBoard"]
    assert mean["stage_score_difference"] == pytest.approx(0.1)
    # the flat critic lacks WipeBoard's seed 3: its pairs there count seeds 1-2 only
    assert diffs["WipeBoard", "hvd", "hvd_flat"]["seeds"] == [[1, 2]]
    cells = {(c["backbone"], c["task"], c["row"]): c for c in data["cells"]}
    il = cells["dp", "CupUpright", "il_expert"]
    assert il["seeds_trained"] == [1, 2] and il["seeds_reevaluated"] == [3]
    assert il["statistics"]["stage_score"] == pytest.approx(0.2)
    assert cells["dp", "CupUpright", "cond_part"]["statistics"] is None
    assert all("episode_records" not in t for r in data["runs"] for t in r["tasks"].values())
    text = evidence.grid_table(data)
    assert "WB-VIMA, state input" in text and "DP (a joint denoiser)" in text
    assert "| CupUpright | advantage-conditioned, per part | - | - | - | - | - | - | - |" in text
    assert "| 3 x 100 | +0.10 [+0.10, +0.10] | +0.00 [+0.00, +0.00] |" in text
    assert "2 x 100 (seeds 1,2)" in text and "| mean of CupUpright, WipeBoard |" in text
    assert "stage - flat critic" in text


def test_rule_3_keeps_the_simpler_row_on_a_tie_and_drops_a_row_of_lower_success():
    import evidence

    jobs = evidence.grid_jobs("dp", seeds=(1, 2, 3))
    scores = [0.1 * (k % 5) for k in range(100)]
    won = [k % 10 == 0 for k in range(100)]
    lost = [False] * 100
    records = {}
    for task in ("CupUpright", "WipeBoard"):
        for s in (1, 2, 3):
            noise = [0.3 * ((k * 7 + s) % 3 - 1) for k in range(100)]  # a spread: no tie is sure
            records["hvd_flat", task, s] = _episodes(s, won, scores)
            records["hvd_whole", task, s] = _episodes(s, won, [x + 0.01 + n for x, n in
                                                               zip(scores, noise, strict=True)])
            records["hvd", task, s] = _episodes(s, won, [x + 0.3 for x in scores])
            records["cond_part", task, s] = _episodes(s, lost, [x + 0.5 for x in scores])
    data = evidence.grid_payload(jobs, _grid_results(jobs, records), "evidence", (1, 2, 3))
    (dp,) = [c for c in data["choices"] if c["backbone"] == "dp"]
    assert dp["tasks"] == ["CupUpright", "WipeBoard"] and not dp["complete"]
    assert dp["unmeasured"] == ["hvd_u_credit", "cond_flat"]
    # per-part conditioning scores highest but never succeeds where the others do
    assert set(dp["excluded"]) == {"cond_part"} and dp["excluded"]["cond_part"]["ci95"][1] < 0
    # per part beats the flat critic beyond the interval; whole-body's lead over it is noise
    assert dp["best_stage_score"] == "hvd" and dp["chosen"] == "hvd"
    assert dp["ties"] == {}
    for s in (1, 2, 3):
        records.pop(("cond_part", "CupUpright", s))
    for task in ("CupUpright", "WipeBoard"):  # per part now ahead of whole-body by noise only
        for s in (1, 2, 3):
            records["hvd", task, s] = _episodes(s, won, [x + 0.02 for x in scores])
    data = evidence.grid_payload(jobs, _grid_results(jobs, records), "evidence", (1, 2, 3))
    (dp,) = [c for c in data["choices"] if c["backbone"] == "dp"]
    assert "cond_part" in dp["unmeasured"]  # not run on one task: not a candidate
    # per part leads the flat critic by 0.02 on every scene (beyond the interval), whole-body by
    # noise only: the tie keeps whole-body weights
    assert dp["best_stage_score"] == "hvd" and dp["chosen"] == "hvd_whole"
    assert list(dp["ties"]) == ["hvd_whole"] and dp["ties"]["hvd_whole"]["ci95"][0] <= 0


def test_rule_3_is_complete_only_with_every_reported_seed():
    """Every row of a backbone on one seed of three: the choice reads them and stays
    provisional; on all three it is complete."""
    import evidence

    jobs = evidence.grid_jobs("wbvima", seeds=(1, 2, 3))
    scores, won = [0.1 * (k % 5) for k in range(100)], [k % 10 == 0 for k in range(100)]
    rows = evidence.GRID["wbvima_state"].rows
    for seeds, complete in (((1,), False), ((1, 2, 3), True)):
        records = {(r, "CupUpright", s): _episodes(s, won, scores) for r in rows for s in seeds}
        data = evidence.grid_payload(jobs, _grid_results(jobs, records), "evidence", (1, 2, 3))
        (choice,) = data["choices"]
        assert choice["unmeasured"] == [] and choice["complete"] is complete


def test_the_grid_counts_an_earlier_grid_files_runs_with_their_episodes(tmp_path):
    """A grid results file keeps episodes in its cells, not its runs: --include puts them back
    and counts each run for the cell whose settings it trained (Job.trains_as)."""
    from dataclasses import asdict

    import evidence

    jobs = evidence.grid_jobs("dp", seeds=(1,), tasks=("CupUpright",), rows=("il_expert", "hvd"))
    records = {("il_expert", "CupUpright", 1): _episodes(1, [True] * 3, [1.0] * 3),
               ("hvd", "CupUpright", 1): _episodes(1, [False] * 3, [0.5] * 3)}
    results = _grid_results(jobs, records)
    for j in jobs:  # what job_result records beside the tasks
        results[j.key].update({
            "policy": j.policy, "settings": j.settings, "data": asdict(j.data), "seed": j.seed,
            "labels": j.labels, "eval_tasks": list(j.eval_tasks), "eval_episodes": j.eval_episodes,
            "eval_max_steps": j.eval_max_steps, "eval_batch_size": j.eval_batch_size,
            "defaults": common.defaults_digest(), "data_version": common.data_version()})
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps(evidence.grid_payload(jobs, results, "evidence", (1, 2, 3))))
    back = evidence.result_records(json.loads(earlier.read_text()))
    assert [r["tasks"]["CupUpright"]["episode_records"] for r in back] == [
        [{k: e[k] for k in ("seed", "success", "score")} for e in records[k]]
        for k in (("il_expert", "CupUpright", 1), ("hvd", "CupUpright", 1))]
    every = evidence.grid_jobs("all")
    found = evidence.included_results(every, [earlier])
    assert sorted(found) == sorted(j.key for j in jobs)
    data = evidence.grid_payload(every, found, "evidence", (1, 2, 3))
    cells = {(c["backbone"], c["task"], c["row"]): c for c in data["cells"]}
    assert cells["dp", "CupUpright", "il_expert"]["statistics"]["success_rate"] == 1.0
    assert cells["dp", "CupUpright", "hvd"]["statistics"]["stage_score"] == 0.5
    assert cells["dp", "CupUpright", "hvd_whole"]["statistics"] is None
    # a run under other package defaults is not counted
    stale = json.loads(earlier.read_text())
    for r in stale["runs"]:
        r["defaults"] = "0" * 12
    earlier.write_text(json.dumps(stale))
    assert evidence.included_results(every, [earlier]) == {}


def test_the_grid_writes_every_cell_and_takes_no_grid_option_it_would_ignore(
        tmp_path, monkeypatch, capsys):
    import evidence

    out = tmp_path / "grid.json"
    monkeypatch.setattr(sys, "argv", ["evidence.py", "--grid", "dp", "--report-only",
                                      "--work", str(tmp_path / "work"), "--out", str(out)])
    assert evidence.main() == 0
    data = json.loads(out.read_text())
    assert set(data["grid"]) == {"dp", "wbvima_state"}  # the whole grid, run or not
    assert data["seed_list"] == [1, 2, 3] and len(data["cells"]) == 2 * 7 + 4
    assert all(c["statistics"] is None for c in data["cells"])
    assert "| WipeBoard | IL (expert part) | - |" in out.with_suffix(".md").read_text()
    monkeypatch.setattr(sys, "argv", ["evidence.py", "--grid", "dp", "--regimes", "plentiful"])
    with pytest.raises(SystemExit):
        evidence.main()
    assert "drop --regimes" in capsys.readouterr().err


def test_a_trained_checkpoint_is_rolled_out_again_not_retrained(tmp_path):
    """A run trained for the 30-rollout evaluation is rolled out on the preset's 100 scenes
    from its checkpoint; one of other training settings is trained again."""
    from dataclasses import asdict, replace

    import evidence

    work = tmp_path / "work"
    job = evidence.jobs_for(["CupUpright"], ["scarce"], ("il_expert",), (1,))[0]
    earlier = replace(job, eval_episodes=30, eval_batch_size=30)
    runs = work / "runs"
    (runs / job.key / "checkpoints" / "last").mkdir(parents=True)
    (runs / f"{job.key}.job.json").write_text(json.dumps(
        {"fingerprint": earlier.fingerprint(), "job": asdict(earlier)}, default=str))
    assert not common.trained_checkpoint(job, work)  # no training times: not known finished
    (runs / f"{job.key}.times").write_text("100 900 960\n")
    assert common.trained_checkpoint(job, work)
    script = job.script(work, evaluate_only=True)
    assert " train " not in script and "rm -rf" not in script and "--episodes 100" in script
    assert f"read t0 t1 _ < {runs / job.key}.times" in script
    other = evidence.jobs_for(["CupUpright"], ["scarce"], ("il_all",), (1,))[0]
    assert not common.trained_checkpoint(replace(other, key=job.key), work)
    # the rolled-out-again result: training's wall time kept, the rollouts' from their start
    (runs / f"{job.key}.job.json").write_text(json.dumps({"fingerprint": job.fingerprint()}))
    (runs / f"{job.key}.times").write_text("100 900 5040 5000\n")
    (runs / f"{job.key}.eval.json").write_text(json.dumps({"tasks": {"CupUpright": {
        "success_rate": 0.0, "stage_score": 0.25, "stage_means": [0.25],
        "episodes": _episodes(1, [False, False], [0.2, 0.3])}}}))
    res = common.job_result(job, work)
    assert res["train_wall_s"] == 800 and res["eval_wall_s"] == 40 and res["reevaluated"]
    assert [e["seed"] for e in res["tasks"]["CupUpright"]["episode_records"]] == [
        7_010_000, 7_010_001]
    assert "echo \"$t0 $t1\" >" in job.script(work)  # a fresh training records its times


def test_the_scale_benchmark_generates_a_dataset_in_parts_and_merges_them(tmp_path, monkeypatch):
    import scale

    from hvd_adapters.data.offline import load_lerobot_dataset

    monkeypatch.setenv("MUJOCO_GL", "egl")
    record = scale.generate(tmp_path / "d", size=1, parts=2, image_size="16x16",
                            tasks="CupUpright")
    data = load_lerobot_dataset(tmp_path / "d", frame_cache=tmp_path / "cache")
    assert len(data.images) == 3 and data.images["observation.images.head"].shape[1:] == (3, 16, 16)
    assert int(data.episode.max()) + 1 == 6  # 1 expert + 1 imperfect + 1 rollout, per part
    assert data.source.unique().tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "d", "d.gen.json"]
    assert json.loads((tmp_path / "d.gen.json").read_text())["wall_s"] == record["wall_s"] > 0


def test_a_failed_part_leaves_nothing_behind(tmp_path):
    import scale

    with pytest.raises(SystemExit, match="make-dataset failed"):
        scale.generate(tmp_path / "d", size=1, parts=2, image_size="16x16", tasks="NoSuchTask")
    assert list(tmp_path.iterdir()) == []


def test_evidence_cells_name_exactly_the_runs_to_start():
    import argparse

    import evidence

    cells = evidence.parse_cells("PenInsert:plentiful:hvd:1,CupUpright:scarce:il_expert:2")
    assert cells == [("PenInsert", "plentiful", "hvd", 1), ("CupUpright", "scarce", "il_expert", 2)]
    one = evidence.jobs_for(["CupUpright"], ["scarce"], ("il_expert",), (2,))[0]
    product = evidence.jobs_for(["CupUpright"], ["scarce"], evidence.CORE, (1, 2))
    assert one.key in {j.key for j in product}  # the same run folder as the product's cell
    for bad, why in (("CupUpright:scarce:hvd", "TASK:REGIME:ROW:SEED"),
                     ("CupUpright:rare:hvd:1", "regime 'rare'"),
                     ("CupUpright:scarce:nope:1", "row 'nope'"),
                     ("CupUpright:scarce:hvd:0,CupUpright:scarce:hvd:1", "mix")):
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            evidence.parse_cells(bad)


def test_evidence_refuses_grid_options_beside_cells(monkeypatch, capsys):
    import evidence

    monkeypatch.setattr(sys, "argv", ["evidence.py", "--cells", "CupUpright:scarce:hvd:1",
                                      "--rows", "all", "--tasks", "WipeBoard"])
    with pytest.raises(SystemExit):
        evidence.main()  # before any run or dataset starts
    assert "drop --rows, --tasks" in capsys.readouterr().err


def test_evidence_counts_an_earlier_run_of_the_same_settings_under_another_row(tmp_path):
    import evidence
    from common import data_version, defaults_digest

    jobs = evidence.jobs_for(["CupUpright"], ["scarce"], ("hvd", "hvd_uniform"), (1, 2))
    hvd_1 = next(j for j in jobs if j.labels["method"] == "hvd" and j.seed == 1)
    # a committed run under a row that named the default explicitly, as evidence_16k_report has
    record = {"key": "evidence_CupUpright_scarce_dp_hvd_16k_weighted_s1", "policy": "dp",
              "settings": {**hvd_1.settings, "policy_sampling": "weighted"},
              "data": {**vars(hvd_1.data), "tasks": ["CupUpright"]}, "seed": 1,
              "eval_tasks": ["CupUpright"], "eval_episodes": hvd_1.eval_episodes,
              "eval_max_steps": None,
              "eval_batch_size": hvd_1.eval_batch_size, "defaults": defaults_digest(),
              "data_version": data_version(),
              "tasks": {"CupUpright": {"success_rate": 0.2, "episodes": 30, "stage_score": 0.5}}}
    undigested = {**record, "key": "old", "seed": 2}
    undigested.pop("defaults")  # a run from before records held the defaults: never counted
    path = tmp_path / "earlier.json"
    path.write_text(json.dumps({"runs": [record, undigested, {"key": "skipped one"}]}))
    included = evidence.included_results(jobs, [path])
    assert list(included) == [hvd_1.key]  # not hvd_uniform (another setting), not seed 2
    assert included[hvd_1.key]["labels"]["method"] == "hvd"
    assert included[hvd_1.key]["included_as"] == record["key"]
    assert not hvd_1.trains_as({**record, "settings": {**record["settings"], "policy_steps": 8}})
    assert not hvd_1.trains_as({**record, "defaults": "0" * 12})
    # a run on another generator's data, or one from before records named it
    assert not hvd_1.trains_as({**record, "data_version": data_version() - 1})
    assert not hvd_1.trains_as({k: v for k, v in record.items() if k != "data_version"})
    # the preset rolls out in batches: a record of one-env rollouts (no eval_batch_size, as
    # evidence_16k_*.json's) was evaluated otherwise
    assert hvd_1.eval_batch_size == 50
    assert not hvd_1.trains_as({k: v for k, v in record.items() if k != "eval_batch_size"})
    cell = next(c for c in evidence.pooled(jobs, included) if c["row"] == "hvd")
    assert cell["successes"] == 6 and cell["seeds"] == [1]
    assert "hvd-wrap train" in hvd_1.script(tmp_path)  # still a Job's method beside trains_as


def test_evidence_credit_doc_is_generated_from_the_committed_results(tmp_path, monkeypatch):
    """docs/EVIDENCE_CREDIT.md is credit_report.py's output over the JSON files its header
    names: regenerated, it is the committed page."""
    import re

    import credit_report

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    page = (root / "docs" / "EVIDENCE_CREDIT.md").read_text()
    files = re.search(r"python benchmarks/credit_report\.py ([^`]+)`", page).group(1).split()
    out = tmp_path / "page.md"
    monkeypatch.setattr(sys, "argv", ["credit_report.py", *files, "--out", str(out)])
    assert credit_report.main() == 0
    assert out.read_text() == page


def test_the_harness_runs_cells_on_a_named_device_and_each_result_names_it(tmp_path, capsys,
                                                                         monkeypatch):
    """`--device cuda` trains (and so rolls out) on the GPU without changing what the job is:
    its fingerprint stays the CPU run's; each result and the grid report name the device; a
    GPU this machine lacks is refused before anything starts."""
    import argparse

    import evidence
    import report

    job = evidence.grid_jobs("dp", (1,), ("CupUpright",), ("hvd",))[0]
    on_cpu, on_gpu = job.script(tmp_path), job.script(tmp_path, device="cuda:0")
    assert "policy.device" not in on_cpu
    assert "--set 'policy.device=\"cuda:0\"'" in on_gpu
    assert on_gpu.replace(" --set 'policy.device=\"cuda:0\"'", "") == on_cpu
    assert evidence.parse_device("cpu") == "cpu"
    for bad in ("tpu", "gpu0"):
        with pytest.raises(argparse.ArgumentTypeError, match="use cpu or cuda"):
            evidence.parse_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(argparse.ArgumentTypeError, match="no CUDA GPU"):
            evidence.parse_device("cuda")
        monkeypatch.setattr(sys, "argv", ["evidence.py", "--grid", "dp", "--device", "cuda",
                                          "--work", str(tmp_path)])
        with pytest.raises(SystemExit):
            evidence.main()
        assert "no CUDA GPU" in capsys.readouterr().err
        assert not (tmp_path / "evidence").exists()  # nothing started

    # job_result reads the run summary's device; a run whose summary names none ran here
    runs = tmp_path / "runs"
    (runs / job.key).mkdir(parents=True)
    (runs / f"{job.key}.job.json").write_text(json.dumps({"fingerprint": job.fingerprint()}))
    (runs / f"{job.key}.times").write_text("0 10 15\n")
    (runs / f"{job.key}.eval.json").write_text(json.dumps({"tasks": {"CupUpright": {
        "success_rate": 0.0, "stage_score": 0.5, "stage_means": [0.5],
        "episodes": [{"seed": 1, "success": False, "score": 0.5}]}}}))
    assert common.job_result(job, tmp_path)["device"] == common.UNRECORDED_DEVICE
    summary = {"device": "cuda:0: NVIDIA H100 80GB HBM3"}
    (runs / job.key / "summary.json").write_text(json.dumps(summary))
    assert common.job_result(job, tmp_path)["device"] == summary["device"]

    jobs = evidence.grid_jobs("dp", (1,), ("CupUpright",), ("il_expert", "hvd"))
    eps = _episodes(1, [False] * 4, [0.1, 0.2, 0.3, 0.4])
    results = _grid_results(jobs, {("il_expert", "CupUpright", 1): eps,
                                   ("hvd", "CupUpright", 1): eps})
    data = evidence.grid_payload(jobs, results, "evidence", (1, 2, 3))
    assert report.grid_devices(data) == f"Every run trained on {common.UNRECORDED_DEVICE}. "
    results[jobs[1].key]["device"] = summary["device"]
    data = evidence.grid_payload(jobs, results, "evidence", (1, 2, 3))
    text = report.grid_devices(data)
    assert text.startswith("Devices: ") and f"{summary['device']}: dp CupUpright hvd" in text


def test_the_grid_says_how_often_a_conditioned_rows_condition_occurs_outside_the_experts():
    """A conditioned run's summary records its indicator shares (conditioned.py
    indicator_diagnostics); the grid's cell keeps them by seed and docs/EVIDENCE.md's grid
    section quotes them, naming the seeds whose run did not record them."""
    import evidence
    import report

    summary = {"weights": {"indicators": {
        "levels": {}, "all_positive_share": 0.093, "all_positive_share_outside_expert": 0.017,
        "expert_share_of_all_positive": 0.83, "all_positive_rare": True}}}
    recorded = common._weights(summary)["indicators"]
    assert recorded == {"all_positive_share": 0.093, "all_positive_share_outside_expert": 0.017}
    assert "indicators" not in common._weights({"weights": {"levels": {}, "x": 1}})
    jobs = evidence.grid_jobs("dp", (1, 2), ("CupUpright",), ("cond_part", "hvd"))
    eps = {s: _episodes(s, [False] * 4, [0.1, 0.2, 0.3, 0.4]) for s in (1, 2)}
    results = _grid_results(jobs, {(row, "CupUpright", s): eps[s]
                                   for row in ("cond_part", "hvd") for s in (1, 2)})
    assert report.grid_indicators(evidence.grid_payload(jobs, results, "evidence", (1, 2))) == ""
    cond_2 = next(j for j in jobs if j.labels["method"] == "cond_part" and j.seed == 2)
    results[cond_2.key]["weights"] = {"levels": {}, "indicators": recorded}
    data = json.loads(json.dumps(evidence.grid_payload(jobs, results, "evidence", (1, 2))))
    text = report.grid_indicators(data)  # read back from the results file, as report.py does
    assert "dp CupUpright cond_part 0.017 (0.093 of all) (seed 2; seed 1 not recorded)" in text
    assert text.count("dp CupUpright") == 1  # the hvd row has no indicators


def test_the_readme_table_names_each_rows_seeds_where_they_differ():
    import evidence
    import report

    jobs = evidence.grid_jobs("dp", (1, 2, 3), ("CupUpright",), ("il_expert", "hvd", "hvd_flat"))
    eps = {s: _episodes(s, [False] * 4, [0.1, 0.2, 0.3, 0.4]) for s in (1, 2, 3)}
    records = {("il_expert", "CupUpright", 1): eps[1]}
    records.update({(row, "CupUpright", s): eps[s] for row in ("hvd", "hvd_flat")
                    for s in (1, 2, 3)})
    data = evidence.grid_payload(jobs, _grid_results(jobs, records), "evidence", (1, 2, 3))
    rows = ("il_expert", "hvd", "hvd_flat")
    text = report.seeds_ran(data, "dp", rows)
    assert text.startswith("of report seeds 1-3, run: IL (expert part) seed 1; ")
    assert text.count("seeds 1-3") == 3  # the range, then each of the two rows that ran it all
    assert report.seeds_ran(data, "dp", ("hvd", "hvd_flat")) == "report seeds 1-3"
    records = {k: v for k, v in records.items() if k[2] == 1}
    data = evidence.grid_payload(jobs, _grid_results(jobs, records), "evidence", (1, 2, 3))
    assert report.seeds_ran(data, "dp", rows).startswith("of report seeds 1-3, run: seed 1 (")
