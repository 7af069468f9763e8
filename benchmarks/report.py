"""Every figure the docs quote, from benchmarks/results/*.json, in one command:

    python benchmarks/report.py [--root DIR]

writes docs/EVIDENCE.md (the measurements: tables, differences and intervals),
docs/EVIDENCE_CREDIT.md (credit_report.py's page over the phase-1 sweeps),
benchmarks/results/INDEX.md (which results file backs which section, with its command and
commit) and README.md's generated blocks (between `<!-- report.py: NAME -->` and
`<!-- report.py: end NAME -->`). `--root DIR` writes the same files under DIR instead of the
repository (README.md is read from the repository); tests/test_generated_docs.py does so and
compares. Every results JSON must back a section: one that none reads is refused by name.

The tables are the benchmarks' own table writers (evidence.table, credit_report.section,
weighting.table, scale.markdown, guidance_cost.table, ...) run on the committed JSON; the
sentences around them are format strings over the same JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import credit_report
import evidence
import profile_cell
from credit_report import _f
from tables import METHODS, _md_table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
EVIDENCE = "docs/EVIDENCE.md"
CREDIT = "docs/EVIDENCE_CREDIT.md"
PERFORMANCE = "docs/PERFORMANCE.md"  # written by profile_cell.render
INDEX = "benchmarks/results/INDEX.md"
README = "README.md"
COMMAND = "python benchmarks/report.py"
CRITIC_SWEEPS = ("critic_sweep_default.json", "critic_sweep_steps1000.json",
                 "critic_sweep_gamma099.json", "critic_sweep_reg.json",
                 "critic_sweep_generator3.json", "critic_sweep_generator3_steps1000.json",
                 "critic_sweep_generator3_reg1500.json")


def load(name: str) -> dict:
    data = json.loads((RESULTS / name).read_text())
    for cell in data.get("cells", []):  # JSON keys are strings; evidence.py's seeds are ints
        if cell.get("by_seed"):
            cell["by_seed"] = {int(s): b for s, b in cell["by_seed"].items()}
    return data


def provenance(name: str, data: dict) -> str:
    return (f"`{name}`: `{data['command']}` at commit `{data['commit'][:12]}` "
            f"(package defaults digest `{data['settings_digest']}`)")


def fig(value: float, interval) -> str:
    return f"{value:.2f} [{interval[0]:.2f}, {interval[1]:.2f}]"


def signed(value: float, interval) -> str:
    return f"{value:+.2f} [{interval[0]:+.2f}, {interval[1]:+.2f}]"


# ---- the evidence runs (evidence.py) ---------------------------------------------------------
def evidence_differences(data: dict) -> list[dict]:
    """The file's differences; where they lack the `seeds` field that difference_table reads,
    evidence.differences recomputes them from the file's cells (its bootstrap is seeded, so the
    values are the stored ones)."""
    if all("seeds" in d for d in data["differences"]):
        return data["differences"]
    return evidence.differences(data["cells"])


def evidence_tables(data: dict) -> str:
    diffs = evidence_differences(data)
    text = evidence.table(data["cells"])
    return text + ("\n\n" + evidence.difference_table(diffs) if diffs else "")


def cell_of(data: dict, task: str, regime: str, row: str) -> dict | None:
    return next((c for c in data["cells"] if (c["task"], c["regime"], c["row"])
                 == (task, regime, row) and c["rollouts"]), None)


def difference_of(data: dict, task: str, regime: str, minus: str, row: str = "hvd"
                  ) -> dict | None:
    """One unmatched difference of `row` minus `minus`, None where the file has none; task
    "mean" for the mean over tasks."""
    return next((d for d in evidence_differences(data)
                 if d["row"] == row and d["minus"] == minus and d["regime"] == regime
                 and not d["matched"] and (len(d["tasks"]) > 1) == (task == "mean")
                 and (task == "mean" or d["task"] == task)), None)


def seeds_text(seeds: list[int]) -> str:
    return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


def seeds_phrase(seeds: list[int]) -> str:
    """"seed 1" or "seeds 1-3"."""
    return f"seed{'s' if len(seeds) > 1 else ''} {seeds_text(seeds)}"


def preset_text(data: dict) -> str:
    c = data["config"]
    dp_preset = c.get("backbone_settings", {}).get("dp", {}).get("policy_options.preset", "cpu")
    return (f"Diffusion Policy at its {dp_preset} preset, {c['critic_steps']:,} critic + "
            f"{c['policy_steps']:,} policy steps, {c['eval_episodes']} perturbed rollouts per run")


def generator1_text(rows: dict) -> str:
    """What generator 1's reported seeds gave (evidence_16k_rows.json), scarce and plentiful."""
    hvd, il = (cell_of(rows, "CupUpright", "scarce", r) for r in ("hvd", "il_expert"))
    scarce = difference_of(rows, "CupUpright", "scarce", "il_expert")
    plentiful = difference_of(rows, "mean", "plentiful", "il_expert")
    il_all = difference_of(rows, "mean", "plentiful", "il_all")
    return (
        f"On WB-Sim data of generator version 1 ({preset_text(rows)}, seeds "
        f"{seeds_text(hvd['seeds'])}), with {evidence.REGIMES['scarce'][0][1]} expert episodes "
        f"of Cup Upright HVD succeeded {fig(hvd['success_rate'], hvd['ci95'])} against "
        f"{fig(il['success_rate'], il['ci95'])} for imitation of the expert part (difference "
        f"{signed(scarce['difference'], scarce['ci95_bootstrap'])}); with experts plentiful it "
        f"was level with that imitation (mean over {' and '.join(plentiful['tasks'])}: "
        f"{signed(plentiful['difference'], plentiful['ci95_bootstrap'])}) and ahead of "
        f"imitation of all the data ({signed(il_all['difference'], il_all['ci95_bootstrap'])}).")


def todays_report() -> dict:
    """GENERATOR3_REPORT, refused unless its runs trained on today's generator's data (the
    headline calls its figures today's)."""
    from hvd_adapters.sim.dataset import GENERATOR_VERSION

    data = load(GENERATOR3_REPORT)
    versions = {r["data_version"] for r in data["runs"] if r.get("data_version")}
    if versions != {GENERATOR_VERSION}:
        raise SystemExit(f"{GENERATOR3_REPORT} holds runs on WB-Sim data of generator version(s) "
                         f"{sorted(versions)}, not today's {GENERATOR_VERSION}: point "
                         "todays_report at a results file of today's data")
    return data


