"""The paper's comparisons on WB-Sim: which runs each table needs, and its report.

    table1     IL on the expert part vs HVD on all data, per backbone (dp, wbvima, pi0 tiny),
               plus the row the paper lacks: IL on all data, unweighted (paper Table 1)
    table2     HVD without hierarchy (a flat critic), same data and budget (paper Table 2)
    table14    100 episodes of one task at 20 / 50 / 80 % expert: IL vs HVD (paper Table 14)
    ablations  multi-task vs single-task (Table 3), decomposition order (Table 15), residual
               decomposition (Table 16), and the advantage-normalisation switch

Each table's script (`table1.py`, `table14.py`, `ablations.py`) or `suite.py` (all of them,
sharing runs) builds these jobs and runs them with `common.run_jobs`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import (
    DataSpec,
    Job,
    bar_plot,
    cell,
    command_line,
    expert_fraction_mix,
    parse_deadline,
    run_jobs,
    write_results,
)

from hvd_adapters.extraction import trains_critics
from hvd_adapters.sim import evidence_cell

RESULTS = Path(__file__).resolve().parent / "results"

# Budgets. cpu: what fits this 2-core machine (the whole suite within 90 minutes, two one-thread
# jobs at a time); quick: a smoke test of the machinery; paper: the paper's scale, for a GPU.
ALL_TASKS = ("PenInsert", "CupUpright", "WipeBoard", "BasketCarry", "TrashDispose")
# the evidence preset, which the cheaper presets below vary: its cell's training and rollouts
# are hvd_adapters/sim/evidence_cell.py's, which `hvd-wrap demo` runs too
EVIDENCE = {
    "tasks": ("CupUpright", "WipeBoard"),
    "expert_episodes": 40,
    "critic_steps": evidence_cell.BUDGET["critic_steps"],
    "policy_steps": evidence_cell.BUDGET["policy_steps"],
    # 100 paired scenes per checkpoint (evidence_cell.eval_seed: the same for every method of a
    # task and training seed); a results file's runs say in their eval_episodes how many they had
    "eval_episodes": evidence_cell.EVAL_EPISODES,
    "eval_max_steps": None,
    # stepped together (hvd-wrap eval --batch-size): 5-6x less rollout time, the same episodes
    # (docs/EVIDENCE.md, "Batched rollouts"); the runs of evidence_16k_*.json rolled out one at
    # a time
    "eval_batch_size": evidence_cell.EVAL_BATCH_SIZE,
    "seeds": (1, 2, 3),
    "table14_total": 100,
    "log_freq": evidence_cell.BUDGET["log_freq"],
    "budget_min": None,
    "second_task": "PenInsert",
}


def _cheaper(policy_steps: int, dp_settings: dict, **preset) -> dict:
    """EVIDENCE at `policy_steps` with the dp cpu U-Net's settings changed by `dp_settings`."""
    return {**EVIDENCE, "policy_steps": policy_steps, **preset,
            "backbone_settings": {"dp": {"policy_options.preset": "cpu", **dp_settings}}}


