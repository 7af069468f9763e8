"""Camera datasets at scale: the frame cache's load times, a DP run's peak memory and
the loader's share of a phase-2 step, beside LeRobot's own DataLoader on the same data.

    MUJOCO_GL=egl python benchmarks/scale.py --generate D --size 5 [--parts 2]
    python benchmarks/scale.py --dataset D [--dataset D2 ...] [--out benchmarks/results/scale_cpu]

`--generate` runs `hvd-wrap make-dataset wb50-sim --cameras --image-size 96x96` (3 cameras),
`--parts` of them at once with seeds 0, 1, ... (`--size` expert episodes per task each; size 5
is about 10k frames), merges the parts with LeRobot's aggregate_datasets, and writes the wall
time to D.gen.json.

For each dataset, every measurement runs in a fresh process (its own peak RSS):
- first load: load_lerobot_dataset into an empty cache folder (decodes every frame once);
- warm load: the same again (the cache is valid: nothing decoded);
- run: a DP run with images (HVDPolicy.fit, --critic-steps then --policy-steps 200) on the warm
  cache; its peak RSS, and per phase-2 step the time BatchMaker.policy_batch takes over the
  time between successive steps (the loader's share);
- LeRobot: LeRobotDataset + DataLoader (DP's delta_timestamps, num_workers 0 and 2) feeding the
  same DiffusionPolicy; its construction time, peak RSS (main process + workers) and the share
  of its step spent waiting for a batch.
Generation times are read from D.gen.json beside each dataset D where `--generate` wrote it.
Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from common import write_results

# DP at its CPU preset; the images resized to 48x48 and cropped to 42x42 (LeRobot's resize_shape
# and crop_ratio, the default crop's 84/96) so that 200 steps fit on two shared cores. The loader
# still reads every 96x96 frame of the batch; a cheaper step only raises its share.
RUN = {"critic_chunk_size": 16, "critic": "tiny", "batch": 4,
       "dp": {"preset": "cpu", "diffusion": {"resize_shape": [48, 48], "crop_ratio": 0.875}}}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _children_peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def worker_load(root: str, cache: str) -> dict:
    import lerobot.datasets.lerobot_dataset  # noqa: F401 - its import is not the load's time

    from hvd_adapters.data.offline import load_lerobot_dataset

    t0 = time.perf_counter()
    data = load_lerobot_dataset(root, frame_cache=cache)
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "frames": data.num_frames, "cameras": len(data.images),
            "image_shape": list(next(iter(data.images.values())).shape[1:]),
            "peak_rss_mb": _peak_rss_mb()}


def worker_run(root: str, cache: str, critic_steps: int, policy_steps: int,
               method: str) -> dict:
    from hvd_adapters.data import windows
    from hvd_adapters.data.offline import load_lerobot_dataset
    from hvd_adapters.wrap import wrap_policy

    torch.manual_seed(0)
    data = load_lerobot_dataset(root, frame_cache=cache)
    calls: dict[str, list[tuple[float, float]]] = {"policy_batch": [], "critic_batch": []}

    def timed(name):
        original = getattr(windows.BatchMaker, name)

        def call(self, *args, **kwargs):
            start = time.perf_counter()
            out = original(self, *args, **kwargs)
            calls[name].append((start, time.perf_counter()))
            return out
        return call

    for name in calls:
        setattr(windows.BatchMaker, name, timed(name))
    policy = wrap_policy("dp", critic=RUN["critic"], critic_chunk_size=RUN["critic_chunk_size"],
                         critic_steps=critic_steps, policy_steps=policy_steps,
                         critic_batch_size=RUN["batch"], policy_batch_size=RUN["batch"],
                         policy_options=RUN["dp"], method=method, progress=False)
    t0 = time.perf_counter()
    policy.fit(data)
    fit_s = time.perf_counter() - t0
    # phase 2 alone: policy_batch calls after the last critic batch (advantages included)
    last_critic = max((end for _, end in calls["critic_batch"]), default=0.0)
    steps = [c for c in calls["policy_batch"] if c[0] > last_critic]
    starts = [s for s, _ in steps]
    step_s = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    load_s = [end - start for start, end in steps[:-1]]
    critic_load = [end - start for start, end in calls["critic_batch"]]
    return {
        "frames": data.num_frames, "fit_s": fit_s, "policy_steps_timed": len(step_s),
        "phase2_step_s": statistics.median(step_s), "policy_batch_s": statistics.median(load_s),
        "loader_share": statistics.median(load_s) / statistics.median(step_s),
        "loader_share_mean": sum(load_s) / sum(step_s),
        "critic_batch_s": statistics.median(critic_load) if critic_load else None,
        "crop_shape": list(policy.adapter.policy.config.crop_shape or []),
        "peak_rss_mb": _peak_rss_mb(),
    }


def worker_lerobot(root: str, workers: int, steps: int) -> dict:
    """LeRobot's own loop: its dataset and DataLoader feeding the same DiffusionPolicy."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hvd_adapters.adapter import DatasetFeatures
    from hvd_adapters.optim import make_optimizer
    from hvd_policies.dp.adapter import DiffusionPolicyAdapter

    torch.manual_seed(0)
    root = Path(root)
    t0 = time.perf_counter()
    probe = LeRobotDataset(repo_id=f"local/{root.name}", root=root)
    keys = sorted(k for k in probe.meta.camera_keys)
    shapes = {k: _chw(probe.meta.features[k]["shape"]) for k in keys}
    features = DatasetFeatures(action_dim=probe.meta.features["action"]["shape"][0],
                               state_dim=probe.meta.features["observation.state"]["shape"][0],
                               image_shapes=shapes)
    adapter = DiffusionPolicyAdapter.build(features, RUN["dp"])
    cfg = adapter.policy.config
    fps = probe.meta.fps
    obs = [i / fps for i in range(1 - cfg.n_obs_steps, 1)]
    delta = {"observation.state": obs, **{k: obs for k in keys},
             "action": [i / fps for i in range(1 - cfg.n_obs_steps,
                                               cfg.horizon - cfg.n_obs_steps + 1)]}
    dataset = LeRobotDataset(repo_id=f"local/{root.name}", root=root, delta_timestamps=delta)
    construct_s = time.perf_counter() - t0
    loader = torch.utils.data.DataLoader(dataset, batch_size=RUN["batch"], shuffle=True,
                                         num_workers=workers, drop_last=True,
                                         persistent_workers=workers > 0)
    opt = make_optimizer(adapter.trainable_parameters(), 1e-4, 0.0)
    it = iter(loader)
    totals, computes = [], []
    for step in range(steps + 1):
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        loss, _ = adapter.policy.forward(adapter._lerobot_batch(
            {k: batch[k] for k in ("observation.state", *keys, "action", "action_is_pad")}))
        opt.zero_grad()
        loss.backward()
        opt.step()
        t2 = time.perf_counter()
        if step:  # the first batch starts the workers
            totals.append(t2 - t0)
            computes.append(t2 - t1)
    if workers:
        it._shutdown_workers()  # joined, so RUSAGE_CHILDREN counts them
    total, compute = statistics.median(totals), statistics.median(computes)
    return {"workers": workers, "construct_s": construct_s, "step_s": total,
            "compute_s": compute, "batch_wait_s": total - compute,
            "loader_share": 1 - compute / total, "steps_timed": len(totals),
            "peak_rss_mb": _peak_rss_mb(), "workers_peak_rss_mb": _children_peak_rss_mb()}


