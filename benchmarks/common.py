"""What the table benchmarks share: datasets, training + rollout jobs, a pool, statistics, plots.

A table script (table1.py, table14.py, ablations.py) lists `Job`s; `run_jobs` trains and rolls
each out in its own process (`hvd-wrap train`, then `hvd-wrap eval`), `--jobs` at a time with one
thread each (so two runs share this machine's two cores), generating each WB-Sim dataset once
before the jobs that need it.
A job whose run folder holds a finished result for the same settings is not run again, so
`suite.py` shares runs between tables (Table 1's HVD run is Table 15's default order).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hvd_adapters.config import HVDConfig

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / ".venv" / "bin"
PERTURBED = "pose,object,distractor"


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", flush=True)


@dataclass(frozen=True)
class DataSpec:
    """A generated WB-Sim dataset: `hvd_adapters.sim.dataset.make_dataset` arguments."""

    name: str
    tasks: tuple[str, ...]
    expert_episodes: int = 40  # per task; imperfect and rollout data follow WB-50's composition
    episodes_per_source: tuple[tuple[int, int], ...] | None = None  # fixed counts instead
    cameras: bool = False
    point_cloud: bool = False
    seed: int = 0

    def root(self, work: Path) -> Path:
        return work / "data" / self.name

    def command(self, work: Path) -> list[str]:
        cmd = [str(BIN / "hvd-wrap"), "make-dataset", "wb50-sim", "--out", str(self.root(work)),
               "--size", str(self.expert_episodes), "--tasks", ",".join(self.tasks),
               "--seed", str(self.seed)]
        cmd += ["--cameras"] if self.cameras else []
        cmd += ["--point-cloud"] if self.point_cloud else []
        if self.episodes_per_source:
            cmd += ["--episodes-per-source",
                    ",".join(f"{src}={n}" for src, n in self.episodes_per_source)]
        return cmd


def expert_fraction_mix(total: int, fraction: float) -> tuple[tuple[int, int], ...]:
    """`total` episodes, `fraction` of them expert, the rest imperfect : rollout as in WB-50."""
    from hvd_adapters.sim.dataset import COMPOSITION  # WB-50's share of frames per source

    n_expert = round(total * fraction)
    rest = total - n_expert
    n_imperfect = round(rest * COMPOSITION[1] / (COMPOSITION[1] + COMPOSITION[2]))
    return ((0, n_expert), (1, n_imperfect), (2, rest - n_imperfect))


def _digest(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def defaults_digest() -> str:
    """The package's config defaults, digested: recorded with each finished run."""
    return _digest(asdict(HVDConfig()))