PRESETS = {
    "quick": {
        "tasks": ("CupUpright",),
        "expert_episodes": 2,
        "critic_steps": 10,
        "policy_steps": 10,
        "eval_episodes": 2,
        "eval_max_steps": 20,
        "seeds": (0,),
        "table14_total": 6,
        "log_freq": 5,
        "budget_min": None,
        "second_task": "PenInsert",
    },
    "cpu": {
        "tasks": ("CupUpright",),
        "expert_episodes": 40,
        "critic_steps": 1000,
        "policy_steps": 2500,
        "eval_episodes": 10,
        "eval_max_steps": None,
        "seeds": (0,),
        "table14_total": 100,
        "log_freq": 100,
        "budget_min": 90,
        "second_task": "PenInsert",
    },
    # benchmarks/evidence.py: two tasks, 16,000 policy steps, 30 rollouts a run. At 8,000 policy
    # steps IL on plentiful Cup Upright's expert part succeeded 0.20-0.27 (seeds 1-2), at 16,000
    # 0.83 / 0.50 / 0.43 (seeds 0 / 1 / 2; rows il_expert_16k), inside the 0.3-0.9 where methods
    # can differ. A results JSON's `config` holds the steps its runs trained.
    # The second task, chosen on IL alone (plentiful, seed 1): IL on the expert part succeeded
    # 0.27 on WipeBoard (stage 0.67), 0.00 on PenInsert (0.18: grasped, never inserted) and 0.00
    # on BasketCarry (0.33)
    "evidence": EVIDENCE,
    # evidence's budget at half its policy steps on the dp cpu_small U-Net (half the channels,
    # DDIM in 10 steps at inference): side by side with evidence on one core each it trained
    # 2.0x the steps per CPU second, and a replan costs 69 ms of CPU against 237; but it learns
    # too little: IL on plentiful Cup Upright's expert part, tuning seed 0, 0.00 [0.00, 0.11]
    # (stage score 0.00; its loss stays at 0.25 where cpu's reaches 0.05 by step 1,000)
    "evidence_small_8k": {**EVIDENCE, "policy_steps": 8000, "eval_batch_size": 1,
                          "backbone_settings": {"dp": {"policy_options.preset": "cpu_small"}}},
    # Variants of evidence tried for a cheaper cell (docs/EVIDENCE.md, "cheaper presets"): a
    # quarter and half of its policy steps evaluated on the weights' moving average
    # (policy_ema_decay, as Diffusion Policy evaluates), and a two-level U-Net (64, 128), raw
    # and averaged (its 10,000 steps trained in 672 s beside evidence_ema_8k's 8,000 in 914 s:
    # 1.7x the steps per second). IL on plentiful Cup Upright's expert part, tuning seed: 0.07,
    # 0.30, 0.20, 0.20 against evidence's 0.80; none adopted
    "evidence_ema_4k": _cheaper(4000, {"policy_ema_decay": 0.9999}, eval_batch_size=1),
    "evidence_ema_8k": _cheaper(8000, {"policy_ema_decay": 0.9999}),
    "evidence_unet2_10k": _cheaper(10000, {"policy_options.diffusion": {"down_dims": [64, 128]}}),
    "evidence_unet2_ema_10k": _cheaper(
        10000, {"policy_options.diffusion": {"down_dims": [64, 128]}, "policy_ema_decay": 0.9999}),
    # the 3,000-step cell of main_job_cpu.json: 1,000 critic + 3,000
    # policy steps, 30 rollouts in one batch; undertrained (every method near the floor)
    "evidence_demo_3k": {**EVIDENCE, "critic_steps": 1000, "policy_steps": 3000,
                         "eval_episodes": 30, "eval_batch_size": 30},
    "paper": {
        "tasks": ALL_TASKS,
        "expert_episodes": 100,
        "critic_steps": 30000,  # the paper's value training steps and pi0's policy steps
        "policy_steps": 30000,
        "eval_episodes": 50,
        "eval_max_steps": None,
        "seeds": (0, 1, 2),
        "table14_total": 100,
        "log_freq": 500,
        "budget_min": None,
        "second_task": "PenInsert",
    },
}

