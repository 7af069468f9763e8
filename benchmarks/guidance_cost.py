"""The latency of critic-guided inference: one guided `select_action` (a replan: N
candidate chunks in one batched backbone call, one critic call) for N = 1, 4, 16 beside the
unguided one, as ratios measured in one process.

    python benchmarks/guidance_cost.py                     # dp and pi0, both levels
    python benchmarks/guidance_cost.py --backbones dp --rounds 3

dp: LeRobot's Diffusion Policy at the cpu preset (20 DDPM steps) on the toy dataset, state only;
pi0: the tiny pi0 on the toy dataset with a head camera. Both with the cpu critic preset
(critic_chunk_size 16), untrained: latency does not depend on the weights. One thread
(torch.set_num_threads(1)); every round times each variant in turn, so machine noise hits all;
medians over rounds. Writes benchmarks/results/guidance_cost.json and .md.
Target: dp, N = 16 under 4x the unguided latency.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from collections import deque
from pathlib import Path

import torch
from common import write_results

from hvd_adapters.data.offline import load_lerobot_dataset
from hvd_adapters.data.toy import make_toy_dataset
from hvd_adapters.engine import fresh_critics
from hvd_adapters.guided import repeat_batch
from hvd_adapters.wrap import wrap_policy

BACKBONES = {
    "dp": {"options": {"preset": "cpu"}, "toy": {}},
    "pi0": {"options": {"preset": "tiny", "pi0": {"max_state_dim": 64}}, "toy": {"images": True}},
}
SAMPLES = (1, 4, 16)
RESULTS = Path(__file__).resolve().parent / "results"


def build(backbone: str, critic: str, chunk: int):
    root = make_toy_dataset(Path(tempfile.mkdtemp()) / "toy", episodes=(4, 2, 4),
                            **BACKBONES[backbone]["toy"])
    data = load_lerobot_dataset(root)
    policy = wrap_policy(backbone, critic=critic, critic_chunk_size=chunk, critic_steps=0,
                         policy_steps=0, policy_options=BACKBONES[backbone]["options"],
                         progress=False)
    policy.prepare(data)
    fresh_critics(policy.state, data)
    obs = {"observation.state": data.state[0].numpy(), "task": data.tasks[0]}
    obs.update({k: v[0].permute(1, 2, 0).numpy() for k, v in data.images.items()})
    return policy, obs


def measure(backbone: str, rounds: int, steps: int, critic: str, chunk: int) -> dict:
    torch.manual_seed(0)
    policy, obs = build(backbone, critic, chunk)
    policy.configure_guidance(samples=16)  # validates the settings, builds the scorer once

    def unguided() -> None:
        policy.config.guidance_samples = 1  # off: the backbone's own inference
        policy.reset()  # an empty action queue: this select_action replans
        policy.select_action(obs)

    def guided(n: int, level: str):
        def replan() -> None:
            policy.config.guidance_samples, policy.config.guidance_level = n, level
            policy.reset()
            if n > 1:
                policy.select_action(obs)
                return
            # N = 1 is off in select_action; here the guided path with one candidate (sampled,
            # scored, executed): what scoring costs when there is nothing to choose
            policy._obs_history = deque([policy._frame(obs)] * policy.adapter.spec.n_obs_steps)
            policy.adapter.eval()
            with torch.no_grad():
                policy._guided_actions(policy._history_batch(), obs)
        return replan

    def backbone_alone(n: int):
        policy._obs_history = deque([policy._frame(obs)] * policy.adapter.spec.n_obs_steps)
        batch = repeat_batch(policy._history_batch(), n)

        def call() -> None:
            with torch.no_grad():
                policy.adapter.sample_actions(batch)
        return call

    variants = {"unguided": unguided}
    for n in SAMPLES:
        for level in ("whole", "hierarchical"):
            variants[f"N={n} {level}"] = guided(n, level)
    for n in SAMPLES[1:]:  # how much of it is the backbone's batched call
        variants[f"backbone alone, batch {n}"] = backbone_alone(n)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for fn in variants.values():  # warm-up
        fn()
    for _ in range(rounds):
        for name, fn in variants.items():
            start = time.perf_counter()
            for _ in range(steps):
                fn()
            times[name].append((time.perf_counter() - start) / steps)
    med = {name: statistics.median(t) for name, t in times.items()}
    base = med["unguided"]
    return {"backbone": backbone, "options": BACKBONES[backbone]["options"],
            "critic_preset": critic, "critic_chunk_size": chunk,
            "n_action_steps": policy.adapter.spec.n_action_steps,
            "levels": list(policy.hierarchy.names), "rounds": rounds, "steps_per_round": steps,
            "median_s": med, "ratio_over_unguided": {k: v / base for k, v in med.items()},
            "all_s": times}


def table(results: list[dict]) -> str:
    lines = ["| backbone | variant | median latency (ms) | / unguided |", "|---|---|---:|---:|"]
    for r in results:
        for name, s in r["median_s"].items():
            lines.append(f"| {r['backbone']} | {name} | {s * 1e3:.1f} | "
                         f"{r['ratio_over_unguided'][name]:.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--backbones", default="dp,pi0")
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--steps", type=int, default=2, help="replans per variant and round")
    parser.add_argument("--critic", default="cpu")
    parser.add_argument("--chunk-size", type=int, default=16)
    parser.add_argument("--out", default=str(RESULTS / "guidance_cost.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = []
    for backbone in args.backbones.split(","):
        t0 = time.perf_counter()
        results.append(measure(backbone, args.rounds, args.steps, args.critic, args.chunk_size))
        print(f"[{backbone}] {time.perf_counter() - t0:.0f} s", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"threads": torch.get_num_threads(), "torch": torch.__version__,
            "machine": platform.processor() or platform.machine()}
    write_results(out, {"meta": meta, "results": results})
    text = table(results)
    out.with_suffix(".md").write_text(
        "# Critic-guided inference: latency of one replanning select_action\n\n"
        f"`python benchmarks/guidance_cost.py` ({meta['threads']} thread, medians of "
        f"{args.rounds} rounds x {args.steps} replans; ratios measured in one process)\n\n"
        + text + "\n")
    print(text)


if __name__ == "__main__":
    main()
