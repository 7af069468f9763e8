"""Evidence that can tell methods apart: WB-Sim tasks in two regimes, every row a user would try,
success and stage score with 95 % intervals over training seeds x paired scenes.

    python benchmarks/evidence.py [--preset evidence|evidence_small_8k|...]
                                  [--seeds tuning|report|1,2] [--rows core|all|ROW,ROW]
                                  [--tasks CupUpright,WipeBoard] [--regimes scarce,plentiful]
                                  [--jobs 2] [--work runs/bench] [--out RESULTS.json]
    python benchmarks/evidence.py --cells WipeBoard:plentiful:hvd:1,CupUpright:scarce:hvd:2
    python benchmarks/evidence.py --seeds report --report-only \
        --include benchmarks/results/evidence_16k_report.json   # count committed runs too
    python benchmarks/evidence.py --grid dp|wbvima|all [--seeds 1] [--rows ROW,ROW] --jobs 2
    python benchmarks/evidence.py --grid all --device cuda --jobs 8 \
        --include benchmarks/results/evidence_grid_report.json   # on a GPU machine

Regimes (same seeds): plentiful = 40 expert episodes per task with WB-50's shares of imperfect
teleoperation and rollouts (~44 % expert frames); scarce = 10 expert + 30 imperfect + 40
rollout episodes. Rows: IL on the expert part, IL on all data, %BC (top 25 % of episodes by
return), advantage-filtered BC, HVD with the paper's weighting (Eq. 7, alpha = 1), HVD with the
product's default weighting, HVD with a flat critic, HVD with the batch drawn uniformly (the
default before weighted sampling), and the Table 15 order / Table 16 residual
ablations with the default weighting. Seeds 0 are for tuning (the weighting sweep); the reported
seeds are 1-3. Every run is rolled out with the paper's perturbations (pose, object,
distractor) on the scenes of its training seed's evaluation seed (evidence_cell.eval_seed), the
same for every row, so rows pair scene by scene; success is pooled over seeds x rollouts with
a Wilson 95 % interval.

The extraction grid (`--grid`, GRID): scarce regime, DP's rows (IL, HVD per part, whole-body
weights, the flat critic, per-part and flat advantage conditioning, u_i credit) on Cup Upright
and WipeBoard, then WB-VIMA on the state on Cup Upright, the most telling cells first
(grid_jobs); per task and row, success and stage score with hierarchical bootstrap intervals
(training seeds, then scenes) and the paired differences from IL and from the flat critic
(hvd_adapters/sim/evaluate.py). A run folder that holds a finished training of a cell, rolled
out on fewer scenes, is rolled out again rather than retrained (common.trained_checkpoint).
`--device cuda` trains and rolls out every run of the call on the GPU, --jobs of them sharing
it: one prepared call runs many cells; the device is where a run ran, not part of what it is
(its fingerprint), and each result names it (the run summary's device), as the grid report does.

Budget (--preset): evidence, the DP cpu U-Net at 16,000 policy steps (IL on plentiful Cup
Upright's expert part: 0.20-0.27 success at 8,000 steps, 0.43-0.83 at 16,000), 100 rollouts per
run (the cell `hvd-wrap demo` runs: hvd_adapters/sim/evidence_cell.py); the cheaper variants
tried (tables.PRESETS, each commented there); evidence_demo_3k, the 3,000-step cell of
main_job_cpu.json.
Writes benchmarks/results/<preset>_<seeds>.{json,md} (the grid: <preset>_grid_<seeds>), rewritten
as each run finishes; finished runs are reused by a later call with the same settings.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from common import (
    UNRECORDED_DEVICE,
    DataSpec,
    command_line,
    job_result,
    parse_deadline,
    run_jobs,
    write_results,
)
from tables import METHODS, PRESETS, RESULTS, _job, _md_table, preset_for

from hvd_adapters.sim import evidence_cell
from hvd_adapters.sim.evaluate import (
    MEASURES,
    bootstrap_rates,
    difference_draws,
    paired_differences,
    quantile_interval,
    row_statistics,
)
from hvd_adapters.sim.evaluate import wilson_interval as wilson

SEEDS = {"tuning": (0,), "report": (1, 2, 3)}
REGIMES = {
    "plentiful": None,  # WB-50's composition around 40 expert episodes
    "scarce": tuple(evidence_cell.SCARCE_EPISODES.items()),
}
# the presets evidence runs at: the reported budget, its cheaper variants and the demo's cell
# (tables.PRESETS, each commented there)
EVIDENCE_PRESETS = tuple(name for name in PRESETS if name.startswith("evidence"))
CORE = ("il_expert", "pct_bc", "hvd_paper", "hvd")
ALL = ("il_expert", "il_all", "pct_bc", "filtered_bc", "hvd_paper", "hvd", "hvd_flat",
       "hvd_uniform", "hvd_arms_first", "hvd_residual", "hvd_u_credit")


def parse_device(text: str) -> str:
    """`cpu` or `cuda[:N]`, checked here before any run starts (by the check every training
    makes, training.check_device_available): a GPU the machine lacks would otherwise fail
    every run one by one, after its dataset was generated."""
    import torch

    from hvd_adapters.config import ConfigError
    from hvd_adapters.training import check_device_available

    try:
        device = torch.device(text)
    except RuntimeError:
        raise argparse.ArgumentTypeError(f"device {text!r}: use cpu or cuda[:N]") from None
    if device.type not in ("cpu", "cuda"):
        raise argparse.ArgumentTypeError(f"device {text!r}: use cpu or cuda[:N]")
    try:
        check_device_available(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(
            f"{err} (here: run on the GPU machine, or leave --device out for the CPU)") from None
    return str(device)


def parse_seeds(text: str) -> tuple[int, ...]:
    """`tuning`, `report`, or a comma-separated subset of one of them (so one seed of the
    report range can be run alone); tuning and reported seeds never mix in one report."""
    if text in SEEDS:
        return SEEDS[text]
    try:
        seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"seeds {text!r}: use tuning, report, or comma-separated integers such as 1,2"
        ) from None
    if any(set(seeds) <= set(allowed) for allowed in SEEDS.values()):
        return seeds
    raise argparse.ArgumentTypeError(
        f"seeds {text!r} mix or leave the ranges " + "; ".join(
            f"{n} = {','.join(map(str, a))}" for n, a in SEEDS.items())
        + ": tune on one range and report on the other")


def seed_range(seeds: tuple[int, ...]) -> str:
    return next(name for name, allowed in SEEDS.items() if set(seeds) <= set(allowed))


def jobs_for(tasks, regimes, rows, seeds, preset_name: str = "evidence",
             backbone: str = "dp") -> list:
    """The runs of tasks x regimes x seeds x rows on `backbone` (tables.BACKBONES)."""
    jobs = []
    for task in tasks:
        preset = preset_for(preset_name, task)
        for regime in regimes:
            mix = REGIMES[regime]
            if mix is None:
                data = DataSpec(name=f"{task}_e40", tasks=(task,), expert_episodes=40)
            else:
                data = DataSpec(name=f"{task}_scarce", tasks=(task,), episodes_per_source=mix)
            for s in seeds:
                for i, row in enumerate(rows):
                    jobs.append(_job(preset_name, preset, backbone, row, data, s,
                                     {"table": "evidence", "task": task, "regime": regime,
                                      "backbone": backbone,
                                      "priority": i if row in CORE else 10 + i}))
    return jobs


def parse_cells(text: str) -> list[tuple[str, str, str, int]]:
    """`TASK:REGIME:ROW:SEED,...`: exactly these runs, in this order (a product of --tasks x
    --regimes x --rows x --seeds would also start the cells already measured)."""
    cells = []
    for item in text.split(","):
        parts = item.split(":")
        if len(parts) != 4 or not parts[3].isdigit():
            raise argparse.ArgumentTypeError(
                f"cell {item!r}: write TASK:REGIME:ROW:SEED, e.g. CupUpright:scarce:hvd:2")
        task, regime, row, seed = parts
        if regime not in REGIMES:
            raise argparse.ArgumentTypeError(
                f"cell {item!r}: regime {regime!r}; the regimes are {', '.join(REGIMES)}")
        if row not in METHODS:
            raise argparse.ArgumentTypeError(
                f"cell {item!r}: row {row!r}; the rows are {', '.join(ALL)} (tables.METHODS)")
        cells.append((task, regime, row, int(seed)))
    parse_seeds(",".join(str(c[3]) for c in cells))  # one seed range, as --seeds
    return cells


def result_records(data: dict) -> list[dict]:
    """The finished runs of a results JSON. A grid's file (grid_payload) keeps each run's
    episodes in its cells, not in its run record: they are put back as the record's
    episode_records, as job_result wrote them."""
    runs = [r for r in data.get("runs", []) if r.get("tasks")]
    if data.get("benchmark") != "evidence_grid":
        return runs
    episodes = {(c["backbone"], c["task"], c["row"], int(seed)): records
                for c in data.get("cells", []) for seed, records in c["episodes"].items()}
    out = []
    for r in runs:
        labels = r.get("labels") or {}
        tasks = {}
        for task, t in r["tasks"].items():
            found = episodes.get((labels.get("backbone"), task, labels.get("method"), r["seed"]))
            tasks[task] = {**t, "episode_records": found} if found else t
        out.append({**r, "tasks": tasks})
    return out


def included_results(jobs, paths) -> dict[str, dict]:
    """{job key: an earlier run's record} for the jobs that a run in the results JSONs at `paths`
    trained (Job.trains_as), the record relabelled as the job's row."""
    records = [(str(p), r) for p in paths
               for r in result_records(json.loads(Path(p).read_text()))]
    out = {}
    for job in jobs:
        match = next(((p, r) for p, r in records if job.trains_as(r)), None)
        if match:
            path, record = match
            out[job.key] = {**record, "key": job.key, "labels": job.labels,
                            "included_from": path, "included_as": record["key"]}
    return out


def seed_counts(cell: dict) -> list[tuple[int, int]]:
    """A pooled cell's (successes, rollouts) per training seed."""
    return [(b["successes"], b["rollouts"]) for b in cell["by_seed"].values()]


def bootstrap_interval(per_seed: list[tuple[int, int]], reps: int = 4000, seed: int = 0
                       ) -> tuple[float, float]:
    """95 % interval of the pooled success rate (bootstrap_rates)."""
    return quantile_interval(bootstrap_rates(per_seed, np.random.default_rng(seed), reps))


# (row, row it is compared with) for the differences the goals name
# (and BC on every successful episode: pct_bc_65 / pct_bc_80; the 16,000-step rows: tables.py;
# the Table 15 order and Table 16 residual ablations against the default they change)
COMPARISONS = (("hvd", "il_expert"), ("hvd", "pct_bc"), ("hvd", "il_all"),
               ("hvd", "hvd_flat"), ("hvd", "hvd_paper"), ("hvd", "pct_bc_65"),
               ("hvd", "pct_bc_80"), ("hvd_16k", "il_expert_16k"),
               ("hvd_16k_weighted", "il_expert_16k"), ("hvd_16k_weighted", "hvd_16k"),
               ("hvd", "hvd_uniform"), ("hvd", "hvd_arms_first"), ("hvd", "hvd_residual"),
               ("hvd", "hvd_u_credit"))


def seed_subset(cell: dict, seeds: set[int]) -> dict:
    """The pooled cell counted over `seeds` only."""
    by_seed = {s: b for s, b in cell["by_seed"].items() if s in seeds}
    won, n = (sum(b[k] for b in by_seed.values()) for k in ("successes", "rollouts"))
    return {**cell, "seeds": sorted(by_seed), "by_seed": by_seed, "successes": won,
            "rollouts": n, "success_rate": won / n}


def matched_pair(cell: dict, other: dict) -> tuple[dict, dict] | None:
    """Both cells counted over the seeds they share; None where they share none."""
    common = set(cell["by_seed"]) & set(other["by_seed"])
    return (seed_subset(cell, common), seed_subset(other, common)) if common else None


def differences(cells: list[dict], reps: int = 4000, seed: int = 0,
                preset_name: str = "evidence") -> list[dict]:
    """Success-rate differences of COMPARISONS within each task and regime where both cells
    have runs, with a 95 % interval: the two cells bootstrapped independently (their training
    seeds are separate runs), the quantiles of the difference of the draws.

    First each cell over all its seeds; then, where the two rows ran different seeds, the
    same comparison over the seeds both ran ("matched": True), so that a seed on which every
    row does well or badly, run by one row only, does not decide the difference."""
    by_key = {(c["task"], c["regime"], c["row"]): c for c in cells if c["rollouts"]}
    preset = PRESETS[preset_name]["tasks"]

    def record(task, regime, a, b, pairs, matched):  # pairs: (row a's cell, b's) per task
        diff = difference_draws([(seed_counts(x), seed_counts(y)) for x, y in pairs], reps, seed)
        return {"task": task, "regime": regime, "row": a, "minus": b,
                "difference": float(np.mean([x["success_rate"] - y["success_rate"]
                                             for x, y in pairs])),
                "ci95_bootstrap": quantile_interval(diff), "matched": matched,
                "tasks": [x["task"] for x, _ in pairs], "seeds": [x["seeds"] for x, _ in pairs],
                "minus_seeds": [y["seeds"] for _, y in pairs]}

    out = []
    for matched in (False, True):
        for (task, regime, row), cell in by_key.items():
            for a, b in COMPARISONS:
                other = by_key.get((task, regime, b))
                if row != a or other is None:
                    continue
                if matched and set(cell["seeds"]) == set(other["seeds"]):
                    continue
                pair = matched_pair(cell, other) if matched else (cell, other)
                if pair:
                    out.append(record(task, regime, a, b, [pair], matched))
        # The goals are means over the preset's tasks: one row per comparison that
        # every preset task has
        for regime in REGIMES:
            for a, b in COMPARISONS:
                pairs = [(by_key.get((t, regime, a)), by_key.get((t, regime, b)))
                         for t in preset]
                if not all(x and y for x, y in pairs):
                    continue
                if matched:
                    if all(set(x["seeds"]) == set(y["seeds"]) for x, y in pairs):
                        continue
                    pairs = [matched_pair(x, y) for x, y in pairs]
                    if not all(pairs):
                        continue
                out.append(record("mean of " + ", ".join(preset), regime, a, b, pairs,
                                  matched))
    return out


def seeds_label(d: dict) -> str:
    """Which seeds a difference row counts: "1-3", "1-3 vs 1-2", or "1-2, matched"; a mean
    over tasks names each task's seeds unless they agree."""
    def one(a, b):
        text = (f"{a[0]}-{a[-1]}" if a == list(range(a[0], a[-1] + 1)) and len(a) > 1
                else ",".join(map(str, a)))
        return text if a == b else f"{text} vs {one(b, b)}"
    labels = [one(a, b) for a, b in zip(d["seeds"], d["minus_seeds"], strict=True)]
    text = (labels[0] if len(set(labels)) == 1
            else "; ".join(f"{t} {label}" for t, label in zip(d["tasks"], labels, strict=True)))
    return text + (", matched" if d["matched"] else "")


def difference_table(diffs: list[dict]) -> str:
    return _md_table(["task", "regime", "rows", "seeds", "success difference",
                      "95 % CI (bootstrap)"],
                     [[d["task"], d["regime"], f"{METHODS[d['row']][0]} - "
                       f"{METHODS[d['minus']][0]}", seeds_label(d), f"{d['difference']:+.2f}",
                       f"[{d['ci95_bootstrap'][0]:+.2f}, {d['ci95_bootstrap'][1]:+.2f}]"]
                      for d in diffs])


def pooled(jobs, results) -> list[dict]:
    """One cell per (task, regime, row): successes over every seed's rollouts."""
    cells: dict[tuple, dict] = {}
    for j in jobs:
        key = (j.labels["task"], j.labels["regime"], j.labels["method"])
        cell = cells.setdefault(key, {"task": key[0], "regime": key[1], "row": key[2],
                                      "label": METHODS[key[2]][0], "seeds": [],
                                      "successes": 0, "rollouts": 0, "stage_scores": []})
        res = results.get(j.key)
        t = ((res or {}).get("tasks") or {}).get(key[0])
        if not t:
            continue
        cell["seeds"].append(j.seed)
        won = round(t["success_rate"] * t["episodes"])
        cell.setdefault("by_seed", {})[j.seed] = {"successes": won, "rollouts": t["episodes"]}
        cell["successes"] += won
        cell["rollouts"] += t["episodes"]
        cell["stage_scores"].append(t["stage_score"])
        if res.get("weights"):
            cell.setdefault("weights", []).append(res["weights"])
    for cell in cells.values():
        n = cell["rollouts"]
        cell["success_rate"] = cell["successes"] / n if n else None
        cell["ci95"] = wilson(cell["successes"], n) if n else None
        cell["ci95_bootstrap"] = bootstrap_interval(seed_counts(cell)) if n else None
        scores = cell["stage_scores"]
        cell["stage_score"] = sum(scores) / len(scores) if scores else None
    return list(cells.values())


def table(cells: list[dict]) -> str:
    rows, missing = [], []
    for c in cells:
        if c["success_rate"] is None:
            missing.append(f"{c['task']} {c['regime']} {c['row']}")
            continue
        (lo, hi), (blo, bhi) = c["ci95"], c["ci95_bootstrap"]
        per_seed = " / ".join(f"{b['successes'] / b['rollouts']:.2f}"
                              for _, b in sorted(c["by_seed"].items()))
        rows.append([c["task"], c["regime"], c["label"], f"{c['success_rate']:.2f}",
                     f"[{lo:.2f}, {hi:.2f}]", f"[{blo:.2f}, {bhi:.2f}]", per_seed,
                     f"{c['stage_score']:.2f}",
                     f"{len(c['seeds'])} x {c['rollouts'] // max(len(c['seeds']), 1)}"])
    text = _md_table(["task", "regime", "row", "success", "95 % CI (Wilson)",
                      "95 % CI (bootstrap: seeds, rollouts)", "by seed", "stage score",
                      "seeds x rollouts"], rows)
    return text + ("\n\nNot run (no finished run of these seeds): " + "; ".join(missing)
                   if missing else "")



# ---- the extraction grid ---------------------------------------------------------------------
@dataclass(frozen=True)
class GridBackbone:
    """One backbone's part of the grid: its label, tasks and rows. The rows come in tiers, the
    most telling first; grid_jobs runs a tier seed by seed, task by task, row by row before the
    next tier, so that a grid cut short leaves whole paired comparisons of the first rows."""

    label: str
    tasks: tuple[str, ...]
    tiers: tuple[tuple[str, ...], ...]

    @property
    def rows(self) -> tuple[str, ...]:
        return tuple(row for tier in self.tiers for row in tier)


# The scarce regime at the evidence preset, on 100 paired scenes per run (evidence_cell),
# reported seeds. DP is a joint denoiser, WB-VIMA decodes part by part (on the state alone)
GRID = {
    "dp": GridBackbone("DP (a joint denoiser)", ("CupUpright", "WipeBoard"),
                       (("il_expert", "hvd", "hvd_whole", "hvd_flat", "cond_part"),
                        ("hvd_u_credit", "cond_flat"))),
    "wbvima_state": GridBackbone("WB-VIMA, state input (decodes part by part)",
                                 ("CupUpright",),
                                 (("il_expert", "hvd", "hvd_flat", "cond_part"),)),
}
GRID_GROUPS = {"all": ("dp", "wbvima_state"), "dp": ("dp",), "wbvima": ("wbvima_state",)}
GRID_REGIME = "scarce"
# every grid row's paired differences are against these rows (named so in the grid's table)
GRID_MINUS = {"il_expert": "IL", "hvd_flat": "flat critic"}
# the grid's names of rows whose tables.METHODS label speaks of an earlier default ("default
# weighting" was per part before awr_weights followed the policy's factorisation)
GRID_LABELS = {"hvd": "HVD, per-part weights (increment credit)",
               "hvd_u_credit": "HVD, per-part weights, paper credit (u_i = Q_i - V)"}


def grid_label(row: str) -> str:
    return GRID_LABELS.get(row) or METHODS[row][0]


def grid_jobs(group: str = "all", seeds=SEEDS["report"], tasks=None, rows=None,
              preset_name: str = "evidence") -> list:
    """The grid's runs of GRID_GROUPS[group] in the order they run (GridBackbone): `tasks`
    (default: each backbone's) and `rows` (default: all) narrow or widen it."""
    jobs = []
    for backbone in GRID_GROUPS[group]:
        spec = GRID[backbone]
        for tier in spec.tiers:
            for seed in seeds:
                for task in tasks or spec.tasks:
                    jobs += jobs_for([task], [GRID_REGIME], [r for r in tier
                                                             if not rows or r in rows],
                                     (seed,), preset_name, backbone)
    return jobs


def grid_cells(jobs, results, reps: int = 4000) -> list[dict]:
    """One cell per (backbone, task, row) of `jobs`: every finished run's episodes by training
    seed (their scene's seed, success and stage score), which seeds were trained for it and
    which earlier checkpoints rolled out again (common.trained_checkpoint), a conditioned
    row's advantage-indicator shares by seed (common._weights), and the row's
    statistics (evaluate.row_statistics: success and stage score with hierarchical bootstrap
    intervals); "statistics" None: not run."""
    cells: dict[tuple, dict] = {}
    for j in jobs:
        backbone, task, row = j.labels["backbone"], j.labels["task"], j.labels["method"]
        cell = cells.setdefault((backbone, task, row), {
            "backbone": backbone, "task": task, "regime": j.labels["regime"], "row": row,
            "label": grid_label(row), "seeds_trained": [], "seeds_reevaluated": [],
            "devices": [], "episodes": {}, "indicators": {}})
        res = results.get(j.key) or {}
        t = (res.get("tasks") or {}).get(task) or {}
        if t.get("episode_records"):  # what pairs them and what they measure
            cell["episodes"][j.seed] = [{k: e[k] for k in ("seed", *MEASURES)}
                                        for e in t["episode_records"]]
            cell["seeds_reevaluated" if res.get("reevaluated") else "seeds_trained"].append(
                j.seed)
            if (res.get("weights") or {}).get("indicators"):
                cell["indicators"][j.seed] = res["weights"]["indicators"]
            device = res.get("device") or UNRECORDED_DEVICE
            if device not in cell["devices"]:
                cell["devices"].append(device)
    for cell in cells.values():
        cell["statistics"] = row_statistics([cell["episodes"]], reps) if cell["episodes"] else None
    return list(cells.values())


def _grid_tasks(cells: list[dict], backbone: str) -> list[str]:
    return list(dict.fromkeys(c["task"] for c in cells if c["backbone"] == backbone))


def grid_means(cells: list[dict], reps: int = 4000) -> list[dict]:
    """Per backbone and row run on every task of its cells: the mean over the tasks of success
    and stage score (row_statistics, the tasks bootstrapped independently)."""
    by = {(c["backbone"], c["task"], c["row"]): c for c in cells if c["episodes"]}
    out = []
    for backbone in dict.fromkeys(c["backbone"] for c in cells):
        tasks = _grid_tasks(cells, backbone)
        rows = dict.fromkeys(c["row"] for c in cells if c["backbone"] == backbone)
        for row in rows:
            found = [by.get((backbone, t, row)) for t in tasks]
            if len(tasks) > 1 and all(found):
                out.append({"backbone": backbone, "tasks": tasks, "row": row,
                            **row_statistics([c["episodes"] for c in found], reps)})
    return out


def grid_differences(cells: list[dict], reps: int = 4000) -> list[dict]:
    """Every row minus each of GRID_MINUS on the same backbone, paired by training seed and
    scene (evaluate.paired_differences): per task, and the mean over the tasks where every
    task has both rows ("task": "mean")."""
    by = {(c["backbone"], c["task"], c["row"]): c for c in cells if c["episodes"]}
    out = []
    for backbone in dict.fromkeys(c["backbone"] for c in cells):
        tasks = _grid_tasks(cells, backbone)
        rows = dict.fromkeys(c["row"] for c in cells if c["backbone"] == backbone)
        for minus in GRID_MINUS:
            for row in rows:
                if row == minus:
                    continue
                pairs = [(by.get((backbone, t, row)), by.get((backbone, t, minus)))
                         for t in tasks]
                groups = [([t], [pair]) for t, pair in zip(tasks, pairs, strict=True)]
                if len(tasks) > 1:
                    groups.append((tasks, pairs))
                for group_tasks, group in groups:
                    if not all(a and b for a, b in group):
                        continue
                    d = paired_differences([(a["episodes"], b["episodes"]) for a, b in group],
                                           reps)
                    if d:
                        out.append({"backbone": backbone,
                                    "task": group_tasks[0] if len(group_tasks) == 1 else "mean",
                                    "tasks": group_tasks, "row": row, "minus": minus, **d})
    return out


# What `method: hvd` trains by default on each grid backbone (awr_weights auto follows the
# policy's factorisation: whole-body on a joint denoiser, per part on one that decodes by part)
GRID_DEFAULT = {"dp": "hvd_whole", "wbvima_state": "hvd"}
# the extraction rows rule 3 chooses among, simplest first (a tie keeps the earlier)
GRID_SIMPLER = ("hvd_flat", "hvd_whole", "hvd", "hvd_u_credit", "cond_flat", "cond_part")


def grid_choice(cells: list[dict], backbone: str, reps: int = 4000,
                seeds: tuple[int, ...] = SEEDS["report"]) -> dict:
    """Rule 3 of the grid on one backbone's cells: among the extraction rows (GRID_SIMPLER)
    measured on every task of the backbone, drop each whose success is below another's beyond
    the interval (the paired success difference's 95 % interval below 0); of the rest, the
    highest stage score on the mean over the tasks, unless a simpler row's paired stage
    difference from it includes 0 (a tie keeps the simpler). "complete": every candidate row
    measured on every task at every one of `seeds` (the reported training seeds); otherwise
    the choice reads only what ran and stays provisional."""
    mine = [c for c in cells if c["backbone"] == backbone]
    every_task = _grid_tasks(mine, backbone)
    by = {(c["task"], c["row"]): c for c in mine}
    rows = [r for r in GRID_SIMPLER if any(c["row"] == r for c in mine)]
    # the tasks some candidate ran; a candidate must have run every one of them
    tasks = [t for t in every_task if any(by.get((t, r)) and by[(t, r)]["episodes"]
                                          for r in rows)]
    measured = [r for r in rows if tasks and all(by.get((t, r)) and by[(t, r)]["episodes"]
                                                 for t in tasks)]
    ran = {tuple(sorted(int(s) for s in by[(t, r)]["episodes"]))
           for r in measured for t in tasks}
    out = {"backbone": backbone, "tasks": tasks, "candidates": measured,
           "unmeasured": [r for r in rows if r not in measured],
           "complete": (bool(measured) and len(measured) == len(rows)
                        and tasks == every_task and ran == {tuple(sorted(seeds))}),
           "default": GRID_DEFAULT.get(backbone), "excluded": {}, "chosen": None,
           "ties": {}, "stage_score": {}, "success": {}}
    if not measured:
        return out

    def diff(a: str, b: str) -> dict | None:
        return paired_differences([(by[(t, a)]["episodes"], by[(t, b)]["episodes"])
                                   for t in tasks], reps)

    for r in measured:
        st = row_statistics([by[(t, r)]["episodes"] for t in tasks], reps)
        out["stage_score"][r] = [st["stage_score"], st["stage_score_ci95"]]
        out["success"][r] = [st["success_rate"], st["success_rate_ci95"]]
    for r in measured:
        for other in measured:
            d = diff(r, other) if other != r else None
            if d and d["success_difference_ci95"][1] < 0:
                out["excluded"][r] = {"below": other,
                                      "success_difference": d["success_difference"],
                                      "ci95": d["success_difference_ci95"]}
                break
    kept = [r for r in measured if r not in out["excluded"]]
    best = max(kept, key=lambda r: out["stage_score"][r][0])
    chosen = best
    for r in kept[:kept.index(best)]:  # simpler than the best: a tie keeps it
        d = diff(best, r)
        if d and d["stage_score_difference_ci95"][0] <= 0:
            out["ties"][r] = {"stage_score_difference": d["stage_score_difference"],
                              "ci95": d["stage_score_difference_ci95"]}
            chosen = r
            break
    out["best_stage_score"], out["chosen"] = best, chosen
    return out


def grid_layout(jobs) -> dict:
    """{backbone: {"label", "tasks", "rows"}} of `jobs`, in their order: what the grid's table
    lays out, a cell not run included."""
    out: dict[str, dict] = {}
    for j in jobs:
        b = j.labels["backbone"]
        entry = out.setdefault(b, {"label": GRID[b].label, "tasks": [], "rows": []})
        for key, value in (("tasks", j.labels["task"]), ("rows", j.labels["method"])):
            if value not in entry[key]:
                entry[key].append(value)
    for entry in out.values():  # rows in the grid's order, not the tiers' run order
        entry["rows"].sort(key=list(METHODS).index)
    return out


def grid_payload(jobs, results, preset_name: str, seeds: tuple[int, ...],
                 reps: int = 4000) -> dict:
    """The grid's results file: its layout, cells (with every episode), mean rows,
    differences and runs (without their episodes, which the cells hold)."""
    cells = grid_cells(jobs, results, reps)
    runs = []
    for j in jobs:
        res = results.get(j.key)
        if res and res.get("tasks"):
            res = {**res, "tasks": {t: {k: v for k, v in r.items() if k != "episode_records"}
                                    for t, r in res["tasks"].items()}}
        if res:
            runs.append(res)
    return {"benchmark": "evidence_grid", "seeds": seed_range(seeds), "seed_list": list(seeds),
            "preset": preset_name, "config": PRESETS[preset_name], "regime": GRID_REGIME,
            "grid": grid_layout(jobs), "minus": list(GRID_MINUS), "cells": cells,
            "means": grid_means(cells, reps), "differences": grid_differences(cells, reps),
            "choices": [grid_choice(cells, b, reps, seeds) for b in dict.fromkeys(
                j.labels["backbone"] for j in jobs)],
            "runs": runs}


def _with_interval(value: float, interval, sign: bool = False) -> str:
    form = "{:+.2f}" if sign else "{:.2f}"
    return (f"{form.format(value)} [{form.format(interval[0])}, "
            f"{form.format(interval[1])}]")


def _seeds_note(seeds: list[int], full: list[int]) -> str:
    return "" if seeds == full else f" (seed{'s' if len(seeds) > 1 else ''} " + ",".join(
        map(str, seeds)) + ")"


def grid_table(data: dict) -> str:
    """The grid's tables from its results file (grid_payload), one per backbone: per task
    (and the mean over the tasks) and row, stage score and success with their 95 % intervals,
    seeds x scenes, and the paired differences from IL on the expert part and from the flat
    critic; -: not run (or no pair of scenes)."""
    full = data["seed_list"]
    cells = {(c["backbone"], c["task"], c["row"]): c["statistics"] for c in data["cells"]}
    means = {(m["backbone"], m["row"]): m for m in data["means"]}
    diffs = {(d["backbone"], d["task"], d["row"], d["minus"]): d for d in data["differences"]}
    minus = data["minus"]
    header = ["task", "row", "stage score", "success", "seeds x scenes"] + [
        f"{measure} - {GRID_MINUS.get(m, m)}" for m in minus for measure in ("stage", "success")]
    parts = []
    for backbone, layout in data["grid"].items():
        tasks = layout["tasks"] + (["mean"] if len(layout["tasks"]) > 1 else [])
        body = []
        for task in tasks:
            for row in layout["rows"]:
                stats = (means.get((backbone, row)) if task == "mean"
                         else cells.get((backbone, task, row)))
                line = [task if task != "mean" else "mean of " + ", ".join(layout["tasks"]),
                        grid_label(row)]
                if stats:
                    seeds = stats["seeds"]
                    line += [_with_interval(stats["stage_score"], stats["stage_score_ci95"]),
                             _with_interval(stats["success_rate"], stats["success_rate_ci95"]),
                             " / ".join(f"{len(s)} x {n // len(s)}"
                                        for s, n in zip(seeds, stats["scenes"], strict=True))
                             + (_seeds_note(seeds[0], full) if len(seeds) == 1 else "")]
                else:
                    line += ["-", "-", "-"]
                for m in minus:
                    d = diffs.get((backbone, task, row, m))
                    if d is None:
                        line += ["-", "-"]
                        continue
                    note = _seeds_note(d["seeds"][0], full)
                    line += [_with_interval(d["stage_score_difference"],
                                            d["stage_score_difference_ci95"], sign=True) + note,
                             _with_interval(d["success_difference"],
                                            d["success_difference_ci95"], sign=True) + note]
                body.append(line)
        parts.append(f"{layout['label']}\n\n" + _md_table(header, body))
    return "\n\n".join(parts)

def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=EVIDENCE_PRESETS, default="evidence",
                   help="the budget (tables.PRESETS): evidence (16,000 policy steps, the dp cpu "
                   "U-Net, 100 rollouts: `hvd-wrap demo`'s cell) or a cheaper variant of it")
    p.add_argument("--seeds", type=parse_seeds,
                   help="tuning (seed 0), report (seeds 1-3), or some seeds of one range, "
                   "e.g. 1,2 (default report)")
    p.add_argument("--rows", help="core (default), all, or comma-separated rows of "
                   + ", ".join(ALL))
    p.add_argument("--tasks", help="default " + ",".join(PRESETS["evidence"]["tasks"]))
    p.add_argument("--regimes", help="default scarce,plentiful")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one thread each)")
    p.add_argument("--device", type=parse_device, default="cpu",
                   help="where the runs train and roll out: cpu (default) or cuda[:N], a GPU "
                   "machine's, --jobs runs sharing it; each result names its device")
    p.add_argument("--budget-min", type=float, help="skip runs that would end after this")
    p.add_argument("--work", default="runs/bench", help="datasets and run folders")
    p.add_argument("--order", choices=("row", "seed"),
                   help="row (default): every seed of a row before the next row; seed: every "
                   "row of a seed before the next seed (a cut-short call then leaves whole "
                   "comparisons)")
    p.add_argument("--grid", choices=sorted(GRID_GROUPS),
                   help="the extraction grid (GRID), its most telling cells first: dp (Cup "
                   "Upright and WipeBoard, 7 rows), wbvima (WB-VIMA on the state, Cup Upright, "
                   "4 rows) or all (dp, then wbvima); scarce regime; --seeds, --tasks and "
                   "--rows narrow it. Writes benchmarks/results/<preset>_grid_<seeds>.json "
                   "(+ .md): every cell of the grid, those already finished in --work "
                   "included, - for the rest")
    p.add_argument("--cells", type=parse_cells,
                   help="TASK:REGIME:ROW:SEED,...: run exactly these cells, in this order, "
                   "in place of --tasks x --regimes x --rows x --seeds")
    p.add_argument("--out", help="results JSON (default benchmarks/results/evidence_<seeds>.json;"
                   " the .md beside it)")
    p.add_argument("--include", action="append", default=[], metavar="RESULTS.json",
                   help="count the runs of an earlier results JSON (e.g. committed ones) for "
                   "the cells whose settings they trained, under whatever row name, and do "
                   "not start those cells again")
    p.add_argument("--report-only", action="store_true",
                   help="write the report from the finished runs; start none")
    args = p.parse_args()
    if args.device != "cpu" and args.report_only:
        p.error("--report-only starts no run; drop --device")
    if args.grid:
        return run_grid(p, args)
    args.order = args.order or "row"
    grid = {"--seeds": args.seeds, "--rows": args.rows, "--tasks": args.tasks,
            "--regimes": args.regimes}
    if args.cells and any(v is not None for v in grid.values()):
        # --cells names every cell itself; a grid option beside it would be silently ignored
        p.error(f"--cells names task, regime, row and seed of each cell; drop "
                f"{', '.join(k for k, v in grid.items() if v is not None)}")
    args.seeds = args.seeds or parse_seeds("report")
    args.rows = args.rows or "core"
    preset = PRESETS[args.preset]
    args.tasks = args.tasks or ",".join(preset["tasks"])
    args.regimes = args.regimes or "scarce,plentiful"
    rows = {"core": CORE, "all": ALL}.get(args.rows) or tuple(args.rows.split(","))
    unknown = [r for r in rows if r not in METHODS]
    if unknown:
        p.error(f"unknown rows {unknown}; choose from {', '.join(ALL)}")
    regimes = args.regimes.split(",")
    if any(r not in REGIMES for r in regimes):
        p.error(f"regimes are {', '.join(REGIMES)}")
    if args.cells:  # in the given order
        jobs = [j for task, regime, row, seed in args.cells
                for j in jobs_for([task], [regime], (row,), (seed,), args.preset)]
        args.seeds = tuple(sorted({seed for *_, seed in args.cells}))
    else:
        jobs = jobs_for(args.tasks.split(","), regimes, rows, args.seeds, args.preset)
        jobs.sort(key=(lambda j: (j.labels["priority"], j.seed)) if args.order == "row"
                  else (lambda j: (j.seed, j.labels["priority"])))
    seeds_name = seed_range(args.seeds)
    work = (Path(args.work) / "evidence").resolve()
    out = Path(args.out) if args.out else RESULTS / f"{args.preset}_{seeds_name}.json"

    included = included_results(jobs, args.include)

    def write(results):
        results = {**included, **results}
        cells = pooled(jobs, results)
        diffs = differences(cells, preset_name=args.preset)
        write_results(out, {"benchmark": "evidence", "seeds": seeds_name,
                            "seed_list": list(args.seeds),
                            "preset": args.preset, "config": preset,
                            "command": command_line(),
                            "cells": cells, "differences": diffs,
                            "included": [{"key": r["key"], "from": r["included_from"],
                                          "as": r["included_as"]}
                                         for r in included.values()],
                            "runs": [results.get(j.key) for j in jobs if results.get(j.key)]})
        text = table(cells)
        if diffs:
            text += "\n\n" + difference_table(diffs)
        out.with_suffix(".md").write_text(
            f"evidence ({seeds_name} seeds {list(args.seeds)}, {args.preset} preset, "
            f"{preset['policy_steps']} policy steps unless the row says otherwise, "
            f"{preset['eval_episodes']} perturbed rollouts per run)\n\n{text}\n")
        return text

    if args.report_only:
        results = {j.key: r for j in jobs if (r := job_result(j, work)) is not None}
    else:
        results = run_jobs([j for j in jobs if j.key not in included], work, parallel=args.jobs,
                           deadline=parse_deadline(args.budget_min), on_result=write,
                           device=args.device)
    print(write(results))
    return 0