# Per backbone: its dataset's modality and the CPU-scale settings of its recipes
# (recipes/<policy>/wb50-sim/*.yaml), the same for every method of a table. The critics read the
# state (and the task) only, for every backbone: WB-Sim's state holds the task's object points,
# and in this suite a PointNet critic ran at 28 samples/s against 550 for the state-only one (a
# wbvima HVD run's phase 1 would have taken 38 of the 90 minutes).
STATE_CRITIC = {"critic.use_point_cloud": False, "critic.image_keys": []}
# An entry's "policy" is the `hvd-wrap train --policy` it trains (default: its own name).
BACKBONES = {
    "dp": {"modality": {}, "settings": {"policy_options.preset": "cpu"}},
    "wbvima": {
        "modality": {"point_cloud": True},
        "settings": {"policy_options.preset": "cpu"},
        "critic_settings": STATE_CRITIC,
    },
    # WB-VIMA on the state alone (the extraction grid's: a policy that decodes part by part,
    # on DP's datasets): no point cloud in the data, none read
    "wbvima_state": {
        "policy": "wbvima",
        "modality": {},
        "settings": {"policy_options.preset": "cpu", "policy_options.use_point_cloud": False},
        "critic_settings": STATE_CRITIC,
    },
    "pi0": {
        "modality": {"cameras": True},
        "settings": {"policy_options.preset": "tiny", "policy_options.pi0": {"max_state_dim": 64}},
        "critic_settings": STATE_CRITIC,
    },
}
COMMON = evidence_cell.TRAIN_SETTINGS
METHODS = {
    "il_expert": ("IL (expert part)", {"method": "il_expert"}),
    # twice the evidence preset's policy steps: does IL on plentiful Cup Upright's expert part
    # (0.23 at 8,000 steps, seeds 1-2) reach 0.3 with a longer schedule? Seed 0:
    # 0.83 (IL), 0.40 (HVD); benchmarks/results/evidence_16k_tuning.json
    "il_expert_16k": ("IL (expert part), 16,000 policy steps", {"method": "il_expert",
                                                                "policy_steps": 16000}),
    "il_all": ("IL (all, unweighted)", {"method": "il_all"}),
    # per-part weights (paper Eq. 8) with `increment` credit, pinned whatever `method: hvd`
    # defaults to (awr_weights auto: per part on a policy that factorises by part, whole-body on
    # a joint one such as DP); a run whose config has no awr_weights was weighted per part
    "hvd": ("HVD, default weighting (normalized)", {"method": "hvd", "awr_weights": "per_part"}),
    # one whole-body weight per chunk from the hierarchical critic's last level (what auto
    # trains on DP: `hvd-wrap demo`'s HVD)
    "hvd_whole": ("HVD, whole-body weights (Q_L - V)", {"method": "hvd",
                                                        "awr_weights": "whole_body"}),
    # the batch drawn uniformly (policy_sampling uniform), at 16,000 policy steps
    "hvd_16k": ("HVD, default weighting, uniform draw, 16,000 policy steps",
                {"method": "hvd", "policy_steps": 16000, "policy_sampling": "uniform"}),
    "hvd_uniform": ("HVD, default weighting, uniform draw", {"method": "hvd",
                                                             "policy_sampling": "uniform"}),
    # il_expert_16k and hvd_16k_weighted train what il_expert and hvd train at this preset;
    # their run folders hold the 16,000-step tuning and reported runs under these names.
    # Phase 2 draws samples by their Eq. 10 weight (config policy_sampling): at 16,000 steps
    # plentiful HVD (0.40) trails IL (0.83), and HVD's batch holds ~14 expert samples of 32
    # where IL's holds 32, while its rollout frames (41 % of the batch) weigh 0.41
    "hvd_16k_weighted": ("HVD, default weighting, drawn by weight, 16,000 policy steps",
                         {"method": "hvd", "policy_steps": 16000,
                          "policy_sampling": "weighted"}),
    "hvd_paper": ("HVD, paper weighting (Eq. 7, alpha 1)", {"method": "hvd",
                                                            "weighting": "paper"}),
    # the default weighting with Eq. 7's level credit u_i = Q_i - V in place of its increments
    "hvd_u_credit": ("HVD, default weighting, level credit u_i = Q_i - V",
                     {"method": "hvd", "level_credit": "paper", "awr_weights": "per_part"}),
    # u_i credit with phase 1 on every episode (critic_holdout 0): the default weighting's
    # settings as they stood for the generator-1 evidence, on today's data
    "hvd_u_credit_all_episodes": ("HVD, default weighting, u_i credit, critics on every episode",
                                  {"method": "hvd", "level_credit": "paper",
                                   "critic_holdout": 0.0}),
    "hvd_sharp": ("HVD, sharper weights (target_ess 0.2)", {"method": "hvd", "target_ess": 0.2}),
    # flatter than the default: on scarce Cup Upright BC on every successful episode (ESS 0.65
    # of the data, uniform within it) beat HVD, whose default ESS 0.5 also varies the weights
    # within successful episodes, where its advantages rank chunks at AUC ~0.5 (credit.py).
    # Tuning seed 0: 0.00 success, stage 0.08 (default 0.07): no gain
    "hvd_ess08": ("HVD, flatter weights (target_ess 0.8)", {"method": "hvd", "target_ess": 0.8}),
    "hvd_mc": ("HVD, half Monte-Carlo critic targets (mc_return_mix 0.5)", {"method": "hvd",
                                                                     "mc_return_mix": 0.5}),
    "pct_bc": ("%BC (top 25 % by return)", {"method": "pct_bc"}),
    # scarce Cup Upright: 52 of its 80 episodes succeed, and only they return more than 0.3, so
    # the top 65 % are exactly the successes: BC on what HVD's default weights keep (their AUC of
    # a successful episode's chunks over a failed one's is 0.97-0.99: benchmarks/credit.py)
    "pct_bc_65": ("%BC (top 65 % by return)", {"method": "pct_bc", "pct_bc_fraction": 0.65}),
    # plentiful Cup Upright: 58 of 72 episodes succeed (returns >= 0.80, the rest <= 0.28)
    "pct_bc_80": ("%BC (top 80 % by return)", {"method": "pct_bc", "pct_bc_fraction": 0.8}),
    "filtered_bc": ("advantage-filtered BC", {"method": "filtered_bc"}),
    "hvd_flat": ("HVD, flat critic (all)", {"method": "hvd", "hierarchy": "flat"}),
    # advantage-conditioned extraction (hvd_adapters/extraction/): the policy learns every
    # chunk with its critic's advantage indicators as input and is sampled on "positive"; one
    # indicator per part, or one for the whole body (RECAP's, on this critic)
    "cond_part": ("advantage-conditioned, per part", {"method": "conditioned",
                                                      "condition_levels": "per_part"}),
    "cond_flat": ("advantage-conditioned, flat (RECAP on our critic)",
                  {"method": "conditioned", "condition_levels": "flat"}),
    "hvd_std": (
        "HVD, std-normalised advantages",
        {"method": "hvd", "advantage_normalization": "std"},
    ),
    "hvd_arms_first": (
        "HVD, order arms > torso > base",
        {"method": "hvd", "level_order": ["arms", "torso", "base"]},
    ),
    "hvd_residual": ("HVD, residual decomposition", {"method": "hvd", "critic.residual": True}),
}