def headline(data: dict, link: str) -> str:
    """The README's and docs/EVIDENCE.md's first paragraph: today's data's reported scarce
    figures (`data`, from todays_report), the two differences the hierarchy is judged by, and a
    pointer to generator 1's figures (`link`: the page that holds them)."""
    from hvd_adapters.sim.dataset import GENERATOR_VERSION

    rows = load("evidence_16k_rows.json")
    old = difference_of(rows, "CupUpright", "scarce", "il_expert")

    def mean(minus: str) -> str:
        d = difference_of(data, "mean", "scarce", minus)
        if d is None:
            return "not run"
        label = evidence.seeds_label(d)
        return (f"{signed(d['difference'], d['ci95_bootstrap'])} "
                f"(seed{'' if label.isdigit() else 's'} {label})")

    scarce = dict(evidence.REGIMES["scarce"])  # episodes per source (0: expert) and task
    return (
        f"In simulation (WB-Sim data of generator version {GENERATOR_VERSION}, {preset_text(data)}"
        f", {scarce[0]} expert episodes per task among {sum(scarce.values())}), success of "
        f"HVD and of imitation of the expert part (IL), reported {scarce_pairs(data)}. Mean over "
        f"the two tasks, HVD - IL: {mean('il_expert')}; HVD's hierarchical critic against one "
        f"flat critic: {mean('hvd_flat')}. On generator-1 data HVD led IL on Cup Upright with "
        f"{scarce[0]} expert episodes by {signed(old['difference'], old['ci95_bootstrap'])} "
        f"({link}).")


def scarce_pairs(data: dict) -> str:
    """"seeds 1-3: TASK HVD x [lo, hi] against IL y [lo, hi]; ..." for each task of `data` whose
    scarce cells of both rows have rollouts, led by the seeds they pooled (a cell that lacks
    some of them names its own)."""
    seeds = pooled_seeds(data)
    pairs = []
    for task in data["config"]["tasks"]:
        hvd, il = (cell_of(data, task, "scarce", r) for r in ("hvd", "il_expert"))
        if hvd and il:
            pairs.append(f"{task} HVD {cell_text(hvd, seeds)} against IL {cell_text(il, seeds)}")
    return f"{seeds_phrase(seeds)}: " + "; ".join(pairs)


def pooled_seeds(data: dict) -> list[int]:
    """The seeds of every cell of `data` that has rollouts."""
    return sorted({s for c in data["cells"] if c["rollouts"] for s in c["seeds"]})


def cell_text(c: dict | None, seeds: list[int]) -> str:
    """"x [lo, hi]", naming the cell's seeds where they are not all of `seeds`; "-" for None."""
    if c is None:
        return "-"
    return fig(c["success_rate"], c["ci95"]) + (
        "" if c["seeds"] == seeds else f" ({seeds_phrase(c['seeds'])})")


def data_version_text() -> str:
    """Generator 1's reported figures, then where the scarce regime stands on the later
    generators' data (SCARCE_REPORT on version 2's; GENERATOR3_TUNING and GENERATOR3_REPORT on
    version 3's)."""
    rows = load("evidence_16k_rows.json")
    return (f"{generator1_text(rows)} Those runs trained at commit `{rows['commit'][:12]}`. "
            "Version 2's data, in which every imperfect episode branched from one of "
            "a task's expert episodes (10 scenes per task in the scarce regime), floored both "
            f"methods: scarce regime, reported {scarce_pairs(load(SCARCE_REPORT))} "
            f"(`{SCARCE_REPORT}`). On version 3's data (one branching episode per expert episode "
            "and source, the others in scenes of their own: 60 scenes), scarce regime, the "
            f"tuning {scarce_pairs(load(GENERATOR3_TUNING))} (`{GENERATOR3_TUNING}`); reported "
            f"{scarce_pairs(load(GENERATOR3_REPORT))} (`{GENERATOR3_REPORT}`).")


SCARCE_REPORT = "evidence_scarce_report.json"  # generator-2 data
GENERATOR3_TUNING = "evidence_generator3_tuning.json"
GENERATOR3_REPORT = "evidence_generator3_report.json"


README_ROWS = ("il_expert", "il_all", "pct_bc", "hvd_paper", "hvd_flat", "hvd")


def readme_table(data: dict, name: str) -> str:
    """The README's table from results file `name`: success [Wilson 95 %] per task and regime
    that it ran, for the main rows, and HVD's difference from IL on the expert part and from
    one flat critic."""
    regimes = [(t, r) for r in ("scarce", "plentiful") for t in data["config"]["tasks"]
               if any(cell_of(data, t, r, row) for row in README_ROWS)]
    seeds = pooled_seeds(data)
    body = []
    for row in README_ROWS:
        cells = [cell_of(data, t, r, row) for t, r in regimes]
        if any(cells):
            body.append([METHODS[row][0]] + [cell_text(c, seeds) for c in cells])
    for minus, label in (("il_expert", "HVD - IL (expert part)"),
                         ("hvd_flat", "HVD - its flat-critic variant")):
        diffs = [difference_of(data, t, r, minus) for t, r in regimes]
        if any(diffs):
            body.append([f"**{label}**, bootstrap 95 %"]
                        + [signed(d["difference"], d["ci95_bootstrap"]) if d else "-"
                           for d in diffs])
    return (f"Success [Wilson 95 %], WB-Sim, {preset_text(data)}, {seeds_phrase(seeds)} "
            f"pooled unless a cell names its seeds; -: not run (`benchmarks/results/{name}`):"
            "\n\n" + _md_table(["row"] + [f"{t}, {r}" for t, r in regimes], body))


CREDIT_README = "critic_sweep_generator3.json"  # the tuning seed's phase 1 on today's data


def credit_sentence() -> str:
    """The README's paragraph on what the critic credits (CREDIT_README's cells, one per task):
    each level's paired AUC on its own part's mistakes under `increment`, the highest on other
    parts' under both credits, and the success AUC of the whole-body advantage alone."""
    d = load(CREDIT_README)
    runs = {Path(r["run"]).name.split("_")[1]: r for r in d["runs"]}  # NAME_TASK_REGIME_sSEED

    def per_task(value) -> str:
        return " / ".join(_f(value(r)) for r in runs.values())

    def other(r: dict, mode: str) -> float | None:
        return credit_report.paired_other_max(r["paired"][mode])

    parts = credit_report.PARTS
    unpaired = [n for n in parts
                if all(r["paired"]["increment"][n][n] is None for r in runs.values())]
    own = {n: per_task(lambda r, n=n: r["paired"]["increment"][n][n]) for n in parts}
    return (
        f"What the critic credits, phase 1 on the tuning seed's scarce data "
        f"({' / '.join(runs)}; `benchmarks/results/{CREDIT_README}`): with `level_credit: "
        "increment` (the default) a level ranks a chunk that holds its own part's uncorrected "
        "mistake below its twin from the same state at paired AUC "
        + ", ".join(f"{n} {own[n]}" for n in parts if n not in unpaired)
        + (f" ({', '.join(unpaired)}: no such pairs in these data)" if unpaired else "")
        + f", and another part's at most {per_task(lambda r: other(r, 'increment'))}; with "
        f"`paper` (u_i = Q_i - V) every level is blamed for an earlier level's mistake (up to "
        f"{per_task(lambda r: other(r, 'paper'))}). The whole-body advantage alone ranks a "
        "successful episode's chunks over a failed one's at AUC "
        f"{per_task(lambda r: r['outcome']['auc_whole_body_advantage'])} only; the run's "
        "weight, which also reads V(s), at "
        f"{per_task(lambda r: max(r['outcome']['auc_weight_run'].values()))}. A credit that "
        "knew WB-Sim's ground truth would rank them at "
        f"{per_task(lambda r: r['outcome']['auc_ground_truth']['every_mistake_chunk'])} if it "
        "marked every chunk that holds an uncorrected mistake, but at "
        f"{per_task(lambda r: r['outcome']['auc_ground_truth']['onset_chunks'])} if it marked "
        "only the mistakes' onset chunks, the only ones where the data also holds the expert's "
        "action from the same state ([docs/EVIDENCE_CREDIT.md](docs/EVIDENCE_CREDIT.md)).")


