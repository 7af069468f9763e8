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


class ParameterEMA:
    """An exponential moving average of parameters, the weights Diffusion Policy evaluates
    (Chi et al. 2023, diffusers' EMAModel): after the optimiser's step t (0-based),
    shadow <- d_t shadow + (1 - d_t) theta with d_t = min(max_decay, 1 - (1 + t)^-0.75), so the
    first step copies the weights and the average's horizon grows with training."""

    POWER = 0.75  # diffusers EMAModel's power for runs of under ~1M steps

    def __init__(self, params, max_decay: float):
        self.params = list(params)
        self.max_decay = max_decay
        self.shadow = [p.detach().clone() for p in self.params]
        self.steps = 0  # updates so far (= the optimiser's steps in the phase)

    def decay(self, step: int) -> float:
        return min(self.max_decay, 1.0 - (1.0 + step) ** -self.POWER)

    @torch.no_grad()
    def update(self) -> None:
        weight = 1.0 - self.decay(self.steps)
        torch._foreach_lerp_(self.shadow, [p.detach() for p in self.params], weight)
        self.steps += 1

    @torch.no_grad()
    def copy_to_params(self) -> None:
        """Put the average into the parameters (the end of the phase: the run's policy)."""
        for param, average in zip(self.params, self.shadow, strict=True):
            param.copy_(average)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {f"shadow.{i}": s for i, s in enumerate(self.shadow)}

    def load(self, tensors: dict[str, torch.Tensor], steps: int) -> None:
        """Restore the average of a mid-phase checkpoint (state_tensors' files, its step)."""
        if len(tensors) != len(self.shadow) or any(
                tensors.get(f"shadow.{i}") is None or tensors[f"shadow.{i}"].shape != s.shape
                for i, s in enumerate(self.shadow)):
            raise ValueError(f"the checkpoint's policy average holds {len(tensors)} tensors that "
                             f"do not match the policy's {len(self.shadow)} parameters")
        with torch.no_grad():
            for i, s in enumerate(self.shadow):
                s.copy_(tensors[f"shadow.{i}"])
        self.steps = steps