def preset_for(preset_name: str, task: str | None = None) -> dict:
    """The preset's budget, for `task` (default: the preset's first task)."""
    preset = dict(PRESETS[preset_name])
    preset["task"] = task or preset["tasks"][0]
    if preset["second_task"] == preset["task"]:  # the multi-task row's other task
        preset["second_task"] = next(t for t in ALL_TASKS if t != preset["task"])
    return preset


def _data(preset: dict, policy: str, tasks=None, mix=None, name=None) -> DataSpec:
    tasks = tuple(tasks or (preset["task"],))
    modality = BACKBONES[policy]["modality"]
    suffix = "".join(
        f"_{m}"
        for m, on in (("rgb", modality.get("cameras")), ("pcd", modality.get("point_cloud")))
        if on
    )
    if mix is not None:
        return DataSpec(name=f"{name}{suffix}", tasks=tasks, episodes_per_source=mix, **modality)
    return DataSpec(
        name=f"{'+'.join(tasks)}_e{preset['expert_episodes']}{suffix}",
        tasks=tasks,
        expert_episodes=preset["expert_episodes"],
        **modality,
    )


def _job(
    preset_name: str,
    preset: dict,
    backbone: str,
    method: str,
    data: DataSpec,
    seed: int,
    labels: dict,
) -> Job:
    """The run of `method` on BACKBONES[backbone] at the preset's budget (the run folder named
    by backbone, so that wbvima_state's runs are not wbvima's)."""
    settings = {
        **COMMON,
        **BACKBONES[backbone]["settings"],
        **preset.get("backbone_settings", {}).get(backbone, {}),
        "critic_steps": preset["critic_steps"],
        "policy_steps": preset["policy_steps"],
        "log_freq": preset["log_freq"],
        **METHODS[method][1],
    }
    if trains_critics(settings["method"]):  # the IL baselines train no critic
        settings.update(BACKBONES[backbone].get("critic_settings", {}))
    return Job(
        key=f"{preset_name}_{data.name}_{backbone}_{method}_s{seed}",
        policy=BACKBONES[backbone].get("policy", backbone),
        data=data,
        settings=settings,
        eval_tasks=(preset["task"],),
        eval_episodes=preset["eval_episodes"],
        seed=seed,
        eval_max_steps=preset["eval_max_steps"],
        eval_batch_size=preset.get("eval_batch_size", 1),
        labels={"method": method, "label": METHODS[method][0], **labels},
    )