def run_grid(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """`--grid GROUP`: run the group's cells (grid_jobs), `--jobs` at a time, and rewrite the
    grid's results file as each finishes, over the whole grid of the seed range: a cell not run
    here counts where --work holds its finished run."""
    given = {"--cells": args.cells, "--regimes": args.regimes, "--order": args.order}
    if any(v is not None for v in given.values()):
        p.error(f"--grid runs its cells in its own order, {GRID_REGIME} regime; drop "
                f"{', '.join(k for k, v in given.items() if v is not None)}")
    seeds = args.seeds or SEEDS["report"]
    rows = tuple(args.rows.split(",")) if args.rows else None
    unknown = [r for r in rows or () if r not in METHODS]
    if unknown:
        p.error(f"unknown rows {unknown}; the grid's are "
                + "; ".join(f"{b}: {', '.join(g.rows)}" for b, g in GRID.items()))
    tasks = args.tasks.split(",") if args.tasks else None
    chosen = grid_jobs(args.grid, seeds, tasks, rows, args.preset)
    seeds_name = seed_range(seeds)
    full = SEEDS[seeds_name]
    work = (Path(args.work) / "evidence").resolve()
    # the file's cells: the whole grid, these, and any finished run of a backbone's rows on
    # another grid task (e.g. `--grid wbvima --tasks WipeBoard` of an earlier call)
    every_task = tuple(dict.fromkeys(t for g in GRID.values() for t in g.tasks))
    wider = [j for j in grid_jobs("all", full, every_task, preset_name=args.preset)
             if job_result(j, work) is not None]
    covered = list({j.key: j for j in grid_jobs("all", full, preset_name=args.preset)
                    + chosen + wider}.values())
    out = Path(args.out) if args.out else RESULTS / f"{args.preset}_grid_{seeds_name}.json"
    earlier = {j.key: r for j in covered if (r := job_result(j, work)) is not None}
    # a finished run in --work wins over the same cell of an included file
    included = {k: r for k, r in included_results(covered, args.include).items()
                if k not in earlier}
    earlier.update(included)
    preset = PRESETS[args.preset]

    def write(results):
        data = grid_payload(covered, {**earlier, **results}, args.preset, full)
        data["included"] = [{"key": r["key"], "from": r["included_from"]}
                            for r in included.values()]
        write_results(out, {**data, "command": command_line()})
        text = grid_table(data)
        out.with_suffix(".md").write_text(
            f"extraction grid ({seeds_name} seeds {list(full)}, {args.preset} preset, "
            f"{GRID_REGIME} regime, {preset['policy_steps']} policy steps, "
            f"{preset['eval_episodes']} paired scenes per run; stage score and success with "
            "95 % hierarchical bootstrap intervals (training seeds, then scenes); differences "
            "paired by training seed and scene; -: not run)\n\n" + text + "\n")
        return text

    if args.report_only:
        results = {}
    else:
        results = run_jobs([j for j in chosen if j.key not in earlier], work,
                           parallel=args.jobs, deadline=parse_deadline(args.budget_min),
                           on_result=write, device=args.device)
    print(write(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