def section_evidence_rows() -> str:
    rows = load("evidence_16k_rows.json")
    return (f"{data_version_text()}\n\n"
            f"### Every row, reported seeds, generator-1 data\n\n{preset_text(rows)}; reported "
            "seeds; success is "
            "pooled over seeds x rollouts (Wilson 95 %), the bootstrap interval resamples "
            "seeds, then rollouts. Differences: the two cells bootstrapped independently; "
            "`matched` counts only the seeds both rows ran. Runs of `evidence_16k_report.json` "
            f"are counted where they trained the same settings (`--include`).\n\n"
            f"{provenance('evidence_16k_rows.json', rows)}\n\n{evidence_tables(rows)}")


def seeds_to_exclude_zero(d: dict) -> str:
    """Whether a difference's bootstrap interval excludes 0, and if not, about how many seeds
    per cell would at the measured spread (the interval's half-width shrinking as 1 / sqrt of
    the seeds, the rollouts per seed held)."""
    lo, hi = d["ci95_bootstrap"]
    if lo > 0 or hi < 0:
        return "excludes 0"
    seeds = min(len(s) for s in d["seeds"] + d["minus_seeds"])
    one_seed = (" (one seed: the interval holds only the rollouts' spread, not the seeds', so "
                "this is a lower bound)" if seeds == 1 else "")
    if d["difference"] == 0:
        return "includes 0; no difference was measured, so no number of seeds excludes it"
    need = math.ceil(seeds * ((hi - lo) / 2 / abs(d["difference"])) ** 2)
    return f"includes 0; at this spread about {need} seeds would exclude it{one_seed}"


def section_reported(name: str, title: str, about: str) -> str:
    """A results file of reported seeds, scarce regime (`about`: what its data were): IL on the
    expert part, HVD and HVD with a flat critic, and how far each difference is from 0."""
    data = load(name)
    lines = [f"- **{METHODS[d['row']][0]} - {METHODS[d['minus']][0]}**, {d['task']}, seeds "
             f"{evidence.seeds_label(d)}: {signed(d['difference'], d['ci95_bootstrap'])}; "
             f"{seeds_to_exclude_zero(d)}"
             for d in evidence_differences(data)
             if d["minus"] in ("il_expert", "hvd_flat") and not d["matched"]]
    return (f"### {title}\n\n{preset_text(data)}; {about} The rows the hierarchy is judged "
            "by: imitation of the expert part, HVD, and HVD with one flat critic."
            f"\n\n{provenance(name, data)}\n\n{evidence_tables(data)}"
            + ("\n\n" + "\n".join(lines) if lines else ""))


def section_scarce_reports() -> str:
    """The reported seeds of the scarce regime on WB-Sim's generator-3 data (one branching
    episode per expert episode and source) and on generator 2's (every imperfect episode
    branching from an expert one)."""
    return section_reported(
        GENERATOR3_REPORT, "Reported seeds on generator-3 data, scarce regime",
        "WB-Sim data of generator version 3: per task and imperfect source, one episode "
        "follows each expert episode up to one part's mistake and the others start in scenes "
        "of their own, so the 80 episodes of a task hold 60 scenes.") + "\n\n" + section_reported(
        SCARCE_REPORT, "Reported seeds on generator-2 data, scarce regime",
        "WB-Sim data of generator version 2, in which every imperfect episode follows one of "
        "the task's 10 expert episodes up to one part's mistake, so the 80 episodes of a task "
        "hold 10 scenes. The seed's remaining cells were stopped when version 3's data "
        "replaced these.")


def section_evidence_others() -> str:
    parts = []
    for name, title in (
            ("evidence_16k_tuning.json", "Tuning seed: the batch drawn by weight against "
             "uniformly (`policy_sampling`)"),
            ("evidence_16k_report.json", "Reported seeds of the weighted draw's first runs"),
            ("evidence_credit_tuning.json", "Tuning seed: each level's credit, increment "
             "(the default) against Eq. 7's u_i (`level_credit`)"),
            ("evidence_small_8k_tuning.json", "Tuning seed: a cheaper preset (U-Net "
             "(32, 64, 128), 8,000 policy steps, DDIM in 10 steps), not adopted"),
            ("evidence_generator2_tuning.json", "Tuning seed on generator-2 data: IL on the "
             "expert part, and HVD with u_i credit and critics on every episode"),
            ("evidence_wipeboard_tuning.json", "Tuning seed on generator-2 data, WipeBoard: IL "
             "on the expert part and HVD (the defaults), rollouts in batches of 30"),
            (GENERATOR3_TUNING, "Tuning seed on generator-3 data (one branching episode per "
             "expert episode and source, the others in scenes of their own)")):
        data = load(name)
        parts.append(f"### {title}\n\n{preset_text(data)}, unless the row says otherwise.\n\n"
                     f"{provenance(name, data)}\n\n{evidence_tables(data)}")
    return "\n\n".join(parts + [section_cheaper_presets()])


CHEAPER_PRESETS = ("evidence_plentiful_il_tuning.json", "evidence_ema_4k_tuning.json",
                   "evidence_ema_8k_tuning.json", "evidence_unet2_10k_tuning.json",
                   "evidence_unet2_ema_10k_tuning.json")


def section_cheaper_presets() -> str:
    """IL on plentiful Cup Upright's expert part, tuning seed, at the evidence preset and at
    each cheaper variant tried: success and what the cell cost (one thread each)."""
    body, base = [], None
    for name in CHEAPER_PRESETS:
        data = load(name)
        run = data["runs"][0]
        settings = run["settings"]
        cost = run["train_wall_s"] + run["eval_wall_s"]
        base = base or cost
        unet = (settings.get("policy_options.diffusion") or {}).get("down_dims", [64, 128, 256])
        lo, hi = data["cells"][0]["ci95"]
        body.append([f"`{data['preset']}`", f"{settings['policy_steps']:,}",
                     str(tuple(unet)), f"{settings.get('policy_ema_decay', 0.0):g}",
                     str(run.get("eval_batch_size", 1)),
                     f"{data['cells'][0]['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]",
                     f"{data['cells'][0]['stage_score']:.2f}",
                     f"{run['train_wall_s']:,.0f}", f"{run['eval_wall_s']:,.0f}",
                     f"{cost / base:.2f}"])
    files = ", ".join(f"`benchmarks/results/{n}`" for n in CHEAPER_PRESETS)
    commands = "\n".join(f"- {provenance(n, load(n))}" for n in CHEAPER_PRESETS)
    return ("### Tuning seed: cheaper presets, IL on plentiful Cup Upright's expert part\n\n"
            "The evidence preset (first row) and each variant tried to cut its cost, on the "
            "tuning seed's generator-2 data; one thread each, two runs at a time (wall seconds "
            "of a shared machine: read the last column's ratios). None holds the evidence "
            "preset's success, so none was adopted (the first row's checkpoint, rolled out again "
            "in \"Batched rollouts\" below, shows how much 30 rollouts of one policy vary). "
            + files + ".\n\n" + commands + "\n\n"
            + _md_table(["preset", "policy steps", "U-Net", "policy_ema_decay",
                         "rollouts in batches of", "success [Wilson 95 %]", "stage score",
                         "train s", "rollout s", "cell / evidence's"], body))