def _chw(shape) -> tuple[int, int, int]:
    h, w, c = shape
    return (c, h, w)


def _subprocess(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--worker", *args], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(root: Path, method: str, critic_steps: int, policy_steps: int, lerobot_steps: int,
            lerobot_workers: list[int], cache_parent: Path, hvd_steps: int = 0) -> dict:
    cache = Path(tempfile.mkdtemp(prefix=f"{root.name}-", dir=cache_parent))
    result: dict = {"dataset": str(root)}
    gen = root.parent / f"{root.name}.gen.json"
    if gen.is_file():
        result["generation_s"] = json.loads(gen.read_text())["wall_s"]
    print(f"[scale] {root.name}: first load", file=sys.stderr, flush=True)
    result["first_load"] = _subprocess("load", str(root), str(cache))
    result["frames"] = result["first_load"]["frames"]
    result["cache_gb"] = sum(p.stat().st_size for p in cache.rglob("*.u8")) / 1e9
    print(f"[scale] {root.name}: warm load", file=sys.stderr, flush=True)
    result["warm_load"] = _subprocess("load", str(root), str(cache))
    print(f"[scale] {root.name}: DP run", file=sys.stderr, flush=True)
    result["run"] = _subprocess("run", str(root), str(cache), str(critic_steps),
                                str(policy_steps), method)
    if hvd_steps:
        print(f"[scale] {root.name}: full HVD run", file=sys.stderr, flush=True)
        result["hvd_run"] = _subprocess("run", str(root), str(cache), str(hvd_steps),
                                        str(hvd_steps), "hvd")
    result["lerobot"] = []
    for workers in lerobot_workers:
        print(f"[scale] {root.name}: LeRobot DataLoader, {workers} workers", file=sys.stderr,
              flush=True)
        result["lerobot"].append(_subprocess("lerobot", str(root), str(workers),
                                             str(lerobot_steps)))
    return result


