"""The policy optimizer's step on this CPU: PyTorch's default AdamW (a Python loop over tensors
on the CPU) against the fused kernel that hvd_adapters.optim.make_optimizer picks, on the DP cpu
preset's U-Net (LeRobot's DiffusionConditionalUnet1d, WB-Sim's 21-dim action), one thread.

    python benchmarks/optimizer.py [--rounds 7] [--steps 20]

Reports medians over rounds of the optimizer step alone and of a whole training step
(forward + backward + step, batch 32), and the ratios, measured in one process, alternating the
two optimizers round by round. Writes benchmarks/results/optimizer_cpu.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from common import command_line, write_results
from tables import RESULTS

from hvd_policies.dp.config import PRESETS


def unet():
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d

    preset = {k: v for k, v in PRESETS["cpu"].items() if k != "use_group_norm"}
    cfg = DiffusionConfig(**preset, input_features={
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(20,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(21,))})
    return DiffusionConditionalUnet1d(cfg, global_cond_dim=20 * cfg.n_obs_steps), cfg


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--steps", type=int, default=20)
    args = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net, cfg = unet()
    params = list(net.parameters())
    x = torch.randn(32, cfg.horizon, 21)
    t = torch.randint(0, cfg.num_train_timesteps, (32,))
    cond = torch.randn(32, 20 * cfg.n_obs_steps)
    optimizers = {"default": torch.optim.AdamW(params, lr=1e-4),
                  "fused": torch.optim.AdamW(params, lr=1e-4, fused=True)}
    times = {name: {"optimizer_step_ms": [], "training_step_ms": []} for name in optimizers}
    for _ in range(args.rounds):
        for name, opt in optimizers.items():
            steps, total = 0.0, 0.0
            for _ in range(args.steps):
                t0 = time.perf_counter()
                opt.zero_grad()
                net(x, t, cond).pow(2).mean().backward()
                t1 = time.perf_counter()
                opt.step()
                t2 = time.perf_counter()
                steps += t2 - t1
                total += t2 - t0
            times[name]["optimizer_step_ms"].append(1000 * steps / args.steps)
            times[name]["training_step_ms"].append(1000 * total / args.steps)
    med = {name: {k: statistics.median(v) for k, v in d.items()} for name, d in times.items()}
    out = {"benchmark": "optimizer", "command": command_line(), "threads": 1,
           "parameters": sum(p.numel() for p in params), "tensors": len(params),
           "batch_size": 32, "median": med, "rounds": times,
           "ratio_default_over_fused": {
               k: med["default"][k] / med["fused"][k] for k in med["fused"]}}
    write_results(RESULTS / "optimizer_cpu.json", out)
    for name, m in med.items():
        print(f"{name:8} optimizer step {m['optimizer_step_ms']:6.2f} ms, "
              f"training step {m['training_step_ms']:6.2f} ms")
    r = out["ratio_default_over_fused"]
    print(f"default / fused: optimizer step {r['optimizer_step_ms']:.2f}x, "
          f"training step {r['training_step_ms']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