# ---- what the critics and weights do ---------------------------------------------------------
WEIGHTING_TODAY = "weighting_generator3.json"


def weighting_finding(data: dict) -> str:
    """Whether V(s) in the baseline is still needed, per task: expert / rollout and err/clean
    (the range over levels) of the default weighting against the same on the advantage alone."""
    import weighting

    def values(run: dict, setting: str, key: str) -> list[float]:  # one per level that has it
        row = next(r for r in run["rows"] if r["setting"] == setting)
        return [lv[key] for lv in row["levels"].values() if lv.get(key) is not None]

    def span(run: dict, setting: str, key: str) -> str:
        low, high = min(values(run, setting, key)), max(values(run, setting, key))
        return f"{low:.2f}" if f"{low:.2f}" == f"{high:.2f}" else f"{low:.2f}-{high:.2f}"

    def per_task(setting: str, key: str) -> str:
        return " / ".join(span(run, setting, key) for run in data["runs"])

    def ratios(setting: str) -> list[float]:
        return [v for run in data["runs"] for v in values(run, setting, "expert_over_rollout")]

    cells = [Path(run["dataset"]).name.split("_") + [Path(run["run"]).name.rsplit("_s", 1)[1]]
             for run in data["runs"]]  # TASK_REGIME, and the run folder's _sSEED
    tasks = " / ".join(task for task, *_ in cells)
    regimes, seeds = ({c[i] for c in cells} for i in (1, 2))
    needed = min(ratios(weighting.DEFAULT_ROW)) > max(ratios(weighting.ADVANTAGE_ALONE_ROW))
    return (f"On today's data ({tasks}, {', '.join(sorted(regimes))}, training seed "
            f"{', '.join(sorted(seeds))}), the default weighting "
            f"(`{weighting.DEFAULT_ROW}`) weights expert chunks over rollout chunks "
            f"{per_task(weighting.DEFAULT_ROW, 'expert_over_rollout')}x, and imperfect chunks "
            f"holding their level's part's uncorrected mistake over clean ones "
            f"{per_task(weighting.DEFAULT_ROW, 'err_over_clean')}x (range over levels). On the "
            f"advantage alone (`{weighting.ADVANTAGE_ALONE_ROW}`: state_value_share 1) those are "
            f"{per_task(weighting.ADVANTAGE_ALONE_ROW, 'expert_over_rollout')}x and "
            f"{per_task(weighting.ADVANTAGE_ALONE_ROW, 'err_over_clean')}x: "
            + ("with the critic's episode ends fixed, what separates expert from rollout data in "
               "the weights is still V(s) in the baseline, so the default keeps "
               "state_value_share 0.5." if needed else
               "the advantage alone separates expert from rollout data as well as the default on "
               "some level, so state_value_share 0.5 is worth measuring again."))


def section_weighting() -> str:
    import weighting

    today, older = load(WEIGHTING_TODAY), load("weighting_cup.json")
    return ("### Weighting sweep: each preset's weights by source and by erring part\n\n"
            "Per level: mean weight of expert over rollout chunks, of imperfect chunks that hold "
            "an uncorrected mistake of that level's part over clean ones (a dash: the data has "
            "none), and the weights' effective sample size, on the cached advantages of phase-1 "
            f"runs.\n\n{weighting_finding(today)}\n\n"
            f"{provenance(WEIGHTING_TODAY, today)}\n\n"
            + "\n\n".join(weighting.table(run) for run in today["runs"])
            + "\n\nOn generator-1 data (Cup Upright, plentiful and scarce; every mistake counted "
            "as erring, corrected or not, since that data has no `error_corrected`):\n\n"
            f"{provenance('weighting_cup.json', older)}\n\n"
            + "\n\n".join(weighting.table(run) for run in older["runs"]))


RUNS_AT_COMMIT = ("The runs named are the evidence preset's runs as trained at the commit given "
                  "(`git show COMMIT:benchmarks/tables.py` holds that preset's budget).")


PARTS = ("base", "torso", "arms")
SOURCES = ("expert", "imperfect", "rollout")


def credit_matrix(run: dict) -> str:
    """AUC of each level's advantage ranking a clean imperfect chunk over one where a part
    errs, and the mean weight by source (credit.py's analyse)."""
    weights = run.get("mean_weight_normalized") or run["mean_weight"]
    body = [[level] + [f"{run['auc'][level].get(p, float('nan')):.2f}" for p in PARTS]
            + [" / ".join(f"{weights[level][s]:.2f}" for s in SOURCES)]
            for level in run["levels"]]
    return (f"`{Path(run['run']).name}` ({run['frames']:,} frames; clean imperfect chunks "
            f"{run['chunks_clean_imperfect']:,}, erring "
            + ", ".join(f"{p} {n}" for p, n in run["chunks_with_error"].items()) + ")\n\n"
            + _md_table(["level", "AUC: base errs", "torso errs", "arms errs",
                         "mean weight expert / imperfect / rollout"], body))


def outcome_table(run: dict) -> str:
    rows = []
    for source in ("imperfect", "rollout"):
        o = run["outcome"].get(source)
        if not o:
            continue
        episodes = o["episodes"]
        rows.append([source, f"{episodes['succeeded']} / {episodes['failed']}"]
                    + [f"{o['mean_weight'][lv]['succeeded']:.2f} / "
                       f"{o['mean_weight'][lv]['failed']:.2f}" for lv in run["levels"]])
    return (f"`{Path(run['run']).name}`\n\n"
            + _md_table(["source", "episodes succeeded / failed"]
                        + [f"{lv}: mean weight succeeded / failed" for lv in run["levels"]],
                        rows))


def section_credit() -> str:
    parts = ["### Credit by part: does a level's advantage flag its own part's mistakes?\n\n"
             "AUC 0.5: the level cannot tell a chunk where the part errs from a clean one; 1: it "
             "always ranks the clean one higher."]
    for name in ("credit_cup.json", "credit_cpu.json"):
        data = load(name)
        parts.append(provenance(name, data) + "\n\n"
                     + "\n\n".join(credit_matrix(run) for run in data["runs"]))
    parts.append("### Weights by episode outcome\n\nMean phase-2 weight of the chunks of "
                 "succeeded and failed non-expert episodes (WB-Sim records each episode's "
                 f"outcome). {RUNS_AT_COMMIT}")
    for name in ("credit_outcome_scarce.json", "credit_outcome_plentiful.json"):
        data = load(name)
        parts.append(provenance(name, data) + "\n\n"
                     + "\n\n".join(outcome_table(run) for run in data["runs"]))
    return "\n\n".join(parts)


