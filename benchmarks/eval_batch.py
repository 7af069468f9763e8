"""What batched rollouts save: one trained checkpoint rolled out at several batch sizes.

    python benchmarks/eval_batch.py --checkpoint RUN [--batch-sizes 1,10,30] [--episodes 30]
        [--out benchmarks/results/eval_batch_cpu.json]

Runs `hvd-wrap eval` (the evidence harness's rollouts: perturbations pose, object, distractor,
one worker, one thread, evaluation seed 10000) once per batch size, one process at a time in the
order given, and records each call's wall seconds, success and stage score. `--batch-size B`
steps B environments in lockstep and samples every live episode's chunk in one backbone call
(hvd_adapters/sim/evaluate.py); the episodes and seeds are the same at every batch size, the
sampling noise is drawn per batch, so the success of one checkpoint differs between batch sizes
by sampling noise alone (tests/sim/test_batched_eval.py: with a noiseless sampler every action is
the same). Timings are noisy on a shared machine: read the ratios to batch size 1 of one call.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

from common import BIN, write_results
from tables import RESULTS

from hvd_adapters.sim.evaluate import wilson_interval
from hvd_adapters.sim.evidence_cell import eval_arguments


def rollout(checkpoint: Path, task: str, episodes: int, batch_size: int, seed: int,
            out: Path) -> dict:
    """One `hvd-wrap eval` call: its wall seconds and its task's figures."""
    cmd = [str(BIN / "hvd-wrap")] + eval_arguments(checkpoint, task, episodes, seed, out,
                                                   batch_size)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    started = time.monotonic()
    subprocess.run(cmd, check=True, env=env, capture_output=True, text=True)
    wall = time.monotonic() - started
    report = json.loads(out.read_text())["tasks"][task]
    successes = sum(e["success"] for e in report["episodes"])
    return {"batch_size": batch_size, "wall_s": round(wall, 1),
            "success_rate": report["success_rate"], "successes": successes,
            "rollouts": len(report["episodes"]),
            "success_ci95": list(wilson_interval(successes, len(report["episodes"]))),
            "stage_score": report["stage_score"]}


def markdown(data: dict) -> str:
    base = next((r for r in data["runs"] if r["batch_size"] == 1), None)
    lines = ["| batch size | wall s | batch 1 / this | success [Wilson 95 %] | stage score |",
             "|---:|---:|---:|---|---:|"]
    for r in data["runs"]:
        ratio = f"{base['wall_s'] / r['wall_s']:.1f}" if base else "-"
        lo, hi = r["success_ci95"]
        lines.append(f"| {r['batch_size']} | {r['wall_s']:.0f} | {ratio} | "
                     f"{r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | {r['stage_score']:.2f} |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="a trained run folder")
    p.add_argument("--task", default="CupUpright")
    p.add_argument("--batch-sizes", default="1,10,30")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=10_000, help="the evaluation seed")
    p.add_argument("--out", type=Path, default=RESULTS / "eval_batch_cpu.json")
    args = p.parse_args()
    sizes = [int(b) for b in args.batch_sizes.split(",")]
    if not sizes or min(sizes) < 1:
        p.error(f"--batch-sizes must be integers >= 1, got {args.batch_sizes!r}")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for b in sizes:
            runs.append(rollout(args.checkpoint, args.task, args.episodes, b, args.seed,
                                Path(tmp) / f"b{b}.json"))
            print(f"batch {b}: {runs[-1]['wall_s']:.0f} s, success "
                  f"{runs[-1]['success_rate']:.2f}", flush=True)
    data = {"benchmark": "eval_batch", "checkpoint": args.checkpoint.name, "task": args.task,
            "episodes": args.episodes, "eval_seed": args.seed, "runs": runs}
    write_results(args.out, data)
    args.out.with_suffix(".md").write_text(markdown(data) + "\n")
    print(markdown(data))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