def generate(root: Path, size: int, parts: int, image_size: str = "96x96",
             tasks: str | None = None) -> dict:
    """WB-Sim with 3 cameras at `root`: `parts` make-dataset processes at once (seeds 0..), merged
    with LeRobot's aggregate_datasets; writes and returns ROOT.gen.json."""
    if root.exists():
        raise SystemExit(f"{root} exists; pick a new --generate folder")
    cli = [sys.executable, "-m", "hvd_adapters.cli", "make-dataset", "wb50-sim", "--cameras",
           "--image-size", image_size, "--size", str(size), *(["--tasks", tasks] if tasks else [])]
    part_roots = [root] if parts == 1 else [root.parent / f".{root.name}.part{i}"
                                             for i in range(parts)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    try:
        procs = [subprocess.Popen([*cli, "--seed", str(i), "--out", str(r)], env=env)
                 for i, r in enumerate(part_roots)]
        if any([p.wait() for p in procs]):  # a list: wait for every part before cleaning up
            raise SystemExit("make-dataset failed (its output is above)")
        parts_s = time.perf_counter() - t0
        if parts > 1:
            from lerobot.datasets.aggregate import aggregate_datasets

            aggregate_datasets([f"local/{r.name}" for r in part_roots], f"local/{root.name}",
                               roots=part_roots, aggr_root=root)
    except BaseException:
        if parts > 1:  # nothing half-made stays behind (one part alone is written atomically)
            shutil.rmtree(root, ignore_errors=True)
        raise
    finally:
        if parts > 1:
            for r in part_roots:
                shutil.rmtree(r, ignore_errors=True)
    record = {"wall_s": time.perf_counter() - t0, "parts": parts, "parts_wall_s": parts_s,
              "size_per_part": size, "image_size": image_size}
    root.parent.joinpath(f"{root.name}.gen.json").write_text(json.dumps(record, indent=1))
    return record


NOT_MEASURED = {"step_s": float("nan"), "loader_share": float("nan"),
                "peak_rss_mb": float("nan"), "workers_peak_rss_mb": float("nan")}


def markdown(results: dict) -> str:
    lines = [
        f"# Camera datasets at scale ({results['machine']})",
        "",
        f"WB-Sim, {results['cameras']} cameras at {results['image_size']}, DP "
        f"`{json.dumps(RUN['dp'])}`, batch {RUN['batch']}, critic "
        f"`{RUN['critic']}`; run: method `{results.get('method', 'hvd')}`, "
        f"{results['critic_steps']} critic + {results['policy_steps']} policy steps. Command: `"
        + results["command"] + "`.",
        "",
        "| frames | generation | cache | first load (build) | warm load | run peak RSS "
        "| phase-2 step | loader share | LeRobot step (0 / 2 workers) | LeRobot loader share "
        "(0 / 2 workers) | LeRobot peak RSS (main + workers, 2 workers) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results["datasets"]:
        by_workers = {lr["workers"]: lr for lr in r["lerobot"]}
        lr0, lr2 = by_workers.get(0, NOT_MEASURED), by_workers.get(2, NOT_MEASURED)
        gen = f"{r['generation_s'] / 60:.1f} min" if "generation_s" in r else "-"
        lines.append(
            f"| {r['frames']:,} | {gen} | {r['cache_gb']:.2f} GB "
            f"| {r['first_load']['seconds']:.1f} s | {r['warm_load']['seconds']:.2f} s "
            f"| {r['run']['peak_rss_mb']:.0f} MB | {r['run']['phase2_step_s']:.3f} s "
            f"| {100 * r['run']['loader_share']:.2f} % "
            f"| {lr0['step_s']:.3f} / {lr2['step_s']:.3f} s "
            f"| {100 * lr0['loader_share']:.0f} / {100 * lr2['loader_share']:.0f} % "
            f"| {lr2['peak_rss_mb']:.0f} + {lr2['workers_peak_rss_mb']:.0f} MB |")
    hvd = [r for r in results["datasets"] if "hvd_run" in r]
    if hvd:
        lines += ["", f"Full HVD run (`method: hvd`, {results['hvd_steps']} critic and policy "
                  "steps each, the tiny critic reading the cameras, the advantage pass over "
                  "every frame between the phases):", "",
                  "| frames | fit | peak RSS | phase-2 step | loader share |",
                  "|---:|---:|---:|---:|---:|"]
        for r in hvd:
            h = r["hvd_run"]
            lines.append(f"| {r['frames']:,} | {h['fit_s']:.1f} s | {h['peak_rss_mb']:.0f} MB "
                         f"| {h['phase2_step_s']:.3f} s | {100 * h['loader_share']:.2f} % |")
    if len(results["datasets"]) > 1:
        first, last = results["datasets"][0], results["datasets"][-1]
        for name, key in (("the run", "run"), ("the full HVD run", "hvd_run")):
            if key in first and key in last:
                lines += ["", f"Peak RSS of {name}, largest / smallest: "
                          f"{last[key]['peak_rss_mb'] / first[key]['peak_rss_mb']:.2f}x "
                          f"({last['frames']:,} vs {first['frames']:,} frames)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        kind, *args = sys.argv[2:]
        if kind == "load":
            out = worker_load(*args)
        elif kind == "run":
            out = worker_run(args[0], args[1], int(args[2]), int(args[3]), args[4])
        else:
            out = worker_lerobot(args[0], int(args[1]), int(args[2]))
        print(json.dumps(out))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--generate", metavar="D",
                        help="make a WB-Sim camera dataset at D (then measure it with --dataset)")
    parser.add_argument("--size", type=int, default=5,
                        help="with --generate: expert episodes per task of each part")
    parser.add_argument("--parts", type=int, default=1,
                        help="with --generate: make-dataset processes at once, then merged")
    parser.add_argument("--image-size", default="96x96", help="with --generate: HxW")
    parser.add_argument("--tasks", help="with --generate: comma-separated tasks (default: all)")
    parser.add_argument("--dataset", action="append",
                        help="a WB-Sim camera dataset root (repeat, smallest first)")
    parser.add_argument("--method", default="hvd",
                        help="HVDConfig.method of the run; il_all skips phase 1 (its critic "
                             "steps and the advantage pass over every frame)")
    parser.add_argument("--critic-steps", type=int, default=20)
    parser.add_argument("--policy-steps", type=int, default=200)
    parser.add_argument("--lerobot-steps", type=int, default=20)
    parser.add_argument("--hvd-steps", type=int, default=0,
                        help="also a full HVD run per dataset (this many critic and policy "
                             "steps, the advantage pass over every frame between them)")
    parser.add_argument("--lerobot-workers", default="0,2",
                        help="DataLoader num_workers to measure LeRobot's loop with ('' none)")
    parser.add_argument("--cache-parent", default=None,
                        help="where the benchmark's fresh frame caches go (default: a "
                             "temporary folder beside the first dataset)")
    parser.add_argument("--out", default="benchmarks/results/scale_cpu",
                        help="writes OUT.json and OUT.md")
    parser.add_argument("--append", action="store_true",
                        help="add these datasets' rows to OUT.json's (same settings)")
    args = parser.parse_args()
    if args.generate:
        print(json.dumps(generate(Path(args.generate).resolve(), args.size, args.parts,
                                  args.image_size, args.tasks)))
        return
    if not args.dataset:
        parser.error("name a --dataset to measure (or --generate one)")
    roots = [Path(d).resolve() for d in args.dataset]
    cache_parent = Path(args.cache_parent or roots[0].parent / "frame_caches")
    cache_parent.mkdir(parents=True, exist_ok=True)
    results = {"machine": f"{os.cpu_count()} CPU cores, no GPU" if not torch.cuda.is_available()
               else torch.cuda.get_device_name(), "torch_threads": torch.get_num_threads(),
               "command": "python benchmarks/scale.py " + " ".join(sys.argv[1:]),
               "method": args.method, "critic_steps": args.critic_steps,
               "policy_steps": args.policy_steps, "hvd_steps": args.hvd_steps,
               "run": RUN, "datasets": []}
    out = Path(args.out)
    if args.append and out.with_suffix(".json").is_file():
        earlier = json.loads(out.with_suffix(".json").read_text())
        if (earlier["run"], earlier["policy_steps"], earlier.get("method"),
                earlier.get("hvd_steps", 0)) != (RUN, args.policy_steps, args.method,
                                                 args.hvd_steps):
            parser.error(f"{out}.json was measured with other settings; drop --append")
        results["datasets"] = earlier["datasets"]
        results["command"] = earlier["command"] + "; then " + results["command"]
    for root in roots:
        workers = [int(w) for w in args.lerobot_workers.split(",") if w]
        results["datasets"].append(measure(root, args.method, args.critic_steps,
                                           args.policy_steps,
                                           args.lerobot_steps, workers, cache_parent,
                                           args.hvd_steps))
        first = results["datasets"][0]["first_load"]
        results["cameras"], results["image_size"] = first["cameras"], "x".join(
            str(d) for d in first["image_shape"][1:])
        out.parent.mkdir(parents=True, exist_ok=True)
        write_results(out.with_suffix(".json"), results)
        out.with_suffix(".md").write_text(markdown(results))
        print(markdown(results))


if __name__ == "__main__":
    main()