def section_probe() -> str:
    import critic_probe

    data = load("critic_probe_cup.json")
    return ("### Does the critic rank chunks at one state?\n\nP(Q(s, a) > Q(s, a')) of the "
            "dataset's chunk a over alternatives a' at the same state (0.5: no preference), per "
            f"source of the states and kind of alternative. {RUNS_AT_COMMIT}\n\n"
            f"{provenance('critic_probe_cup.json', data)}\n\n{critic_probe.table(data['runs'])}")


# ---- inference and cost ----------------------------------------------------------------------
def section_guidance() -> str:
    import guidance_cost

    cost = load("guidance_cost.json")
    parts = ["### Critic-guided inference: latency", provenance("guidance_cost.json", cost),
             guidance_cost.table(cost["results"]),
             "### Critic-guided inference: success, guided against unguided", RUNS_AT_COMMIT]
    for name in ("guidance_success_scarce.json", "guidance_success_plentiful.json"):
        data = load(name)
        g = data["guidance"]
        body = [[r["run"], r["critics"], r["regime"], str(r["episodes"]),
                 f"{fig(r['unguided']['success_rate'], r['unguided']['success_ci95'])} / "
                 f"{r['unguided']['stage_score']:.2f}",
                 f"{fig(r['guided']['success_rate'], r['guided']['success_ci95'])} / "
                 f"{r['guided']['stage_score']:.2f}"] for r in data["rows"]]
        parts.append(f"{provenance(name, data)}; guidance {g['samples']} samples, rule "
                     f"{g['rule']}, level {g['level']}\n\n"
                     + _md_table(["run", "critics", "regime", "rollouts",
                                  "unguided success [Wilson 95 %] / stage",
                                  "guided success [Wilson 95 %] / stage"], body))
    return "\n\n".join(parts)


COST_ROWS = (  # (what, key in cost_<backbone>.json, format)
    ("phase-2 step with cached weights / plain IL step", "ratio_phase2_over_il", "{:.2f}"),
    ("the same, on the same batch", "ratio_phase2_over_il_same_batch", "{:.2f}"),
    ("hierarchical critic step (3 levels) / flat", "ratio_hierarchical_over_flat", "{:.2f}"),
    ("wrapped select_action / the adapter's sample_actions", "ratio_wrapped_over_unwrapped",
     "{:.2f}"),
    ("data loading share of a phase-2 step", "data_loading_share", "{:.2%}"),
    ("our phase-2 step / LeRobot's own step", "ratio_ours_over_lerobot_step", "{:.2f}"),
    ("policy samples/s", "policy_samples_per_s", "{:.0f}"),
    ("critic samples/s", "critic_samples_per_s", "{:.0f}"),
    ("peak RSS of the process, MB", "peak_rss_mb", "{:.0f}"),
)


def section_cost() -> str:
    import scale

    names = ("cost_dp.json", "cost_pi0.json", "cost_wbvima.json")
    runs = [load(n) for n in names]

    def value(run: dict, key: str, form: str) -> str:
        return "-" if run.get(key) is None else form.format(run[key])

    body = [[what] + [value(r, key, form) for r in runs] for what, key, form in COST_ROWS]
    data = load("scale_cpu.json")
    optimizer = load("optimizer_cpu.json")
    return "\n\n".join([
        "### The cost of HVD against plain imitation\n\nRatios of medians over alternating "
        "rounds in one process, one thread, each backbone at its CPU size on toy data "
        "(batch " + ", ".join(str(r["batch"]) for r in runs) + ").",
        "\n".join(f"- {provenance(n, r)}" for n, r in zip(names, runs, strict=True)),
        _md_table(["ratio"] + [r["backbone"] for r in runs], body),
        "### Camera datasets at scale", provenance("scale_cpu.json", data),
        scale.markdown(data).strip(),
        "### Fused AdamW", provenance("optimizer_cpu.json", optimizer),
        _md_table(["DP cpu U-Net, median ms", "AdamW default", "fused", "default / fused"],
                  [[step.replace("_ms", "").replace("_", " "),
                    f"{optimizer['median']['default'][step]:.1f}",
                    f"{optimizer['median']['fused'][step]:.1f}",
                    f"{ratio:.2f}"]
                   for step, ratio in optimizer["ratio_default_over_fused"].items()]),
        section_batched_rollouts()])


BATCHED_ROLLOUTS = ("eval_batch_cpu.json", "eval_batch_cpu_60.json")


def section_batched_rollouts() -> str:
    import eval_batch

    runs = [(name, load(name)) for name in BATCHED_ROLLOUTS]
    first = runs[0][1]
    tables = "\n\n".join(
        f"{data['episodes']} episodes from evaluation seed {data['eval_seed']}: "
        f"{provenance(name, data)}\n\n{eval_batch.markdown(data)}" for name, data in runs)
    return ("### Batched rollouts\n\n"
            f"One checkpoint (`{first['checkpoint']}`, the evidence preset's IL on plentiful "
            f"{first['task']}'s expert part, tuning seed) rolled out under the perturbations at "
            "each `hvd-wrap eval --batch-size`, one process at a time, one thread. The episodes "
            "and seeds are the same at every batch size; the sampling noise is drawn per batch, "
            "so success differs between batch sizes by sampling noise alone (with a noiseless "
            "sampler every action is the same: tests/sim/test_batched_eval.py).\n\n" + tables)


# ---- the extraction grid (evidence.py --grid) ------------------------------------------------
GRID_REPORT = "evidence_grid_report.json"
# earlier grid results whose runs the report counts (evidence.py --include): cells trained
# before their run folders were lost, each record matched to its cell by Job.trains_as
GRID_INCLUDED = ("evidence_grid_cup_s1_a.json", "evidence_grid_cup_s1_b.json")
# the grid's results file counts its own earlier runs too: a clone that lacks their run folders
# runs only the cells still missing
GRID_COMMAND = ("python benchmarks/evidence.py --grid all --jobs 2 "
                + " ".join(f"--include benchmarks/results/{n}"
                           for n in (GRID_REPORT, *GRID_INCLUDED)))


def grid_budget_text(data: dict) -> str:
    c = data["config"]
    return (f"{data['regime']} regime, {c['critic_steps']:,} critic + {c['policy_steps']:,} "
            f"policy steps, {c['eval_episodes']} perturbed scenes per run, the same for every "
            "row of a task and training seed")


def cell_seeds(cell: dict) -> list[int]:
    """The training seeds a grid cell's runs measured ([] where none ran)."""
    return (cell["statistics"] or {}).get("seeds", [[]])[0]


def grid_missing(data: dict) -> list[str]:
    """"backbone task row (seeds ...)" for each grid cell short of its seed range's seeds."""
    full = data["seed_list"]
    out = []
    for c in data["cells"]:
        missing = [s for s in full if s not in cell_seeds(c)]
        if missing:
            out.append(f"{c['backbone']} {c['task']} {c['row']} "
                       f"({seeds_phrase(missing)})")
    return out


def grid_devices(data: dict) -> str:
    """Where the grid's runs trained (each run's summary names its device): one sentence."""
    where: dict[str, list[str]] = {}
    for c in data["cells"]:
        if c["episodes"]:
            for device in c.get("devices") or [evidence.UNRECORDED_DEVICE]:
                where.setdefault(device, []).append(f"{c['backbone']} {c['task']} {c['row']}")
    if len(where) <= 1:
        return "".join(f"Every run trained on {d}. " for d in where)
    return "Devices: " + "; ".join(f"{d}: {', '.join(cells)}" for d, cells in where.items()) + ". "