@dataclass
class Job:
    """Train one policy with one method on one dataset, then roll it out on `eval_tasks`."""

    key: str  # the run folder's name
    policy: str
    data: DataSpec
    settings: dict  # `--set` overrides (dotted keys allowed), applied after the base settings
    eval_tasks: tuple[str, ...]
    eval_episodes: int
    seed: int = 0
    eval_max_steps: int | None = None
    labels: dict = field(default_factory=dict)  # what tables read: method, fraction, ...

    def fingerprint(self) -> str:
        """The job's settings and the package's defaults under them: a run made before a
        default changed (policy_sampling became weighted) is not reused as the new default."""
        d = asdict(self)
        d.pop("labels")
        d["defaults"] = asdict(HVDConfig())
        return _digest(d)

    def trains_as(self, record: dict) -> bool:
        """Whether a finished run's record (job_result's, e.g. from a committed results JSON)
        trained what this job would: same backbone, settings (one left at its default equals
        one set to it), data, seed and evaluation, whatever its row or folder was named, under
        the same package defaults (the record's digest of them: records from before session 10
        lack it and never match, since a default they ran under may have changed since)."""
        def plain(x):
            return json.loads(json.dumps(x, sort_keys=True, default=str))

        defaults = asdict(HVDConfig())

        def effective(settings: dict) -> dict:  # a setting at its default is the same run
            return {k: v for k, v in settings.items() if k not in defaults or defaults[k] != v}

        mine = {"policy": self.policy, "settings": effective(self.settings),
                "data": asdict(self.data), "seed": self.seed, "eval_tasks": list(self.eval_tasks),
                "eval_episodes": self.eval_episodes, "eval_max_steps": self.eval_max_steps}
        theirs = {k: record.get(k) for k in mine}
        theirs["settings"] = effective(theirs["settings"] or {})
        return record.get("defaults") == _digest(defaults) and plain(mine) == plain(theirs)

    def script(self, work: Path) -> str:
        run = work / "runs" / self.key
        train = [
            str(BIN / "hvd-wrap"),
            "train",
            "--policy",
            self.policy,
            "--dataset",
            str(self.data.root(work)),
            "--out",
            str(run),
        ]
        for k, v in {**self.settings, "seed": self.seed, "progress": False}.items():
            train += ["--set", f"{k}={json.dumps(v)}"]
        evaluate = [
            str(BIN / "hvd-wrap"),
            "eval",
            "--policy-checkpoint",
            str(run),
            "--tasks",
            ",".join(self.eval_tasks),
            "--episodes",
            str(self.eval_episodes),
            "--perturbations",
            PERTURBED,
            "--workers",
            "1",
            "--seed",
            str(10_000 + self.seed),
            "--out",
            str(run.parent / f"{self.key}.eval.json.tmp"),
        ]
        if self.eval_max_steps:  # the quick preset's short rollouts
            evaluate += ["--max-steps", str(self.eval_max_steps)]
        q = " ".join
        esc = [_shell(c) for c in (train, evaluate)]
        out = run.parent / self.key
        return (
            f"set -e; rm -rf {_shell([str(run)])[0]}; t0=$(date +%s.%N); {q(esc[0])} "
            f"> {out}.train.log 2>&1; t1=$(date +%s.%N); {q(esc[1])} > {out}.eval.log 2>&1; "
            f't2=$(date +%s.%N); echo "$t0 $t1 $t2" > {out}.times; '
            f"mv {out}.eval.json.tmp {out}.eval.json"
        )


def _shell(cmd: list[str]) -> list[str]:
    import shlex

    return [shlex.quote(c) for c in cmd]


def job_result(job: Job, work: Path) -> dict | None:
    """The finished result of `job` in `work`, or None (not run, failed, other settings)."""
    runs = work / "runs"
    meta, ev = runs / f"{job.key}.job.json", runs / f"{job.key}.eval.json"
    if not (meta.is_file() and ev.is_file()):
        return None
    if json.loads(meta.read_text()).get("fingerprint") != job.fingerprint():
        return None
    report = json.loads(ev.read_text())
    times = [float(x) for x in (runs / f"{job.key}.times").read_text().split()]
    summary_path = runs / job.key / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    out = {
        "key": job.key,
        "policy": job.policy,
        "labels": job.labels,
        "settings": job.settings,
        "data": asdict(job.data),
        "seed": job.seed,
        "eval_tasks": list(job.eval_tasks),
        "eval_episodes": job.eval_episodes,
        "eval_max_steps": job.eval_max_steps,
        "defaults": defaults_digest(),  # the fingerprint matched: these were the run's defaults
        "train_wall_s": round(times[1] - times[0], 1),
        "eval_wall_s": round(times[2] - times[1], 1),
        "peak_rss_mb": summary.get("peak_rss_mb"),
        "weights": _weights(summary),
        "tasks": {},
    }
    for task, r in report["tasks"].items():
        scores = [e["score"] for e in r["episodes"]]
        n = len(scores)
        out["tasks"][task] = {
            "episodes": n,
            "success_rate": r["success_rate"],
            "stage_score": r["stage_score"],
            "stage_score_se": float(np.std(scores, ddof=1) / math.sqrt(n)) if n > 1 else None,
            "success_se": math.sqrt(r["success_rate"] * (1 - r["success_rate"]) / n) if n else None,
            "stage_means": r["stage_means"],
            "stage_names": r.get("stage_names"),
            "failures": _count(e.get("failure") for e in r["episodes"]),
        }
    return out