def table1_jobs(preset_name: str, policies=("dp", "wbvima", "pi0"), methods=None,
                task: str | None = None) -> list[Job]:
    """IL (expert), HVD, IL (all) per backbone; for dp also HVD with std-normalised advantages
    (the `advantage_normalization` switch; benchmarks/credit.py shows why it matters)."""
    preset = preset_for(preset_name, task)
    jobs = []
    for p in policies:
        chosen = methods or (("il_expert", "hvd", "il_all", "hvd_std") if p == "dp"
                             else ("il_expert", "hvd", "il_all"))
        jobs += [_job(preset_name, preset, p, m, _data(preset, p), s,
                      {"table": "table1", "priority": 0 if p == "dp" else 1})
                 for s in preset["seeds"] for m in chosen]
    return jobs


def table2_jobs(preset_name: str, policies=("dp",), task: str | None = None) -> list[Job]:
    jobs = table1_jobs(preset_name, policies, ("hvd", "hvd_flat"), task)
    for j in jobs:
        j.labels["priority"] = 0
    return jobs


def table14_jobs(
    preset_name: str, fractions=(0.2, 0.5, 0.8), methods=("il_expert", "hvd", "hvd_std"),
    policy: str = "dp",
    task: str | None = None,
) -> list[Job]:
    preset = preset_for(preset_name, task)
    jobs = []
    for f in fractions:
        mix = expert_fraction_mix(preset["table14_total"], f)
        data = _data(
            preset,
            policy,
            mix=mix,
            name=f"{preset['task']}_n{preset['table14_total']}_x{round(100 * f)}",
        )
        jobs += [
            _job(
                preset_name,
                preset,
                policy,
                m,
                data,
                s,
                {"table": "table14", "priority": 4 if m == "hvd_std" else 2,
                 "expert_fraction": f, "mix": dict(mix)},
            )
            for s in preset["seeds"]
            for m in methods
        ]
    return jobs


def ablation_jobs(preset_name: str, policy: str = "dp", task: str | None = None) -> list[Job]:
    preset = preset_for(preset_name, task)
    single = _data(preset, policy)
    multi = _data(preset, policy, tasks=(preset["task"], preset["second_task"]))
    rows = [  # (method, dataset, row label, priority)
        ("hvd", single, "single-task (default order, product Q)", 0),
        ("hvd", multi, "multi-task (Table 3)", 3),
        ("hvd_arms_first", single, "order arms > torso > base (Table 15)", 3),
        ("hvd_residual", single, "residual decomposition (Table 16)", 3),
        ("hvd_std", single, "std-normalised advantages (switch)", 0),
    ]
    return [_job(preset_name, preset, policy, method, data, s,
                 {"table": "ablations", "priority": priority, "row": row})
            for s in preset["seeds"] for method, data, row, priority in rows]


# ---- reports ---------------------------------------------------------------------------------
def _rows(jobs: list[Job], results: dict) -> list[dict]:
    return [
        {"key": j.key, "policy": j.policy, **j.labels, "result": results.get(j.key)} for j in jobs
    ]


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _cost(res: dict | None) -> str:
    if not res or "train_wall_s" not in res:
        return "-"
    return f"{res['train_wall_s']:.0f} + {res['eval_wall_s']:.0f}"


def _weights_brief(res: dict | None) -> str:
    w = (res or {}).get("weights")
    if not w:
        return ""
    parts = []
    for name, lv in w["levels"].items():
        by = lv.get("weight_mean_by_source") or {}
        parts.append(
            f"{name} "
            + "/".join(f"{by[s]:.2f}" for s in ("expert", "imperfect", "rollout") if s in by)
        )
    return "; ".join(parts)


