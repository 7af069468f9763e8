"""The README's main job (`hvd-wrap demo`, run by scripts/run.sh): the situation HVD is for, at a
size this CPU finishes in minutes.

One cell of the evidence benchmark, exactly (hvd_adapters/sim/evidence_cell.py, the settings
benchmarks/evidence.py's evidence_demo_3k preset reads): one WB-Sim task in the scarce regime
(few expert demonstrations, many imperfect teleoperation runs and policy rollouts), Diffusion
Policy trained three ways on it: by imitation on the expert part, by %BC (imitation on the best
episodes by return) and with HVD on all of it. Each is rolled out under the paper's
perturbations; the table gives success with a 95 % Wilson interval and HVD's difference from
each of the others with the evidence table's 95 % bootstrap interval, so a user sees how far
apart the methods are and how sure the figures are, whichever way they fall.

The runs are ordinary `hvd-wrap train` / `hvd-wrap eval` processes (their folders are normal
runs: `hvd-wrap explain`, `export`, LeRobot's `from_pretrained` all work on them), `workers` at a
time with one thread each, the longest first, so two cores finish three runs in the time of two.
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
from hvd_adapters.sim.evaluate import difference_draws, quantile_interval
from hvd_adapters.sim.evidence_cell import (
    DATA_SEED,
    EVAL_BATCH_SIZE,
    PERTURBATIONS,
    eval_arguments,
    eval_seed,
    train_settings,
)

# the rows, the longest run first (HVD trains critics too): name -> label (tables.METHODS')
METHODS = {"hvd": "HVD (all data)", "il_expert": "IL (expert part)",
           "pct_bc": "%BC (top 25 % by return)"}


def run_demo(out: Path, task: str, episodes_per_source: dict[int, int], critic_steps: int,
             policy_steps: int, eval_episodes: int, workers: int, seed: int,
             log=print) -> dict:
    """Generate the data, train and roll out every method, print and return the table's rows
    and HVD's differences from the others; `seed` is the training seed (the data's is the
    evidence benchmark's, DATA_SEED)."""
    from hvd_adapters.sim.dataset import make_dataset

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty; choose another --out")
    n = [episodes_per_source.get(source, 0) for source in range(3)]
    log(f"[demo] generating wb50-sim {task}: {n[0]} expert, {n[1]} imperfect-teleop, {n[2]} "
        "rollout episodes ...")
    t0 = time.monotonic()
    data = make_dataset(out / "data" / "wb50-sim", size=episodes_per_source.get(0, 0),
                        tasks=[task], seed=DATA_SEED, log=lambda *_: None,
                        episodes_per_source=episodes_per_source)
    log(f"[demo] dataset ready in {time.monotonic() - t0:.0f} s; training {len(METHODS)} runs, "
        f"{workers} at a time ({critic_steps} critic + {policy_steps} policy steps, "
        f"{eval_episodes} perturbed rollouts each)")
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
    rows = {}
    for method, label in METHODS.items():
        r = reports[method]["tasks"][task]
        rows[method] = {"label": label, "success_rate": r["success_rate"],
                        "ci95": r["success_ci95"],  # the eval report's Wilson interval
                        "successes": sum(e["success"] for e in r["episodes"]),
                        "rollouts": len(r["episodes"]), "stage_score": r["stage_score"],
                        "train_s": reports[method]["train_s"],
                        "settings": {**train_settings(method, seed), **steps}}
    differences = hvd_differences(rows)
    (out / "demo.json").write_text(json.dumps(
        {"task": task, "episodes_per_source": episodes_per_source, "seed": seed,
         "data_seed": DATA_SEED, "eval_episodes": eval_episodes, "eval_seed": eval_seed(seed),
         "perturbations": PERTURBATIONS, "rows": rows, "differences": differences},
        indent=2))
    log(format_table(task, rows, differences))
    return rows


def hvd_differences(rows: dict) -> dict:
    """{other row: HVD's success rate minus its, with the 95 % bootstrap interval of
    benchmarks/evidence.py's difference table (one training seed: each row's rollouts drawn at
    its own rate, hvd_adapters/sim/evaluate.py difference_draws)}."""
    hvd = rows["hvd"]
    out = {}
    for method, row in rows.items():
        if method == "hvd":
            continue
        draws = difference_draws([([(hvd["successes"], hvd["rollouts"])],
                                   [(row["successes"], row["rollouts"])])])
        out[method] = {"difference": hvd["success_rate"] - row["success_rate"],
                       "ci95_bootstrap": list(quantile_interval(draws))}
    return out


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
    log(f"[demo] {method}: done, success {report['tasks'][task]['success_rate']:.2f}")
    return {**report, "train_s": train_s}


def _child(cmd: list[str], log_path: Path, env: dict) -> None:
    with open(log_path, "w") as f:
        code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    if code != 0:
        tail = log_path.read_text().strip().splitlines()[-5:]
        raise RuntimeError(f"{' '.join(cmd[2:5])} ... exited {code}; see {log_path}:\n"
                           + "\n".join(tail))


def format_table(task: str, rows: dict, differences: dict) -> str:
    n = next(iter(rows.values()))["rollouts"]
    names = [row["label"] for row in rows.values()]
    names += ["HVD - " + rows[method]["label"] for method in differences]
    w = max(len(name) for name in names) + 2  # the label column
    lines = [f"[demo] {task}, scarce data, {n} perturbed rollouts each:",
             f"{'':{w}}{'success':>10}  {'95 % CI (Wilson)':>19}{'stage score':>13}"]
    for row in rows.values():
        lo, hi = row["ci95"]
        lines.append(f"{row['label']:{w}}{row['success_rate']:>10.2f}  "
                     f"{f'[{lo:.2f}, {hi:.2f}]':>19}{row['stage_score']:>13.2f}")
    lines.append(f"{'':{w}}{'difference':>10}  {'95 % CI (bootstrap)':>19}")
    for method, d in differences.items():
        lo, hi = d["ci95_bootstrap"]
        lines.append(f"{'HVD - ' + rows[method]['label']:{w}}{d['difference']:>+10.2f}  "
                     f"{f'[{lo:+.2f}, {hi:+.2f}]':>19}")
    return "\n".join(lines)