def _count(items) -> dict:
    out: dict = {}
    for x in items:
        out[str(x)] = out.get(str(x), 0) + 1
    return out


def _weights(summary: dict) -> dict | None:
    w = summary.get("weights")
    if not w:
        return None
    return {
        "fraction_clipped": w.get("fraction_clipped"),
        "levels": {
            name: {
                k: lv.get(k)
                for k in (
                    "adv_mean",
                    "adv_std",
                    "weight_mean",
                    "weight_std",
                    "weight_mean_by_source",
                )
            }
            for name, lv in w.get("levels", {}).items()
        },
    }


def run_jobs(
    jobs: list[Job], work: Path, parallel: int = 2, deadline: float | None = None, on_result=None
) -> dict[str, dict]:
    """Run `jobs` (in list order, as their datasets become ready); returns {key: result}.

    A job that its estimated duration (the mean of the finished jobs of the same policy) says
    would end after `deadline` (a time.time()) is skipped and reported as such, not started.
    """
    (work / "runs").mkdir(parents=True, exist_ok=True)
    (work / "data").mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    seen: set[str] = set()
    pending: list[Job] = []
    for job in jobs:  # one run per key (the tables share some)
        if job.key in seen:
            continue
        seen.add(job.key)
        done = job_result(job, work)
        if done is not None:
            done["reused"] = True
            results[job.key] = done
            log(f"{job.key}: finished earlier with these settings, reused")
            if on_result:
                on_result(results)
        else:
            pending.append(job)
    datasets = {j.data.name: j.data for j in pending}
    ready = {n for n, d in datasets.items() if (d.root(work) / "meta" / "info.json").is_file()}
    generating: set[str] = set()
    running: list[tuple[subprocess.Popen, str, float, object]] = []  # (proc, what, start, job|data)
    durations: dict[str, list[float]] = {}
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }

    def estimate(job: Job) -> float:
        d = durations.get(job.policy) or [v for vs in durations.values() for v in vs]
        return float(np.mean(d)) if d else 0.0

    while pending or running:
        # start what can start
        while len(running) < parallel:
            # the first pending job (priority order) whose dataset is not being generated:
            # start it, or generate its dataset first, rather than start a later job
            first = next((j for j in pending if j.data.name not in generating), None)
            startable = [first] if first is not None and first.data.name in ready else []
            needed = [datasets[first.data.name]] if first is not None and not startable else []
            if startable:
                job = startable[0]
                pending.remove(job)
                done = job_result(job, work)  # another process may have finished it meanwhile
                if done is not None:
                    results[job.key] = {**done, "reused": True}
                    continue
                if deadline is not None and time.time() + estimate(job) > deadline:
                    results[job.key] = {
                        "key": job.key,
                        "policy": job.policy,
                        "labels": job.labels,
                        "skipped": "the time budget would run out",
                    }
                    log(
                        f"{job.key}: skipped (estimated {estimate(job):.0f} s"
                        " would pass the budget)"
                    )
                    continue
                (work / "runs" / f"{job.key}.eval.json").unlink(missing_ok=True)
                (work / "runs" / f"{job.key}.job.json").write_text(
                    json.dumps(
                        {"fingerprint": job.fingerprint(), "job": asdict(job)},
                        indent=1,
                        default=str,
                    )
                )
                proc = subprocess.Popen(["bash", "-c", job.script(work)], cwd=ROOT, env=env)
                running.append((proc, job.key, time.time(), job))
                log(f"{job.key}: started ({job.policy}, {job.labels})")
            elif needed:
                data = needed[0]
                generating.add(data.name)
                logf = open(work / "data" / f"{data.name}.log", "w")  # noqa: SIM115 - closed on exit
                proc = subprocess.Popen(
                    data.command(work), cwd=ROOT, env=env, stdout=logf, stderr=subprocess.STDOUT
                )
                running.append((proc, f"data {data.name}", time.time(), data))
                log(f"generating dataset {data.name}")
            else:
                break
        if not running:
            break
        time.sleep(2)
        for item in list(running):
            proc, what, start, obj = item
            if proc.poll() is None:
                continue
            running.remove(item)
            spent = time.time() - start
            if isinstance(obj, DataSpec):
                generating.discard(obj.name)
                if proc.returncode == 0:
                    ready.add(obj.name)
                    log(f"dataset {obj.name} ready in {spent:.0f} s")
                else:
                    log(f"dataset {obj.name} FAILED (see {work / 'data' / obj.name}.log)")
                    for j in [j for j in pending if j.data.name == obj.name]:
                        pending.remove(j)
                        results[j.key] = {
                            "key": j.key,
                            "policy": j.policy,
                            "labels": j.labels,
                            "error": f"dataset {obj.name} failed",
                        }
                continue
            res = job_result(obj, work) if proc.returncode == 0 else None
            if res is not None:  # what a finished run of this backbone takes, for the budget
                durations.setdefault(obj.policy, []).append(spent)
            if res is None:
                res = {
                    "key": obj.key,
                    "policy": obj.policy,
                    "labels": obj.labels,
                    "error": f"exit {proc.returncode}; "
                    f"see {work / 'runs' / obj.key}.train.log / .eval.log",
                }
                log(f"{obj.key}: FAILED ({res['error']})")
            else:
                brief = ", ".join(
                    f"{t}: success {r['success_rate']:.2f} score {r['stage_score']:.2f}"
                    for t, r in res["tasks"].items()
                )
                log(f"{obj.key}: done in {spent:.0f} s ({brief})")
            results[obj.key] = res
            if on_result:
                on_result(results)
    return results