def report(
    name: str, preset_name: str, jobs: list[Job], results: dict, extra: dict | None = None,
    task: str | None = None,
) -> str:
    """Write benchmarks/results/<name>_<preset>[_<task>].{json,png,md} (the task named where it
    is not the preset's first); returns the markdown table."""
    preset = preset_for(preset_name, task)
    task = preset["task"]
    rows = _rows(jobs, results)
    header = [
        "row",
        "policy",
        "success (± SE)",
        "stage score (± SE)",
        "stage means",
        "train + eval s",
        "weights expert/imperfect/rollout per level",
    ]
    md_rows = []
    for r in rows:
        res = r["result"]
        label = r.get("row") or r["label"]
        if "expert_fraction" in r:
            label = f"{round(100 * r['expert_fraction'])} % expert: {r['label']}"
        t = ((res or {}).get("tasks") or {}).get(task) or {}
        md_rows.append(
            [
                label,
                r["policy"],
                cell(res, task, "success_rate"),
                cell(res, task),
                " ".join(f"{x:.2f}" for x in t.get("stage_means", [])),
                _cost(res),
                _weights_brief(res),
            ]
        )
    md = (
        f"{name} ({preset_name} preset, task {task}, {preset['eval_episodes']} perturbed rollouts "
        f"per run, seeds {list(preset['seeds'])}; ± is the standard error over rollouts)\n\n"
        + _md_table(header, md_rows)
    )
    suffix = "" if task == PRESETS[preset_name]["tasks"][0] else f"_{task}"
    out = RESULTS / f"{name}_{preset_name}{suffix}.json"
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_results(
        out,
        {
            "benchmark": name,
            "preset": preset_name,
            "config": preset,
            "command": command_line(),
            "rows": rows,
            **(extra or {}),
        },
    )
    out.with_suffix(".md").write_text(md + "\n")
    groups: dict[str, dict] = {}
    for r in rows:
        group = (
            f"{round(100 * r['expert_fraction'])} % expert"
            if "expert_fraction" in r
            else r["policy"]
            if name != "ablations"
            else "dp"
        )
        groups.setdefault(group, {})[r.get("row") or r["label"]] = r["result"]
    try:
        bar_plot(
            groups, task, f"WB-Sim {name} analogue ({preset_name} preset)", out.with_suffix(".png")
        )
    except Exception as err:  # noqa: BLE001 - the JSON and table matter more than the plot
        print(f"plot failed: {err!r}")
    return md


TABLES = {
    "table1": table1_jobs,
    "table2": table2_jobs,
    "table14": table14_jobs,
    "ablations": ablation_jobs,
}


def main(names: list[str], description: str) -> int:
    p = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one thread each)")
    p.add_argument(
        "--budget-min",
        type=float,
        help="skip the runs that would end after this many minutes (default: the preset's)",
    )
    p.add_argument("--work", default="runs/bench", help="datasets and run folders")
    p.add_argument("--only", help="comma-separated subset of " + ", ".join(names))
    p.add_argument("--tasks", help="comma-separated WB-Sim tasks (default: the preset's; "
                   "cpu: CupUpright, paper: all five)")
    args = p.parse_args()
    preset = PRESETS[args.preset]
    chosen = [n for n in names if not args.only or n in args.only.split(",")]
    tasks = args.tasks.split(",") if args.tasks else list(preset["tasks"])
    unknown = [t for t in tasks if t not in ALL_TASKS]
    if unknown:
        p.error(f"unknown tasks {unknown}; choose from {', '.join(ALL_TASKS)}")
    work = (Path(args.work) / args.preset).resolve()
    per_table = {(n, t): TABLES[n](args.preset, task=t) for n in chosen for t in tasks}
    # priority: Tables 1-2 on dp, the other backbones, Table 14, the ablations (task by task)
    order = sorted((j for jobs in per_table.values() for j in jobs),
                   key=lambda j: j.labels.get("priority", 3))
    budget = args.budget_min if args.budget_min is not None else preset["budget_min"]

    def on_result(results):
        for (n, t), jobs in per_table.items():
            report(n, args.preset, jobs, results, task=t)

    results = run_jobs(
        order, work, parallel=args.jobs, deadline=parse_deadline(budget), on_result=on_result
    )
    for (n, t), jobs in per_table.items():
        print(report(n, args.preset, jobs, results, task=t), "\n", flush=True)
    return 0
