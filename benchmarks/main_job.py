"""The main job as a new user meets it: `bash scripts/run.sh` on a fresh clone, timed.

    python benchmarks/main_job.py [--out benchmarks/results/main_job_cpu.json]

Clones this repository's HEAD (a clean working tree: what a user clones) into a temporary
folder, runs `bash scripts/run.sh` there (the environment's install, then `hvd-wrap demo`) with
its output streamed to the console and timed per line, and records the wall seconds (in all, of
the install, of the demo), the load average before and after, the table the demo printed,
verbatim, and its demo.json. README.md's main-job block and docs/EVIDENCE.md read the result
(`python benchmarks/report.py`). The clone installs its own .venv from a cold package cache
(a fresh machine's): it needs the package registries (PyPI), as the README's first command does.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import ROOT, git_commit, write_results
from tables import RESULTS

TABLE_START = "[demo] "  # the demo's table opens with "[demo] <task>, scarce data, ..."


def printed_table(lines: list[str]) -> str:
    """The table the demo printed last: from its '[demo] <task>, scarce data' line to the end."""
    starts = [i for i, line in enumerate(lines)
              if line.startswith(TABLE_START) and ", scarce data, " in line]
    if not starts:
        raise ValueError("the main job's output holds no demo table (it failed before the end)")
    return "\n".join(lines[starts[-1]:]).rstrip()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=RESULTS / "main_job_cpu.json")
    args = p.parse_args()
    commit = git_commit()
    if commit.endswith("+dirty") or commit == "unknown":
        p.error(f"commit {commit}: commit the working tree first (the job runs a clone of HEAD)")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="hvd-main-job-") as tmp:
        clone = Path(tmp) / "hvd-adapters"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        env = {k: v for k, v in os.environ.items()  # the full job, as a user's first run
               if k not in ("VIRTUAL_ENV", "PYTHONPATH", "HVD_DEMO_QUICK")}
        # a cold package cache, as on a fresh machine: this machine's caches would time less
        env.update(UV_CACHE_DIR=str(Path(tmp) / "uv-cache"), PIP_NO_CACHE_DIR="1")
        started = time.monotonic()
        demo_started = None
        lines = []
        proc = subprocess.Popen(["bash", "scripts/run.sh", str(clone / "runs" / "demo")],
                                cwd=clone, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        for line in proc.stdout:
            print(line, end="", flush=True)
            lines.append(line.rstrip("\n"))
            if demo_started is None and line.startswith("[demo] "):
                demo_started = time.monotonic()
        rc = proc.wait()
        wall = time.monotonic() - started
        if rc != 0:
            print(f"scripts/run.sh exited {rc}; nothing written", file=sys.stderr)
            return rc
        demo = json.loads((clone / "runs" / "demo" / "demo.json").read_text())
    install = (demo_started or started) - started
    data = {"benchmark": "main_job", "commit": commit,
            "command": "python benchmarks/main_job.py (bash scripts/run.sh on a fresh clone)",
            "wall_s": round(wall, 1), "install_s": round(install, 1),
            "demo_s": round(wall - install, 1),
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
            "cpus": os.cpu_count(), "table": printed_table(lines), "demo": demo}
    write_results(args.out, data)
    print(f"wall {wall:.0f} s (install {install:.0f} s); wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