def parse_deadline(budget_min: float | None) -> float | None:
    return None if not budget_min else time.time() + 60 * budget_min


def cell(res: dict | None, task: str, metric: str = "stage_score") -> str:
    """'0.42 ± 0.08' (mean ± standard error over the rollouts), or why there is none."""
    if res is None:
        return "-"
    if "skipped" in res:
        return "skipped"
    if "error" in res:
        return "failed"
    r = res["tasks"].get(task)
    if r is None:
        return "-"
    se = r.get("stage_score_se" if metric == "stage_score" else "success_se")
    return f"{r[metric]:.2f}" + (f" ± {se:.2f}" if se is not None else "")


def bar_plot(groups: dict[str, dict[str, dict | None]], task: str, title: str, png: Path) -> None:
    """groups {group label: {bar label: result}} -> success and stage score bars with SE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    bars = list(dict.fromkeys(b for g in groups.values() for b in g))
    width = 0.8 / max(1, len(bars))
    for ax, metric, se_key, name in (
        (axes[0], "success_rate", "success_se", "success rate"),
        (axes[1], "stage_score", "stage_score_se", "stage score"),
    ):
        for bi, bar in enumerate(bars):
            means, errs = [], []
            for g in groups.values():
                r = (g.get(bar) or {}).get("tasks", {}).get(task)
                means.append(r[metric] if r else np.nan)
                errs.append((r.get(se_key) or 0.0) if r else 0.0)
            x = np.arange(len(groups)) + (bi - (len(bars) - 1) / 2) * width
            ax.bar(x, means, width, yerr=errs, capsize=3, label=bar)
        ax.set_xticks(np.arange(len(groups)))
        ax.set_xticklabels(list(groups), fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{task}: {name}")
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def write_results(out: Path, payload: dict) -> None:
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=1, default=str))
    os.replace(tmp, out)


def command_line() -> str:
    return " ".join(["python", *[a if " " not in a else repr(a) for a in sys.argv]])


def write_run_report(out: str | Path, results: list[dict]) -> None:
    """The JSON of a per-run analysis (credit.py, critic_probe.py): the command and each run's."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_results(out, {"command": command_line(), "runs": results})
