"""The optimiser and learning-rate schedule both phases train with (phase 1: Q and V; phase 2: the
adapter's parameters with its own defaults, engine.Trainer)."""

from __future__ import annotations

import math

import torch


def make_optimizer(params, lr: float, weight_decay: float, betas=(0.9, 0.95), eps: float = 1e-8,
                   ) -> torch.optim.Optimizer:
    """AdamW, fused where every parameter allows it (one kernel per step instead of PyTorch's
    CPU default, a Python loop over tensors: on DP's cpu U-Net the optimizer step is 3x faster
    and the whole training step 1.18x, benchmarks/results/optimizer_cpu.json)."""
    params = list(params)
    return torch.optim.AdamW(params, lr=lr, betas=tuple(betas), eps=eps,
                             weight_decay=weight_decay, fused=_fusable(params) or None)


def _fusable(params: list[torch.Tensor]) -> bool:
    """PyTorch's fused AdamW takes floating tensors on the CPU or CUDA, all of one device type."""
    kinds = {p.device.type for p in params}
    return len(kinds) == 1 and kinds <= {"cpu", "cuda"} and all(
        p.dtype in (torch.float32, torch.float64, torch.float16, torch.bfloat16) for p in params)


def cosine_schedule(optimizer: torch.optim.Optimizer, warmup: int, total: int,
                    min_lr_ratio: float = 0.0) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up, then cosine decay to min_lr_ratio * lr (the paper's 'cosine' schedule)."""
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(warmup, 1)
        progress = min(1.0, (step - warmup) / max(total - warmup, 1))
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