def grid_indicators(data: dict) -> str:
    """How often a conditioned row's inference condition (every indicator positive) occurs
    outside the expert frames, per seed whose run recorded it (DESIGN.md item 8: the
    combination sampled must occur in the data): one sentence, "" where none recorded it."""
    parts = []
    for c in data["cells"]:
        shares = c.get("indicators") or {}
        if not shares:
            continue
        seeds = sorted(shares, key=int)
        figures = ", ".join(f"{shares[s]['all_positive_share_outside_expert']:.3f} "
                            f"({shares[s]['all_positive_share']:.3f} of all)" for s in seeds)
        unrecorded = [s for s in cell_seeds(c) if str(s) not in shares]
        parts.append(f"{c['backbone']} {c['task']} {c['row']} {figures} "
                     f"({seeds_phrase([int(s) for s in seeds])}"
                     + (f"; {seeds_phrase(unrecorded)} not recorded" if unrecorded else "")
                     + ")")
    if not parts:
        return ""
    return ("Conditioned rows, the share of the non-expert samples positive on every "
            "indicator (what inference conditions on; expert frames are all positive) and of "
            "all samples: "
            + "; ".join(parts) + ". ")


def grid_section(data: dict, name: str = GRID_REPORT) -> str:
    """The extraction grid's section: evidence.grid_table over the grid's results file (stage
    score and success with intervals; paired differences from IL and from the flat critic;
    "-": not run), the cells still missing and the command that runs them."""
    missing = grid_missing(data)
    again = sorted({f"{c['backbone']} {c['task']} {c['row']}" for c in data["cells"]
                    if c["seeds_reevaluated"]})
    return (f"### Every cell\n\n{grid_budget_text(data)}. Intervals: 95 % "
            "hierarchical bootstrap, training seeds then scenes within each; differences "
            "paired by training seed and scene. "
            + (f"Rolled out again from an earlier training (the rest trained for the "
               f"grid): {'; '.join(again)}. " if again else "")
            + grid_devices(data)
            + grid_indicators(data)
            + (f"Not run yet: {'; '.join(missing)} (`{GRID_COMMAND}` runs them; finished "
               "cells are reused). " if missing else "")
            + f"\n\n{provenance(name, data)}\n\n{evidence.grid_table(data)}")


def _row(row: str) -> str:
    return evidence.grid_label(row)


def _named(row: str) -> str:  # a row's name in a sentence, which lists and commas surround
    return f'"{_row(row)}"'


def grid_choice_text(choice: dict) -> str:
    """Rule 3's reading of one backbone (evidence.grid_choice): what it compared, what it
    dropped and why, what it chose, and whether the code's default is that row."""
    label = evidence.GRID[choice["backbone"]].label
    default = choice["default"]
    if not choice["candidates"]:
        return (f"{label}: no extraction row measured yet; the default stays what the "
                f"factorisation rule gives ({_named(default)}).")

    def figure(r: str) -> str:
        (st, st_ci), (su, su_ci) = choice["stage_score"][r], choice["success"][r]
        return f"{_named(r)} stage score {fig(st, st_ci)}, success {fig(su, su_ci)}"

    parts = [f"{label}, on {', '.join(choice['tasks'])}: " + "; ".join(
        figure(r) for r in choice["candidates"]) + "."]
    for r, why in choice["excluded"].items():
        parts.append(f"{_named(r)} is dropped: success below {_named(why['below'])} by "
                     f"{signed(why['success_difference'], why['ci95'])} (paired).")
    best, chosen = choice["best_stage_score"], choice["chosen"]
    if chosen != best:
        tie = choice["ties"][chosen]
        parts.append(f"The highest stage score is {_named(best)}'s, but its paired difference "
                     f"from the simpler {_named(chosen)}, "
                     f"{signed(tie['stage_score_difference'], tie['ci95'])}, "
                     f"includes 0: the tie keeps {_named(chosen)}.")
    else:
        parts.append(f"The highest stage score, with no simpler row tied, is {_named(best)}'s.")
    if choice["complete"]:
        parts.append(f"Rule 3 chooses {_named(chosen)}; the code's default trains "
                     f"{_named(default)}" + (" (the same row)." if chosen == default else
                                           ": they differ."))
    else:
        missing = ", ".join(_named(r) for r in choice["unmeasured"]) or "none"
        parts.append(f"Provisional: the grid is not complete here (rows not measured on these "
                     f"tasks: {missing}; other tasks or seeds missing as the table shows), so "
                     f"the default stays what the factorisation rule gives: {_named(default)}"
                     + (", the row the measured cells choose too." if chosen == default else
                        f", not the {_named(chosen)} the measured cells would choose."))
    return " ".join(parts)


def grid_headline(data: dict) -> str:
    """The README's and docs/EVIDENCE.md's first paragraph: each grid backbone's default
    extraction against IL on the expert part and against the flat critic, stage score and
    success paired, on the cells measured (the mean over the tasks where both ran)."""
    from hvd_adapters.sim.dataset import GENERATOR_VERSION

    scarce = dict(evidence.REGIMES["scarce"])
    diffs = {(d["backbone"], d["task"], d["row"], d["minus"]): d for d in data["differences"]}
    sentences = []
    for choice in data["choices"]:
        backbone, row = choice["backbone"], choice["default"]
        layout = data["grid"][backbone]
        said = []
        for minus, name in (("il_expert", "IL on the expert part"),
                            ("hvd_flat", "one flat critic")):
            task = "mean" if (backbone, "mean", row, minus) in diffs else next(
                (t for t in layout["tasks"] if (backbone, t, row, minus) in diffs), None)
            if task is None:
                said.append(f"against {name}: not run yet")
                continue
            d = diffs[(backbone, task, row, minus)]
            where = ("mean over " + ", ".join(layout["tasks"]) if task == "mean" else task)
            said.append(
                f"against {name}, stage score "
                f"{signed(d['stage_score_difference'], d['stage_score_difference_ci95'])}, "
                f"success {signed(d['success_difference'], d['success_difference_ci95'])} "
                f"({where}, {seeds_phrase(d['seeds'][0])})")
        sentence = (f"{layout['label'].split(' (')[0]}, HVD's default ({_named(row)}) "
                    + "; ".join(said) + ".")
        chosen = choice["chosen"]
        against_flat = [d for (b, _, r, m), d in diffs.items()
                        if (b, r, m) == (backbone, row, "hvd_flat")]
        behind = bool(against_flat) and all(d["stage_score_difference_ci95"][1] < 0
                                            for d in against_flat)
        if chosen == "hvd_flat":
            sentence += (" Here the hierarchy loses: " if behind else
                         " Here the hierarchy does not beat one flat critic (a tie keeps the "
                         "simpler row): ") + "on the cells measured, rule 3 chooses one flat critic"
        elif chosen and chosen != row:
            sentence += f" On the cells measured, rule 3 chooses {_named(chosen)}"
        if chosen and chosen != row:
            sentence += (" (provisional until the grid is complete; the default stays the "
                         "factorisation rule's, and `hierarchy: flat` is a setting).")
        sentences.append(sentence)
    measured = sum(len(c["episodes"]) for c in data["cells"])
    wanted = len(data["cells"]) * len(data["seed_list"])
    return (f"In simulation (WB-Sim data of generator version {GENERATOR_VERSION}, "
            f"{grid_budget_text(data)}, {scarce[0]} expert episodes per task among "
            f"{sum(scarce.values())}), differences paired by scene and training seed with "
            "95 % hierarchical bootstrap intervals: " + " ".join(sentences)
            + f" The grid behind these is {measured} of its {wanted} runs; the rest and the "
            "command that runs them: docs/EVIDENCE.md, \"The extraction grid\".")


