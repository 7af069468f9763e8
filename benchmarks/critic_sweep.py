"""Phase 1 alone, measured: train the critics on WB-Sim's evidence cells and read their credit
(benchmarks/credit.py) and held-out diagnostics, for choosing critic and weighting settings
without rolling out a policy.

    python benchmarks/critic_sweep.py [--tasks CupUpright,WipeBoard] [--regimes scarce,plentiful]
        [--seeds 0] [--set KEY=VALUE ...] [--name NAME] [--jobs 2] [--work runs/critics]
        [--out benchmarks/results/critic_sweep_<name>.json]

Each cell is the evidence harness's (benchmarks/evidence.py: the same regimes, datasets and
critic settings, `tables.COMMON` at the evidence preset's 2,000 critic steps), trained with
`hvd-wrap critics` (phase 1 only), `--jobs` at a time with one thread each. `--set` overrides a
setting of every cell (critic_steps, gamma, target_ema_rate, alpha, critic_holdout, ...). A run
folder that
holds finished critics of the same command is reused. The JSON records the commit, the command
and, per run, credit.py's analysis.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import credit
from common import BIN, DataSpec, log, write_results
from evidence import REGIMES
from tables import COMMON, PRESETS


def dataset(task: str, regime: str) -> DataSpec:
    mix = REGIMES[regime]
    return DataSpec(name=f"{task}_{regime}", tasks=(task,), episodes_per_source=mix)


def critics_command(data: Path, run: Path, settings: dict) -> list[str]:
    cmd = [str(BIN / "hvd-wrap"), "critics", "--policy", "dp", "--dataset", str(data),
           "--out", str(run)]
    for key, value in settings.items():
        cmd += ["--set", f"{key}={json.dumps(value)}"]
    return cmd


def finished(run: Path, cmd: list[str]) -> bool:
    marker = run.parent / f"{run.name}.command.json"
    return (run / "checkpoints" / "last").exists() and marker.exists() and \
        json.loads(marker.read_text()) == cmd


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="CupUpright,WipeBoard")
    p.add_argument("--regimes", default="scarce,plentiful")
    p.add_argument("--seeds", default="0")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="a setting of every cell (YAML value)")
    p.add_argument("--name", default="default")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--work", default="runs/critics")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    import yaml

    work = Path(args.work)
    overrides = {}
    for item in args.overrides:
        key, _, value = item.partition("=")
        overrides[key] = yaml.safe_load(value)
    settings = {**COMMON, "policy_options.preset": "cpu",
                "critic_steps": PRESETS["evidence"]["critic_steps"], "log_freq": 200,
                "progress": False, **overrides}
    cells = [(t, r, int(s)) for t in args.tasks.split(",") for r in args.regimes.split(",")
             for s in args.seeds.split(",")]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "HF_HUB_OFFLINE": "1"}
    for task, regime in dict.fromkeys((t, r) for t, r, _ in cells):
        spec = dataset(task, regime)
        if not spec.ready(work):
            log(f"generating {spec.name}")
            subprocess.run(spec.command(work), check=True, env=env, stdout=subprocess.DEVNULL)
    runs, pending = [], []
    for task, regime, seed in cells:
        run = work / "runs" / f"{args.name}_{task}_{regime}_s{seed}"
        cmd = critics_command(dataset(task, regime).root(work), run,
                              {**settings, "seed": seed})
        runs.append(run)
        if not finished(run, cmd):
            pending.append((run, cmd))
    active: list[tuple[Path, list[str], subprocess.Popen, float]] = []
    while pending or active:
        while pending and len(active) < args.jobs:
            run, cmd = pending.pop(0)
            subprocess.run(["rm", "-rf", str(run)], check=True)
            run.parent.mkdir(parents=True, exist_ok=True)
            logf = open(run.parent / f"{run.name}.log", "w")  # noqa: SIM115 - closed with the job
            log(f"critics {run.name}")
            active.append((run, cmd, subprocess.Popen(cmd, stdout=logf, stderr=logf, env=env),
                           time.time()))
        time.sleep(2)
        for job in list(active):
            run, cmd, proc, started = job
            if proc.poll() is None:
                continue
            active.remove(job)
            if proc.returncode != 0:
                raise SystemExit(f"{run.name} failed (exit {proc.returncode}); see "
                                 f"{run.parent / (run.name + '.log')}")
            (run.parent / f"{run.name}.command.json").write_text(json.dumps(cmd))
            log(f"{run.name} done in {time.time() - started:.0f} s")
    results = [credit.analyse(run) for run in runs]
    out = Path(args.out or f"benchmarks/results/critic_sweep_{args.name}.json")
    write_results(out, {"settings": settings, "runs": results})
    print(credit.table(results))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
