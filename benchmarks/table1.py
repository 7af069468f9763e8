"""Table 1 / Table 2 analogue on the simulated WB-50 (issue 7, items 1-2), one backbone.

    python benchmarks/table1.py --preset cpu [--task CupUpright] [--seeds 0] \
        [--out benchmarks/results/table1_<task>.json] [--work runs/table1]

For one backbone (default dp) and each task given, on one generated single-task dataset
(`hvd_adapters.sim.dataset.make_dataset(root, size=N_EXPERT, tasks=[task])`), trains with the
same settings and budget:

    il_expert   IL on the expert subset                 (--set method=il_expert)
    il_all      IL on all data, unweighted              (--set method=il_all)
    hvd         HVD on all data, r1_21dof hierarchy     (--set method=hvd)
    hvd_flat    HVD without hierarchy (flat critic)     (--set method=hvd --set hierarchy=flat)

and rolls each out in WB-Sim with the paper's perturbations (pose, object, distractor) and,
if the preset asks for it, without them (nominal). Reports success rate, normalised stage score
and the per-stage means, the wall time of every training and evaluation, and each HVD run's
advantage-weight diagnostics (summary.json "weights": mean per level and by data source).
Writes the JSON to --out (rewritten after every run, so a killed run leaves what finished), a
bar plot PNG beside it, and prints a table.

Presets (budgets on this 2-core machine; see the JSON's "wall_s" for what they took):
    quick  smoke test: 2 expert episodes, 10 critic / 10 policy steps, 2 short rollouts (~3 min)
    cpu    40 expert episodes, 1000 critic / 2500 policy steps, 6 perturbed + 2 nominal
           rollouts per method: ~20 min for 1 task x 1 seed x 4 methods on an otherwise idle
           2-core machine (measured: dataset 70 s, training 240-300 s per method, 6 rollouts
           25-35 s); several times that when another job shares the cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HVD_WRAP = ROOT / ".venv" / "bin" / "hvd-wrap"

PERTURBED = ("pose", "object", "distractor")

PRESETS = {
    "quick": {"expert_episodes": 2, "critic_steps": 10, "policy_steps": 10,
              "eval_perturbed": 2, "eval_nominal": 2, "max_steps": 20, "log_every": 5},
    "cpu": {"expert_episodes": 40, "critic_steps": 1000, "policy_steps": 2500,
            "eval_perturbed": 6, "eval_nominal": 2, "max_steps": None, "log_every": 100},
}
# The demo's DP settings (hvd_adapters/cli.py run_demo), unchanged backbone.
COMMON = {"critic_preset": "cpu", "chunk_size": 16, "policy_lr": 0.001, "critic_lr": 0.0003,
          "policy_batch_size": 32, "critic_batch_size": 64}
METHODS = {
    "il_expert": {"method": "il_expert"},
    "hvd": {"method": "hvd"},
    "il_all": {"method": "il_all"},
    "hvd_flat": {"method": "hvd", "hierarchy": "flat"},
}
LABELS = {"il_expert": "IL (expert)", "il_all": "IL (all, unweighted)",
          "hvd": "HVD (all)", "hvd_flat": "HVD flat (all)"}


def log(msg: str) -> None:
    print(f"[table1 {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def train(policy: str, data_root: Path, run_dir: Path, settings: dict, seed: int) -> float:
    cmd = [str(HVD_WRAP), "train", "--policy", policy, "--dataset", str(data_root),
           "--out", str(run_dir)]
    for k, v in {**settings, "seed": seed}.items():
        cmd += ["--set", f"{k}={v}"]
    log(" ".join(cmd))
    start = time.perf_counter()
    with open(run_dir.parent / f"{run_dir.name}.train.log", "w") as fh:
        code = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT)
    if code != 0:
        raise RuntimeError(f"training failed (exit {code}); see {run_dir.parent / run_dir.name}.train.log")
    return time.perf_counter() - start


def rollout(run_dir: Path, task: str, episodes: int, perturbations, seed: int, workers: int,
            max_steps):
    from hvd_adapters.sim.commands import _CheckpointPolicyFactory
    from hvd_adapters.sim.evaluate import evaluate

    old = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # one thread per rollout worker (spawned, inherits env)
    start = time.perf_counter()
    try:
        report = evaluate(_CheckpointPolicyFactory(str(run_dir)), tasks=[task],
                          episodes_per_task=episodes, perturbations=tuple(perturbations),
                          num_workers=workers, seed=10_000 + seed, max_steps=max_steps)
    finally:
        if old is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = old
    wall = time.perf_counter() - start
    r = report["tasks"][task]
    return {"success_rate": r["success_rate"], "stage_score": r["stage_score"],
            "stage_means": r["stage_means"], "stage_names": r["stage_names"],
            "episodes": episodes, "perturbations": list(perturbations), "wall_s": round(wall, 1),
            "per_episode": [{k: e.get(k) for k in ("seed", "success", "score", "stage_scores",
                                                   "failure", "length")}
                            for e in r["episodes"]]}


def weight_diagnostics(run_dir: Path) -> dict | None:
    path = run_dir / "summary.json"
    if not path.is_file():
        return None
    s = json.loads(path.read_text())
    w = s.get("weights")
    out = {"seconds": s.get("seconds"), "peak_rss_mb": s.get("peak_rss_mb"),
           "last_critic_log": s.get("last_critic_log"), "last_policy_log": s.get("last_policy_log")}
    if w:
        out["fraction_clipped"] = w.get("fraction_clipped")
        out["levels"] = {name: {k: lv.get(k) for k in ("adv_mean", "adv_std", "weight_mean",
                                                        "weight_std", "weight_mean_by_source")}
                         for name, lv in w.get("levels", {}).items()}
    return out


def aggregate(per_seed: list[dict], key: str) -> dict:
    vals = [r[key] for r in per_seed if r is not None]
    if not vals:
        return {}
    succ = [v["success_rate"] for v in vals]
    score = [v["stage_score"] for v in vals]
    return {"success_mean": float(np.mean(succ)), "success_std": float(np.std(succ)),
            "stage_score_mean": float(np.mean(score)), "stage_score_std": float(np.std(score)),
            "stage_means": np.mean([v["stage_means"] for v in vals], 0).tolist(),
            "n_seeds": len(vals)}


def plot(results: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results["tasks"])
    methods = [m for m in METHODS if any(m in results["tasks"][t]["methods"] for t in tasks)]
    evals = [e for e in ("perturbed", "nominal")
             if any(results["tasks"][t]["methods"].get(m, {}).get("aggregate", {}).get(e)
                    for t in tasks for m in methods)]
    fig, axes = plt.subplots(len(tasks), 2, figsize=(10, 3.2 * len(tasks)), squeeze=False)
    width = 0.8 / max(1, len(evals))
    for ti, task in enumerate(tasks):
        for ci, metric in enumerate(("success", "stage_score")):
            ax = axes[ti][ci]
            for ei, ev in enumerate(evals):
                means, stds = [], []
                for m in methods:
                    agg = results["tasks"][task]["methods"].get(m, {}).get("aggregate", {}).get(ev, {})
                    means.append(agg.get(f"{metric}_mean", np.nan))
                    stds.append(agg.get(f"{metric}_std", 0.0))
                x = np.arange(len(methods)) + (ei - (len(evals) - 1) / 2) * width
                ax.bar(x, means, width, yerr=stds, label=ev, capsize=3)
            ax.set_xticks(np.arange(len(methods)))
            ax.set_xticklabels([LABELS[m] for m in methods], rotation=15, fontsize=8)
            ax.set_ylim(0, 1.05)
            ax.set_title(f"{task}: {'success rate' if metric == 'success' else 'stage score'}")
            ax.legend(fontsize=8)
    fig.suptitle(f"WB-Sim Table 1/2 analogue, {results['policy']}, preset {results['preset']}")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def table(results: dict) -> str:
    lines = []
    for task, tr in results["tasks"].items():
        lines.append(f"{task} ({results['policy']}, preset {results['preset']}, "
                     f"seeds {results['seeds']}):")
        lines.append(f"  {'method':22}{'pert succ':>10}{'pert score':>11}{'nom succ':>10}"
                     f"{'nom score':>10}  stage means (pert)   train s  eval s")
        for m, mr in tr["methods"].items():
            a = mr.get("aggregate", {})
            p, n = a.get("perturbed", {}), a.get("nominal", {})

            def f(d, k):
                return f"{d[k]:.2f}" if k in d else "-"
            tr_s = sum(r.get("train_wall_s", 0) for r in mr["seeds"])
            ev_s = sum((r.get("perturbed") or {}).get("wall_s", 0) + (r.get("nominal") or {}).get("wall_s", 0)
                       for r in mr["seeds"] if r)
            sm = " ".join(f"{x:.2f}" for x in p.get("stage_means", []))
            lines.append(f"  {LABELS[m]:22}{f(p, 'success_mean'):>10}{f(p, 'stage_score_mean'):>11}"
                         f"{f(n, 'success_mean'):>10}{f(n, 'stage_score_mean'):>10}  {sm:20}"
                         f"{tr_s:>8.0f}{ev_s:>8.0f}")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--policy", default="dp")
    p.add_argument("--task", default="CupUpright", help="a WB-Sim task, or several comma-separated")
    p.add_argument("--seeds", default="0", help="training seeds, comma-separated")
    p.add_argument("--methods", default=",".join(METHODS), help="subset of " + ",".join(METHODS))
    p.add_argument("--expert-episodes", type=int, help="override the preset")
    p.add_argument("--policy-steps", type=int, help="override the preset")
    p.add_argument("--critic-steps", type=int, help="override the preset")
    p.add_argument("--eval-perturbed", type=int, help="rollouts with perturbations (override)")
    p.add_argument("--eval-nominal", type=int, help="rollouts without perturbations (0: skip)")
    p.add_argument("--nominal-for", help="methods that also get the nominal rollouts "
                   "(comma-separated; default all)")
    p.add_argument("--extra-set", action="append", default=[], metavar="KEY=VALUE",
                   help="one more --set for every method (e.g. stats_from=all)")
    p.add_argument("--tag", default="", help="suffix of the run folders (with --extra-set)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--deadline", help="UTC HH:MM: skip a method (or its nominal rollouts) that the "
                   "previous method's wall time says would end after it")
    p.add_argument("--reuse", action="store_true",
                   help="keep a run folder whose training finished with these settings (summary.json "
                        "present, same policy_steps) and only evaluate it")
    p.add_argument("--work", default="runs/table1", help="folder for datasets and run folders")
    p.add_argument("--out", help="JSON path (default benchmarks/results/table1_<task>.json)")
    args = p.parse_args()

    cfg = dict(PRESETS[args.preset])
    for k in ("expert_episodes", "policy_steps", "critic_steps", "eval_perturbed", "eval_nominal"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    tasks = [t.strip() for t in args.task.split(",") if t.strip()]
    seeds = [int(s) for s in args.seeds.split(",")]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            p.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    out = Path(args.out or f"benchmarks/results/table1_{'_'.join(tasks)}.json")
    if args.preset == "quick" and args.out is None:
        out = out.with_name(out.stem + "_quick.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(args.work) / args.preset
    work.mkdir(parents=True, exist_ok=True)

    from hvd_adapters.sim.dataset import make_dataset

    t0 = time.perf_counter()
    results = {"benchmark": "table1", "policy": args.policy, "extra_set": args.extra_set, "preset": args.preset,
               "config": cfg, "common_settings": COMMON, "seeds": seeds, "methods": methods,
               "command": " ".join([sys.executable, *sys.argv]),
               "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "tasks": {}}

    def save():
        results["wall_s"] = round(time.perf_counter() - t0, 1)
        out.write_text(json.dumps(results, indent=2))

    import datetime as dt

    deadline = None
    if args.deadline:
        hh, mm = (int(x) for x in args.deadline.split(":"))
        now = dt.datetime.now(dt.timezone.utc)
        deadline = now.replace(hour=hh, minute=mm, second=0, microsecond=0).timestamp()
        results["deadline_utc"] = args.deadline
    last_method_s = [0.0, 0.0]  # [a method trained and evaluated, an evaluation only]

    def fits(seconds: float) -> bool:
        return deadline is None or time.time() + seconds <= deadline

    for task in tasks:
        tr = results["tasks"].setdefault(task, {"datasets": {}, "methods": {}})
        for seed in seeds:
            data_root = work / f"data_{task}_e{cfg['expert_episodes']}_s{seed}"
            if not (data_root / "meta").is_dir():
                log(f"generating {task}: {cfg['expert_episodes']} expert episodes + WB-50 share, seed {seed}")
                start = time.perf_counter()
                make_dataset(data_root, size=cfg["expert_episodes"], tasks=[task], seed=seed,
                             log=lambda *_: None)
                gen = round(time.perf_counter() - start, 1)
            else:
                gen = None
            tr["datasets"][str(seed)] = {"root": str(data_root), "generation_wall_s": gen}
            save()
            for m in methods:
                mr = tr["methods"].setdefault(m, {"settings": METHODS[m], "seeds": []})
                run_dir = work / f"{task}_s{seed}_{m}{args.tag}"
                reuse = False
                if args.reuse and (run_dir / "summary.json").is_file():
                    prev = json.loads((run_dir / "summary.json").read_text())
                    reuse = (prev.get("policy_steps") == cfg["policy_steps"]
                             and prev.get("method") == METHODS[m]["method"])
                if run_dir.exists() and not reuse:
                    import shutil

                    shutil.rmtree(run_dir)
                settings = {**COMMON, "critic_steps": cfg["critic_steps"],
                            "policy_steps": cfg["policy_steps"], "log_every": cfg["log_every"],
                            **METHODS[m], **dict(kv.split("=", 1) for kv in args.extra_set)}
                rec = {"seed": seed, "run_dir": str(run_dir)}
                estimate = (last_method_s[1] if reuse else
                            last_method_s[0] + (60 if METHODS[m]["method"] == "hvd" else 0))
                if not fits(estimate):
                    rec["skipped"] = f"deadline {args.deadline} UTC"
                    log(f"{task} {m} seed {seed}: skipped, would end after the deadline")
                    mr["seeds"].append(rec)
                    save()
                    continue
                m_start = time.perf_counter()
                try:
                    if reuse:  # wall time of the earlier training: its log's span
                        tlog = run_dir.parent / f"{run_dir.name}.train.log"
                        rec["train_reused"] = True
                        rec["train_wall_s"] = round(tlog.stat().st_mtime - (run_dir / "config.json").stat().st_mtime, 1)
                        log(f"{task} {m} seed {seed}: reusing the finished training in {run_dir}")
                    else:
                        rec["train_wall_s"] = round(train(args.policy, data_root, run_dir, settings, seed), 1)
                        log(f"{task} {m} seed {seed}: trained in {rec['train_wall_s']} s")
                    rec["summary"] = weight_diagnostics(run_dir)
                    rec["perturbed"] = rollout(run_dir, task, cfg["eval_perturbed"], PERTURBED, seed,
                                               args.workers, cfg["max_steps"])
                    log(f"{task} {m} perturbed: success {rec['perturbed']['success_rate']:.2f} "
                        f"score {rec['perturbed']['stage_score']:.2f} ({rec['perturbed']['wall_s']} s)")
                    save()
                    nominal_s = rec["perturbed"]["wall_s"] * cfg["eval_nominal"] / max(1, cfg["eval_perturbed"])
                    if cfg["eval_nominal"] and not fits(nominal_s):
                        rec["nominal_skipped"] = f"deadline {args.deadline} UTC"
                    elif args.nominal_for and m not in args.nominal_for.split(","):
                        rec["nominal_skipped"] = "not in --nominal-for"
                    elif cfg["eval_nominal"]:
                        rec["nominal"] = rollout(run_dir, task, cfg["eval_nominal"], (), seed,
                                                 args.workers, cfg["max_steps"])
                        log(f"{task} {m} nominal: success {rec['nominal']['success_rate']:.2f} "
                            f"score {rec['nominal']['stage_score']:.2f} ({rec['nominal']['wall_s']} s)")
                except Exception as err:  # keep the other methods' results
                    rec["error"] = repr(err)
                    log(f"{task} {m} seed {seed}: {err!r}")
                spent = time.perf_counter() - m_start
                rec["method_wall_s"] = round(spent, 1)
                if rec.get("train_reused"):  # its training ran earlier: count a nominal one
                    last_method_s[1] = spent
                    last_method_s[0] = max(last_method_s[0], spent + 0.1 * cfg["policy_steps"] + 30)
                else:
                    last_method_s[0] = spent
                    last_method_s[1] = max(last_method_s[1], spent - rec.get("train_wall_s", 0))
                mr["seeds"].append(rec)
                ok = [r for r in mr["seeds"] if "perturbed" in r]
                mr["aggregate"] = {"perturbed": aggregate(ok, "perturbed"),
                                   "nominal": aggregate([r for r in ok if r.get("nominal")], "nominal")}
                save()
                try:
                    plot(results, out.with_suffix(".png"))
                except Exception as err:
                    log(f"plot failed: {err!r}")
    save()
    print(table(results), flush=True)
    log(f"wrote {out} and {out.with_suffix('.png')} ({results['wall_s']} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