def seeds_ran(data: dict, backbone: str, rows: tuple[str, ...] | None = None) -> str:
    """"report seeds 1-3" where every cell of `rows` (None: all) that ran ran all of them;
    else "of report seeds 1-3, run: seed 1" or, where the rows ran different seeds, each row's
    ("of report seeds 1-3, run: IL (expert part) seed 1; HVD, flat critic (all) seeds 1-3")."""
    full = data["seed_list"]
    per_row: dict[str, set[int]] = {}
    for c in data["cells"]:
        if c["backbone"] == backbone and (rows is None or c["row"] in rows):
            per_row.setdefault(c["row"], set()).update(int(s) for s in c["episodes"])
    ran = [sorted(seeds) for seeds in per_row.values() if seeds]
    if ran and all(seeds == full for seeds in ran):
        return f"report {seeds_phrase(full)}"
    where = " (per cell: docs/EVIDENCE.md's grid)"
    if len({tuple(seeds) for seeds in ran}) > 1:
        order = rows or tuple(per_row)
        return (f"of report {seeds_phrase(full)}, run: "
                + "; ".join(f"{_row(r)} {seeds_phrase(sorted(per_row[r]))}"
                            for r in order if per_row.get(r)) + where)
    return f"of report {seeds_phrase(full)}, run: {seeds_phrase(ran[0]) if ran else 'none'}{where}"


def grid_default_table(data: dict, backbone: str, row: str = "hvd") -> str:
    """The README's table for one backbone's default extraction `row`: per task (and the mean
    over the tasks), stage score and success [95 %] of IL on the expert part, the default and
    the flat critic, and the default's paired differences from the other two; "-": not run."""
    layout = data["grid"][backbone]
    tasks = layout["tasks"] + (["mean"] if len(layout["tasks"]) > 1 else [])
    cells = {(c["task"], c["row"]): c["statistics"] for c in data["cells"]
             if c["backbone"] == backbone}
    means = {m["row"]: m for m in data["means"] if m["backbone"] == backbone}
    diffs = {(d["task"], d["minus"]): d for d in data["differences"]
             if d["backbone"] == backbone and d["row"] == row}

    def stats(task: str, r: str) -> dict | None:
        return means.get(r) if task == "mean" else cells.get((task, r))

    shown = ("il_expert", row, "hvd_flat")  # the rows of the table and of its seeds phrase
    body = []
    for r in shown:
        for measure, key in (("stage score", "stage_score"), ("success", "success_rate")):
            body.append([f"{_row(r)}: {measure}"] + [
                fig(st[key], st[f"{key}_ci95"]) if (st := stats(t, r)) else "-" for t in tasks])
    for minus in ("il_expert", "hvd_flat"):
        for measure, key in (("stage score", "stage_score"), ("success", "success")):
            body.append([f"**{_row(row)} - {_row(minus)}**, {measure}, paired"] + [
                signed(d[f"{key}_difference"], d[f"{key}_difference_ci95"])
                if (d := diffs.get((t, minus))) else "-" for t in tasks])
    header = ["row"] + [t if t != "mean" else "mean of " + ", ".join(layout["tasks"])
                        for t in tasks]
    return (f"{layout['label']}, WB-Sim, {grid_budget_text(data)}, "
            f"{seeds_ran(data, backbone, shown)}; [95 %] hierarchical bootstrap (training "
            f"seeds, then scenes); -: not run (`benchmarks/results/{GRID_REPORT}`):\n\n"
            + _md_table(header, body))


def grid_default_tables(data: dict) -> str:
    """grid_default_table for each grid backbone, its default row (evidence.GRID_DEFAULT)."""
    return "\n\n".join(grid_default_table(data, c["backbone"], c["default"])
                       for c in data["choices"])


def section_grid() -> str:
    data = load(GRID_REPORT)
    return (grid_section(data) + "\n\n### Defaults chosen by the grid\n\nRule: for each "
            "factorisation, the default extraction is the row with the highest stage score "
            "on the mean over the tasks, among the rows whose success is not lower than "
            "another's beyond the paired interval; a tie (a simpler row's paired stage "
            "difference from it includes 0) keeps the simpler, in the order "
            + ", ".join(_named(r) for r in evidence.GRID_SIMPLER)
            + " (`evidence.grid_choice`).\n\n"
            + "\n\n".join(grid_choice_text(c) for c in data["choices"]))


def main_job_text() -> str:
    """What the main job printed from a fresh clone (main_job_cpu.json): the README's block."""
    data = load("main_job_cpu.json")
    load_before = data["load_average_before"][0]
    return (f"From a fresh clone of commit `{data['commit'][:12]}` on this {data['cpus']}-core "
            f"machine (load average {load_before:.1f} at the start), `bash scripts/run.sh` took "
            f"{data['wall_s'] / 60:.1f} minutes, {data['install_s'] / 60:.1f} of them installing "
            f"(`benchmarks/results/main_job_cpu.json`, `python benchmarks/main_job.py`). It "
            f"printed:\n\n```text\n{data['table']}\n```")


def main_job_context() -> str:
    """What the main job trained, how long each part took, and the 45-minute target."""
    data = load("main_job_cpu.json")
    demo, minutes = data["demo"], data["wall_s"] / 60
    trained = " and ".join(f"{r['label']} {r['train_s']:,.0f} s"
                           for r in demo["rows"].values())
    return (f"The demo trains the evidence cell on {demo['task']}'s scarce data at training seed "
            f"{demo['seed']} (the grid's tuning seed), the two trainings side by side, one core "
            f"each: {trained}; then {demo['eval_episodes']} paired scenes each. "
            f"{minutes:.1f} minutes is "
            + ("within" if minutes <= 45 else "over")
            + " the 45-minute target for the main job on this machine: the two trainings of "
            "2,000 critic + 16,000 policy steps take most of it.")


EXTRACTION_TOY = ("extraction_toy.json", "extraction_toy_seed1.json", "extraction_toy_seed2.json")
TOY_ROWS = (("uniform", "uniform weights (BC)"), ("whole_body", "whole-body weight"),
            ("per_dim", "per-dim weights, joint denoiser"),
            ("factorised", "per-factor weights, factorised model"),
            ("cond_both_good", "per-part conditioning, sampled \"both good\""),
            ("cond_both_good_cfg2", "the same, classifier-free guidance w = 2"),
            ("cond_part1_good", "per-part conditioning, \"part 1 good\""))


