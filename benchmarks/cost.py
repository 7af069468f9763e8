"""The cost of HVD, as ratios measured in one process.

    python benchmarks/cost.py --preset cpu [--backbone dp] [--out benchmarks/results/cost_dp.json]
    python benchmarks/cost.py --preset cpu --only critic   # the critic ratio alone, in minutes
    OMP_NUM_THREADS=1 python benchmarks/cost.py --clock cpu ...   # beside another job (see --clock)

Measures, for one backbone, batch and dataset (the project's toy dataset, or --dataset PATH):
- phase-2 policy step with cached weights / the backbone's plain IL step   (target <= 1.05)
- hierarchical critic step with L levels / flat critic step               (target <= 1.2)
- wrapped inference latency / unwrapped (the adapter's sample_actions)     (target 1.00)
- data-loading share of a phase-2 step                                     (target < 10 %)
- critic and policy throughput (samples/s) and peak memory
- for dp: LeRobot's own training step (its DataLoader + DiffusionPolicy.forward) vs ours.
Timings alternate A and B in rounds so machine noise hits both; medians are reported.
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

import torch
from common import write_results

from hvd_adapters import objectives
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork, critic_config
from hvd_adapters.data.offline import load_lerobot_dataset
from hvd_adapters.engine import batch_maker, fresh_critics
from hvd_adapters.hierarchy import ActionHierarchy
from hvd_adapters.optim import make_optimizer
from hvd_adapters.weights import critic_losses
from hvd_adapters.wrap import wrap_policy

# Each backbone at its CPU size, on toy data with what it reads (the critic reads it too).
BACKBONES = {
    "dp": {"options": {"preset": "cpu"}, "toy": {}},
    "wbvima": {"options": {"preset": "cpu"}, "toy": {"point_cloud": True}},
    "pi0": {"options": {"preset": "tiny", "pi0": {"max_state_dim": 64}}, "toy": {"images": True}},
}
PRESETS = {"cpu": {"batch": 64, "rounds": 7, "steps": 5, "critic": "cpu"},
           "quick": {"batch": 16, "rounds": 3, "steps": 2, "critic": "tiny"}}


CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}
clock = CLOCKS["wall"]


def timed(fn, steps: int) -> float:
    start = clock()
    for _ in range(steps):
        fn()
    return (clock() - start) / steps


def paired(a, b, rounds: int, steps: int) -> tuple[float, float]:
    """Median seconds per call of a and b, alternating so noise hits both."""
    a(), b()  # warm-up
    ta, tb = [], []
    for _ in range(rounds):
        ta.append(timed(a, steps))
        tb.append(timed(b, steps))
    return statistics.median(ta), statistics.median(tb)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--backbone", default="dp")
    parser.add_argument("--dataset", help="LeRobot v3 root (default: the toy dataset)")
    parser.add_argument("--out", help="JSON file (default benchmarks/results/cost_<backbone>.json)")
    parser.add_argument("--only", choices=["critic"],
                        help="measure only this part (the others take most of the run's time)")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="cpu: this thread's CPU time, which another job on the same cores "
                             "does not inflate; needs OMP_NUM_THREADS=1 (other threads' work "
                             "would go uncounted)")
    args = parser.parse_args()
    global clock
    clock = CLOCKS[args.clock]
    if args.clock == "cpu" and torch.get_num_threads() != 1:
        parser.error(f"--clock cpu counts one thread's time, but torch uses "
                     f"{torch.get_num_threads()}; set OMP_NUM_THREADS=1")
    p = PRESETS[args.preset]
    torch.manual_seed(0)
    if args.dataset:
        root = Path(args.dataset)
    else:
        from hvd_adapters.data.toy import make_toy_dataset

        root = make_toy_dataset(Path(tempfile.mkdtemp()) / "toy", episodes=(20, 10, 20),
                                **BACKBONES[args.backbone]["toy"])
    data = load_lerobot_dataset(root)
    chunk = 16
    policy = wrap_policy(args.backbone, critic=p["critic"], critic_chunk_size=chunk, critic_steps=0,
                         policy_steps=0, policy_options=BACKBONES[args.backbone]["options"],
                         progress=False)
    policy.prepare(data)
    fresh_critics(policy.state, data)
    batches = batch_maker(policy.state, data)
    adapter = policy.adapter
    b = p["batch"]
    gen = torch.Generator().manual_seed(0)

    def idx():
        return torch.randint(0, data.num_frames, (b,), generator=gen)

    results = {"backbone": args.backbone, "preset": args.preset, "batch": b,
               "frames": data.num_frames, "clock": args.clock, "threads": torch.get_num_threads()}
    if args.only is None:
        # ---- phase-2 step (cached weights) vs the backbone's plain IL step ----
        weights = torch.rand(data.num_frames, policy.hierarchy.num_levels) + 0.5
        level_of_dim = policy.hierarchy.level_of_dim(adapter.spec.action_dim)
        opt = make_optimizer(adapter.trainable_parameters(), 1e-4, 0.0)
        fixed = batches.policy_batch(idx())

        def hvd_step(batch=None):
            i = idx()
            batch = batch or batches.policy_batch(i)
            w = objectives.per_element_weights(weights[i], level_of_dim, adapter.spec.horizon)
            loss, _, _ = objectives.policy_loss(adapter.per_element_loss(batch), w,
                                                data.is_expert[i], 1.0, adapter.loss_mask(batch))
            opt.zero_grad()
            loss.backward()
            opt.step()

        def il_step(batch=None):
            batch = batch or batches.policy_batch(idx())
            loss = adapter.native_loss(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()

        t_hvd, t_il = paired(hvd_step, il_step, p["rounds"], p["steps"])
        t_load = timed(lambda: batches.policy_batch(idx()), 20)
        t_fixed_hvd, t_fixed_il = paired(lambda: hvd_step(fixed), lambda: il_step(fixed),
                                         p["rounds"], p["steps"])
        results.update({
            "policy_step_s": {"hvd": t_hvd, "il": t_il},
            "ratio_phase2_over_il": t_hvd / t_il,
            "ratio_phase2_over_il_same_batch": t_fixed_hvd / t_fixed_il,
            "data_loading_share": t_load / t_hvd, "policy_samples_per_s": b / t_hvd,
        })

    # ---- hierarchical critic (3 levels) vs flat critic step ----
    def critic_step_fn(hierarchy):
        ccfg = critic_config(p["critic"])
        q = HierarchicalQNetwork(data.features(), hierarchy, chunk, ccfg)
        qt = copy.deepcopy(q).requires_grad_(False)
        v = ValueNetwork(data.features(), ccfg)
        o = make_optimizer(list(q.parameters()) + list(v.parameters()), 1e-4, 0.0)

        def step():
            loss, _ = critic_losses(q, qt, v, batches.critic_batch(idx()), policy.config)
            o.zero_grad()
            loss.backward()
            o.step()
        return step

    t_hier, t_flat = paired(critic_step_fn(policy.hierarchy),
                            critic_step_fn(ActionHierarchy.flat(adapter.spec.action_dim)),
                            p["rounds"], p["steps"])
    results.update({
        "critic_step_s": {"hierarchical": t_hier, "flat": t_flat},
        "ratio_hierarchical_over_flat": t_hier / t_flat, "critic_samples_per_s": b / t_hier,
    })

    if args.only is None:
        # ---- wrapped inference vs the adapter's own sample_actions ----
        obs = {"observation.state": data.state[0].numpy()}  # frame 0, as an environment gives it
        obs.update({k: v[0].permute(1, 2, 0).numpy() for k, v in data.images.items()})
        if data.point_cloud is not None:
            obs["observation.point_cloud"] = data.point_cloud[0].numpy()
        obs_batch = {k: v[:1] for k, v in batches.policy_batch(torch.tensor([0]),
                                                               with_actions=False).items()}
        adapter.eval()

        def wrapped():
            policy.reset()
            policy.select_action(obs)

        def unwrapped():
            with torch.no_grad():
                adapter.sample_actions(obs_batch)

        t_wrapped, t_unwrapped = paired(wrapped, unwrapped, p["rounds"], p["steps"])
        adapter.train()
        results.update({
            "inference_s": {"wrapped": t_wrapped, "unwrapped": t_unwrapped},
            "ratio_wrapped_over_unwrapped": t_wrapped / t_unwrapped,
        })
    if args.backbone in ("dp", "pi0") and args.only is None:
        native = lerobot_native_step if args.backbone == "dp" else lerobot_native_pi0_step
        results["lerobot_native"] = native(root, adapter, b, p)
        results["ratio_ours_over_lerobot_step"] = t_hvd / results["lerobot_native"]["step_s"]
    results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    write_results(args.out or f"benchmarks/results/cost_{args.backbone}.json", results)
    print(json.dumps(results, indent=2))


def _time_loader_steps(loader, forward, params, p: dict) -> dict:
    """Median total and compute seconds of `forward(batch)` + backward + AdamW over `loader`."""
    opt = make_optimizer(params, 1e-4, 0.0)
    it = iter(loader)

    def step():
        nonlocal it
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        t0 = clock()
        loss = forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return clock() - t0

    step()
    totals, computes = [], []
    for _ in range(p["rounds"] * p["steps"]):
        t0 = clock()
        computes.append(step())
        totals.append(clock() - t0)
    total, compute = statistics.median(totals), statistics.median(computes)
    return {"step_s": total, "compute_s": compute, "data_loading_share": 1 - compute / total}


def lerobot_native_pi0_step(root: Path, adapter, batch_size: int, p: dict) -> dict:
    """LeRobot's own loop for the same PI0Policy: its dataset + DataLoader + `PI0Policy.forward`
    (the language tokens from the adapter's local tokenizer: LeRobot's processor would fetch
    PaliGemma's from the hub)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg = adapter.policy.config
    fps = 10
    delta = {"action": [i / fps for i in range(cfg.critic_chunk_size)]}
    dataset = LeRobotDataset(repo_id=f"local/{root.name}", root=root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True,
                                         num_workers=0, drop_last=True)

    def forward(batch):
        ours = {k: batch[k].unsqueeze(1) for k in ("observation.state", *adapter.spec.image_keys)}
        ours["action"] = batch["action"]
        ours["task"] = batch["task"]
        with adapter._autocast():
            loss, _ = adapter.policy.forward(adapter._lerobot_batch(ours))
        return loss.float()

    return _time_loader_steps(loader, forward, adapter.trainable_parameters(), p)


def lerobot_native_step(root: Path, adapter, batch_size: int, p: dict) -> dict:
    """LeRobot's own loop for the same DiffusionPolicy: its dataset + DataLoader + forward."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg = adapter.policy.config
    fps = 10
    delta = {"observation.state": [i / fps for i in range(1 - cfg.n_obs_steps, 1)],
             "observation.environment_state": None,
             "action": [i / fps for i in range(1 - cfg.n_obs_steps,
                                               cfg.horizon - cfg.n_obs_steps + 1)]}
    delta = {k: v for k, v in delta.items() if v is not None}
    dataset = LeRobotDataset(repo_id=f"local/{root.name}", root=root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True,
                                         num_workers=0, drop_last=True)

    def forward(batch):
        batch["observation.environment_state"] = batch["observation.state"]
        loss, _ = adapter.policy.forward(batch)
        return loss

    return _time_loader_steps(loader, forward, adapter.policy.parameters(), p)


if __name__ == "__main__":
    main()
