"""The README's main job (`hvd-wrap demo`, run by scripts/run.sh): the situation HVD is for,
at the budget of the evidence that measures it.

One cell of the evidence benchmark, exactly (hvd_adapters/sim/evidence_cell.py, the settings
benchmarks/evidence.py's evidence preset reads): one WB-Sim task in the scarce regime (few
expert demonstrations, many imperfect teleoperation runs and policy rollouts), Diffusion Policy
trained two ways on it, side by side: by imitation on the expert part, and with HVD (as
`method: hvd` defaults it) on all of it. Each is rolled out on the same 100 perturbed scenes;
the table gives each one's stage score and success with 95 % bootstrap intervals and HVD's
paired difference from imitation (scene by scene), with hvd_adapters/sim/evaluate.py's
statistics, the evidence table's.

Smaller step or scene counts (`--critic-steps`, `--policy-steps`, `--eval-episodes`; scripts/
run.sh with HVD_DEMO_QUICK=1) make a smoke run of the path, labelled as too short to tell the
methods apart.

The runs are ordinary `hvd-wrap train` / `hvd-wrap eval` processes (their folders are normal
runs: `hvd-wrap explain`, `export`, LeRobot's `from_pretrained` all work on them), `workers` at a
time with one thread each, the longest first.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from hvd_adapters.checkpoint import EVAL_REPORT_JSON
from hvd_adapters.sim.evaluate import paired_differences, row_statistics
from hvd_adapters.sim.evidence_cell import (
    BUDGET,
    DATA_SEED,
    EVAL_BATCH_SIZE,
    EVAL_EPISODES,
    PERTURBATIONS,
    eval_arguments,
    eval_seed,
    train_settings,
)

# the rows, the longest run first (HVD trains critics too): name -> label (tables.METHODS')
METHODS = {"hvd": "HVD (all data)", "il_expert": "IL (expert part)"}
BASELINE = "il_expert"  # HVD's paired difference is from this row


def too_short(critic_steps: int, policy_steps: int, eval_episodes: int) -> bool:
    """Whether a demo of these counts is below the evidence cell's (evidence_cell BUDGET,
    EVAL_EPISODES): a smoke run of the path, whose figures cannot tell the methods apart."""
    return (critic_steps < BUDGET["critic_steps"] or policy_steps < BUDGET["policy_steps"]
            or eval_episodes < EVAL_EPISODES)


def run_demo(out: Path, task: str, episodes_per_source: dict[int, int], critic_steps: int,
             policy_steps: int, eval_episodes: int, workers: int, seed: int,
             log=print) -> dict:
    """Generate the data, train and roll out both methods, print and return the table's rows
    and HVD's paired differences; `seed` is the training seed (the data's is the evidence
    benchmark's, DATA_SEED)."""
    from hvd_adapters.sim.dataset import make_dataset

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty; choose another --out")
    smoke = too_short(critic_steps, policy_steps, eval_episodes)
    if smoke:
        log(smoke_label(critic_steps, policy_steps, eval_episodes))
    n = [episodes_per_source.get(source, 0) for source in range(3)]
    log(f"[demo] generating wb50-sim {task}: {n[0]} expert, {n[1]} imperfect-teleop, {n[2]} "
        "rollout episodes ...")
    t0 = time.monotonic()
    data = make_dataset(out / "data" / "wb50-sim", size=episodes_per_source.get(0, 0),
                        tasks=[task], seed=DATA_SEED, log=lambda *_: None,
                        episodes_per_source=episodes_per_source)
    log(f"[demo] dataset ready in {time.monotonic() - t0:.0f} s; training {len(METHODS)} runs, "
        f"{workers} at a time ({critic_steps} critic + {policy_steps} policy steps, "
        f"{eval_episodes} perturbed scenes each, the same for both)")
    steps = {"critic_steps": critic_steps, "policy_steps": policy_steps}

    def one(method: str) -> dict:
        return _train_and_evaluate(out / method, data, method,
                                   {**train_settings(method, seed), **steps}, task,
                                   eval_episodes, seed, log)

    with ThreadPoolExecutor(max_workers=max(workers, 1)) as pool:
        futures = {method: pool.submit(one, method) for method in METHODS}
        try:
            reports = {method: f.result() for method, f in futures.items()}
        except RuntimeError:
            pool.shutdown(cancel_futures=True)  # runs not started yet: do not start them
            raise
    episodes = {method: {seed: reports[method]["tasks"][task]["episodes"]} for method in METHODS}
    rows = {}
    for method, label in METHODS.items():
        eps = episodes[method][seed]
        rows[method] = {"label": label, **row_statistics([episodes[method]]),
                        "successes": sum(bool(e["success"]) for e in eps),
                        "rollouts": len(eps), "train_s": reports[method]["train_s"],
                        "settings": {**train_settings(method, seed), **steps}}
    differences = hvd_differences(episodes)
    (out / "demo.json").write_text(json.dumps(
        {"task": task, "episodes_per_source": episodes_per_source, "seed": seed,
         "data_seed": DATA_SEED, "eval_episodes": eval_episodes, "eval_seed": eval_seed(seed),
         "perturbations": PERTURBATIONS, "too_short": smoke, "rows": rows,
         "differences": differences}, indent=2))
    log(format_table(task, rows, differences, smoke))
    return rows