def section_extraction_toy() -> str:
    """benchmarks/extraction_toy.py over its seeds: each method's share of samples on a data
    mode, parts joined that never went together, and part 1's mean."""
    runs = [load(name) for name in EXTRACTION_TOY]
    seeds = " / ".join(str(r["config"]["seed"]) for r in runs)
    rows = []
    for key, label in TOY_ROWS:
        cells = [r["methods"][key] for r in runs]
        rows.append([label, " / ".join(f"{c['on_support']:.3f}" for c in cells),
                     " / ".join(f"{c['joined']:.3f}" for c in cells),
                     " / ".join(f"{c['mean'][0]:+.2f}" for c in cells)])
    return (f"`{runs[0]['command']}` (and `--seed 1`, `--seed 2`; {', '.join(EXTRACTION_TOY)}): "
            "a 2-part action from two modes (+1, +1) and (-1, -1), part 1 good only in the "
            "first and part 2 only in the second, a small MLP denoiser "
            f"({runs[0]['config']['diffusion_steps']} diffusion steps, "
            f"{runs[0]['config']['steps']} training steps), weights exp(1.5 delta); seeds "
            f"{seeds}, {runs[0]['config']['samples']} samples each (docs/TRAINING.md, "
            '"Extraction", reads them).\n\n'
            + _md_table(["method", "on a mode", "joined parts", "mean part 1"], rows))


# ---- the pages -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Section:
    title: str
    files: tuple[str, ...]  # the results JSONs it reads (the .md beside each: same command)
    write: Callable[[], str] | None  # its text in docs/EVIDENCE.md; None: on `page` alone
    page: str = EVIDENCE


SECTIONS = (
    Section("HVD against imitation: success in simulation",
            ("evidence_16k_rows.json", GENERATOR3_REPORT, SCARCE_REPORT),
            lambda: section_evidence_rows() + "\n\n" + section_scarce_reports()),
    Section("The settings behind the defaults",
            ("evidence_16k_tuning.json", "evidence_16k_report.json",
             "evidence_credit_tuning.json", "evidence_small_8k_tuning.json",
             "evidence_generator2_tuning.json", "evidence_wipeboard_tuning.json",
             GENERATOR3_TUNING,
             *CHEAPER_PRESETS),
            section_evidence_others),
    Section("What the weights do", (WEIGHTING_TODAY, "weighting_cup.json"), section_weighting),
    Section("What the critics credit",
            ("credit_cup.json", "credit_cpu.json", "credit_outcome_scarce.json",
             "credit_outcome_plentiful.json", "critic_probe_cup.json"),
            lambda: section_credit() + "\n\n" + section_probe()
            + "\n\nThe phase-1 sweeps on WB-Sim's branching data (paired twin chunks, onset AUC, "
            "held-out TD loss): [EVIDENCE_CREDIT.md](EVIDENCE_CREDIT.md)."),
    Section("Phase-1 credit sweeps", CRITIC_SWEEPS, None, page=CREDIT),
    Section("Critic-guided inference",
            ("guidance_cost.json", "guidance_success_scarce.json",
             "guidance_success_plentiful.json"), section_guidance),
    Section("Cost and scale",
            ("cost_dp.json", "cost_pi0.json", "cost_wbvima.json", "scale_cpu.json",
             "optimizer_cpu.json", *BATCHED_ROLLOUTS), section_cost),
    Section("Where an evidence cell's time goes", ("profile_cpu.json",), None, page=PERFORMANCE),
    Section("The extraction grid", (GRID_REPORT, *GRID_INCLUDED), section_grid),
    Section("What each extraction converges to: a toy", EXTRACTION_TOY, section_extraction_toy),
    Section("The main job from a fresh clone", ("main_job_cpu.json",),
            lambda: main_job_text() + "\n\n" + main_job_context()),
)


def evidence_page() -> str:
    today, grid = todays_report(), load(GRID_REPORT)
    parts = [f"# Evidence\n\nGenerated by `{COMMAND}` from `benchmarks/results/*.json`; do not "
             "edit by hand. Each table names the results file, command and commit it comes "
             "from ([benchmarks/results/INDEX.md](../benchmarks/results/INDEX.md) lists them). "
             "Speed profile: [PERFORMANCE.md](PERFORMANCE.md).\n\n"
             f"{grid_headline(grid)}\n\n{grid_default_tables(grid)}\n\n"
             f"Earlier, on 30 unpaired rollouts per run: {headline(today, 'below')}\n\n"
             f"{readme_table(today, GENERATOR3_REPORT)}"]
    parts += [f"## {s.title}\n\n{s.write()}" for s in SECTIONS if s.write is not None]
    return "\n\n".join(parts) + "\n"


def index_page() -> str:
    body = []
    for s in SECTIONS:
        for name in s.files:
            data = load(name)
            beside = " (+ .md)" if (RESULTS / name).with_suffix(".md").is_file() else ""
            body.append([f"`{name}`{beside}", f"{s.page}: {s.title}",
                         f"`{data['command']}`", f"`{data['commit'][:12]}`"])
    return (f"# Results index\n\nGenerated by `{COMMAND}`; do not edit by hand. Each results "
            "file, the section that reads it, the command that wrote it and the commit it "
            "ran on (a `.md` beside a JSON is the same command's table).\n\n"
            + _md_table(["file", "read by", "command", "commit"], body) + "\n")


def credit_page() -> str:
    return credit_report.page([Path("benchmarks/results") / n for n in CRITIC_SWEEPS])


def readme_blocks() -> dict[str, str]:
    grid = load(GRID_REPORT)
    return {"headline": grid_headline(grid),
            "evidence": grid_default_tables(grid) + "\n\n" + credit_sentence(),
            "main-job": main_job_text()}


def with_blocks(text: str, blocks: dict[str, str]) -> str:
    """`text` with each `<!-- report.py: NAME -->` ... `<!-- report.py: end NAME -->` block's
    body replaced by blocks[NAME]."""
    for name, body in blocks.items():
        start, end = f"<!-- report.py: {name} -->", f"<!-- report.py: end {name} -->"
        if text.count(start) != 1 or text.count(end) != 1:
            raise SystemExit(f"README.md needs one '{start}' line and one '{end}' line "
                             f"around the generated {name} block")
        head, rest = text.split(start)
        _, tail = rest.split(end)
        text = f"{head}{start}\n{body}\n{end}{tail}"
    return text


def unread_results() -> list[str]:
    read = {n for s in SECTIONS for n in s.files}
    return sorted(p.name for p in RESULTS.glob("*.json") if p.name not in read)


def pages() -> dict[str, str]:
    """{path relative to the repository: its generated text}."""
    unread = unread_results()
    if unread:
        raise SystemExit(f"benchmarks/results holds {', '.join(unread)}, which no section of "
                         "benchmarks/report.py reads: add it to a Section's files, or delete it")
    return {EVIDENCE: evidence_page(), CREDIT: credit_page(), INDEX: index_page(),
            PERFORMANCE: profile_cell.render(load("profile_cpu.json")),
            README: with_blocks((ROOT / README).read_text(), readme_blocks())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=ROOT,
                   help="write the pages under this folder (default: the repository)")
    args = p.parse_args(argv)
    for path, text in pages().items():
        out = args.root / path
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
