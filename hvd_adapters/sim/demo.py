"""The README's main job (`hvd-wrap demo`, run by scripts/run.sh): the situation HVD is for, at a
size this CPU finishes in minutes.

One WB-Sim task in the scarce regime (few expert demonstrations, many imperfect teleoperation
runs and policy rollouts), Diffusion Policy trained three ways on it: by imitation on the expert
part, by %BC (imitation on the best episodes by return) and with HVD on all of it. Each is
rolled out under the paper's perturbations and the table gives success with a 95 % Wilson
interval, so a user sees how far apart the methods are and how sure the figures are.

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

# benchmarks/evidence.py's scarce regime: episodes per source (0 expert, 1 imperfect teleop,
# 2 rollouts).
SCARCE = {0: 10, 1: 30, 2: 40}
METHODS = {  # name -> (label, the settings that make it that method)
    "hvd": ("HVD (all data)", {"method": "hvd"}),
    "il_expert": ("IL (expert part)", {"method": "il_expert"}),
    "pct_bc": ("%BC (top 25 % of episodes)", {"method": "pct_bc"}),
}
# The evidence benchmark's dp settings (benchmarks/tables.py BACKBONES["dp"], COMMON); steps are
# the demo's arguments.
SETTINGS = {"critic_preset": "cpu", "critic_chunk_size": 16, "critic_lr": 3e-4,
            "critic_batch_size": 64, "policy_batch_size": 32, "policy_lr": 1e-3,
            "policy_options.preset": "cpu"}
PERTURBATIONS = "pose,object,distractor"


def run_demo(out: Path, task: str, episodes_per_source: dict[int, int], critic_steps: int,
             policy_steps: int, eval_episodes: int, workers: int, seed: int,
             log=print) -> dict:
    """Generate the data, train and roll out every method, print and return the table's rows."""
    from hvd_adapters.sim.dataset import make_dataset

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty; choose another --out")
    n = [episodes_per_source.get(source, 0) for source in range(3)]
    log(f"[demo] generating wb50-sim {task}: {n[0]} expert, {n[1]} imperfect-teleop, {n[2]} "
        "rollout episodes ...")
    t0 = time.monotonic()
    data = make_dataset(out / "data" / "wb50-sim", size=episodes_per_source.get(0, 0),
                        tasks=[task], seed=seed, log=lambda *_: None,
                        episodes_per_source=episodes_per_source)
    log(f"[demo] dataset ready in {time.monotonic() - t0:.0f} s; training {len(METHODS)} runs, "
        f"{workers} at a time ({critic_steps} critic + {policy_steps} policy steps, "
        f"{eval_episodes} perturbed rollouts each)")
    settings = {**SETTINGS, "critic_steps": critic_steps, "policy_steps": policy_steps,
                "seed": seed, "progress": False, "log_freq": max(policy_steps // 10, 1)}

    def one(method: str) -> dict:
        return _train_and_evaluate(out / method, data, method, settings, task, eval_episodes,
                                   seed, log)

    with ThreadPoolExecutor(max_workers=max(workers, 1)) as pool:
        futures = {method: pool.submit(one, method) for method in METHODS}
        try:
            reports = {method: f.result() for method, f in futures.items()}
        except RuntimeError:
            pool.shutdown(cancel_futures=True)  # runs not started yet: do not start them
            raise
    rows = {}
    for method, (label, _) in METHODS.items():
        r = reports[method]["tasks"][task]
        rows[method] = {"label": label, "success_rate": r["success_rate"],
                        "ci95": r["success_ci95"],  # the eval report's Wilson interval
                        "successes": sum(e["success"] for e in r["episodes"]),
                        "rollouts": len(r["episodes"]), "stage_score": r["stage_score"],
                        "train_s": reports[method]["train_s"]}
    (out / "demo.json").write_text(json.dumps(
        {"task": task, "episodes_per_source": episodes_per_source, "settings": settings,
         "eval_episodes": eval_episodes, "perturbations": PERTURBATIONS, "rows": rows},
        indent=2))
    log(format_table(task, rows))
    return rows


def _train_and_evaluate(run: Path, data: Path, method: str, settings: dict, task: str,
                        eval_episodes: int, seed: int, log) -> dict:
    """`hvd-wrap train` then `hvd-wrap eval` in child processes with one thread each; their
    output goes to the run's train.log / eval.log, and a failure names that log."""
    cli = [sys.executable, "-m", "hvd_adapters.cli"]
    train = [*cli, "train", "--policy", "dp", "--dataset", str(data), "--out", str(run)]
    for key, value in {**settings, **METHODS[method][1]}.items():
        train += ["--set", f"{key}={json.dumps(value)}"]
    report_path = run / "eval_report.json"
    evaluate = [*cli, "eval", "--policy-checkpoint", str(run), "--tasks", task, "--episodes",
                str(eval_episodes), "--perturbations", PERTURBATIONS, "--workers", "1",
                "--seed", str(10_000 + seed), "--out", str(report_path)]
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


def format_table(task: str, rows: dict) -> str:
    n = next(iter(rows.values()))["rollouts"]
    lines = [f"[demo] {task}, scarce data, {n} perturbed rollouts each:",
             f"{'':28}{'success':>8}  {'95 % CI (Wilson)':>16}{'stage score':>13}"]
    for row in rows.values():
        lo, hi = row["ci95"]
        lines.append(f"{row['label']:28}{row['success_rate']:>8.2f}  "
                     f"{f'[{lo:.2f}, {hi:.2f}]':>16}{row['stage_score']:>13.2f}")
    return "\n".join(lines)