def hvd_differences(episodes: dict[str, dict[int, list[dict]]]) -> dict:
    """{other row: HVD minus it, paired scene by scene (hvd_adapters/sim/evaluate.py
    paired_differences: success and stage score with 95 % bootstrap intervals)} from
    {row: {training seed: its episodes}}."""
    return {row: paired_differences([(episodes["hvd"], by_seed)])
            for row, by_seed in episodes.items() if row != "hvd"}


def commands(run: Path, data: Path, settings: dict, task: str, eval_episodes: int,
             seed: int) -> tuple[list[str], list[str]]:
    """The `hvd-wrap train` and `hvd-wrap eval` arguments of one run (after `hvd-wrap`): those of
    benchmarks/common.py Job.script for the evidence cell."""
    train = ["train", "--policy", "dp", "--dataset", str(data), "--out", str(run)]
    for key, value in settings.items():
        train += ["--set", f"{key}={json.dumps(value)}"]
    evaluate = eval_arguments(run, task, eval_episodes, eval_seed(seed), run / EVAL_REPORT_JSON,
                              EVAL_BATCH_SIZE)
    return train, evaluate


def _train_and_evaluate(run: Path, data: Path, method: str, settings: dict, task: str,
                        eval_episodes: int, seed: int, log) -> dict:
    """`hvd-wrap train` then `hvd-wrap eval` in child processes with one thread each; their
    output goes to the run's train.log / eval.log, and a failure names that log."""
    cli = [sys.executable, "-m", "hvd_adapters.cli"]
    train, evaluate = (cli + c for c in commands(run, data, settings, task, eval_episodes, seed))
    report_path = run / EVAL_REPORT_JSON
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    run.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    log(f"[demo] {method}: training ...")
    _child(train, run.parent / f"{method}.train.log", env)
    train_s = time.monotonic() - t0
    log(f"[demo] {method}: trained in {train_s:.0f} s; rolling out ...")
    _child(evaluate, run.parent / f"{method}.eval.log", env)
    report = json.loads(report_path.read_text())
    r = report["tasks"][task]
    log(f"[demo] {method}: done, stage score {r['stage_score']:.2f}, success "
        f"{r['success_rate']:.2f}")
    return {**report, "train_s": train_s}


def _child(cmd: list[str], log_path: Path, env: dict) -> None:
    with open(log_path, "w") as f:
        code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    if code != 0:
        tail = log_path.read_text().strip().splitlines()[-5:]
        raise RuntimeError(f"{' '.join(cmd[2:5])} ... exited {code}; see {log_path}:\n"
                           + "\n".join(tail))


def smoke_label(critic_steps: int, policy_steps: int, eval_episodes: int) -> str:
    return (f"[demo] SMOKE RUN, too short to tell the methods apart: {critic_steps:,} critic + "
            f"{policy_steps:,} policy steps and {eval_episodes} scenes, where the evidence cell "
            f"trains {BUDGET['critic_steps']:,} + {BUDGET['policy_steps']:,} and rolls out "
            f"{EVAL_EPISODES}; these figures say only that the path runs")


def _interval(value: float, interval, sign: str = "") -> str:
    return f"{value:{sign}.2f} [{interval[0]:{sign}.2f}, {interval[1]:{sign}.2f}]"


def format_table(task: str, rows: dict, differences: dict, smoke: bool = False) -> str:
    """The demo's table: each row's stage score and success with their 95 % intervals, then
    HVD's paired differences (a smoke run's last line says it is one)."""
    first = next(iter(rows.values()))
    n, seeds = first["rollouts"], first["seeds"][0]
    names = [row["label"] for row in rows.values()]
    names += [f"HVD - {rows[m]['label']}, paired" for m in differences]
    w = max(len(name) for name in names) + 2  # the label column
    lines = [f"[demo] {task}, scarce data, {n} perturbed scenes, the same for each row "
             f"(training seed {', '.join(map(str, seeds))}):",
             f"{'':{w}}{'stage score [95 % CI]':>24}{'success [95 % CI]':>24}"]
    for row in rows.values():
        lines.append(f"{row['label']:{w}}"
                     f"{_interval(row['stage_score'], row['stage_score_ci95']):>24}"
                     f"{_interval(row['success_rate'], row['success_rate_ci95']):>24}")
    for method, d in differences.items():
        stage, success = (_interval(d[f"{m}_difference"], d[f"{m}_difference_ci95"], "+")
                          for m in ("stage_score", "success"))
        name = f"HVD - {rows[method]['label']}, paired"
        lines.append(f"{name:{w}}{stage:>24}{success:>24}")
    lines.append("Intervals: 95 % bootstrap over the scenes (one training seed: the spread "
                 "between training seeds is not in them; the evidence table's rows hold it).")
    if smoke:
        settings = first["settings"]
        lines.append(smoke_label(settings["critic_steps"], settings["policy_steps"], n))
    return "\n".join(lines)
