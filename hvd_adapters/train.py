"""The two phases of HVD (Algorithm 1): phase 1 trains V and the hierarchical Q (target copy by
EMA); phase 2 freezes them, computes every sample's per-level weights once, and trains the
policy with the reweighted loss. Each step is one short function over a gathered batch.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import torch
from tqdm.auto import tqdm

from hvd_adapters import objectives
from hvd_adapters.config import HVDConfig
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork
from hvd_adapters.data.offline import SOURCE_NAMES
from hvd_adapters.data.windows import BatchMaker


class RunLog:
    """Metrics to `logs/metrics.jsonl` and `logs/metrics.csv` (one CSV per phase)."""

    def __init__(self, run_dir: Path | None):
        self.dir = run_dir / "logs" if run_dir is not None else None
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.history: list[dict] = []

    def log(self, record: dict) -> None:
        record = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in record.items()}
        self.history.append(record)
        if self.dir is None:
            return
        with open(self.dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        path = self.dir / f"{record['phase']}.csv"
        new = not path.exists()
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(record))
            if new:
                writer.writeheader()
            writer.writerow(record)


def make_optimizer(params, lr: float, weight_decay: float, betas=(0.9, 0.95), eps: float = 1e-8,
                   ) -> torch.optim.Optimizer:
    return torch.optim.AdamW(list(params), lr=lr, betas=tuple(betas), eps=eps,
                             weight_decay=weight_decay)


def cosine_schedule(optimizer: torch.optim.Optimizer, warmup: int, total: int,
                    min_lr_ratio: float = 0.0) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up, then cosine decay to min_lr_ratio * lr (the paper's 'cosine' schedule)."""
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(warmup, 1)
        progress = min(1.0, (step - warmup) / max(total - warmup, 1))
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def sample_indices(pool: torch.Tensor, batch_size: int, generator: torch.Generator) -> Iterator[torch.Tensor]:
    """Endless shuffled epochs over `pool` (indices of the samples a phase trains on)."""
    while True:
        order = pool[torch.randperm(len(pool), generator=generator)]
        for start in range(0, len(order) - batch_size + 1, batch_size):
            yield order[start:start + batch_size]
        if len(order) < batch_size:
            yield order


def critic_losses(q: HierarchicalQNetwork, q_target: HierarchicalQNetwork, v: ValueNetwork,
                  batch: dict, cfg: HVDConfig) -> tuple[torch.Tensor, dict]:
    """L_Q (Eq. 5) against the chunk target (Eq. 4) + L_V (Eq. 6) against the target copy."""
    with torch.no_grad():
        next_value = v(batch["next_obs"])
        target = objectives.chunk_td_target(batch["chunk_return"], next_value,
                                            batch["terminal"], batch["discount"])
        q_tgt = q_target(batch["obs"], batch["chunk_actions"])
    q_values = q(batch["obs"], batch["chunk_actions"])
    value = v(batch["obs"])
    loss_q = objectives.q_loss(q_values, target)
    loss_v = objectives.value_loss(q_tgt, value, cfg.alpha)
    stats = {"loss_q": loss_q.item(), "loss_v": loss_v.item(), "target_mean": target.mean().item(),
             "v_mean": value.mean().item()}
    for i, name in enumerate(q.hierarchy.names):
        stats[f"q_{name}_mean"] = q_values[:, i].mean().item()
        stats[f"adv_{name}_mean"] = (q_tgt[:, i] - value).mean().item()
    return loss_q + loss_v, stats


def fit_critics(q, q_target, v, batches: BatchMaker, cfg: HVDConfig, log: RunLog,
                optimizer: torch.optim.Optimizer, scheduler, generator: torch.Generator,
                start_step: int = 0, on_save=None) -> None:
    q.train()
    v.train()
    pool = torch.arange(batches.data.num_frames)
    stream = sample_indices(pool, cfg.critic_batch_size, generator)
    bar = tqdm(range(start_step, cfg.critic_steps), desc="phase 1: critics", unit="step",
               disable=not cfg.progress, initial=start_step, total=cfg.critic_steps)
    started = time.perf_counter()
    for step in bar:
        loss, stats = critic_losses(q, q_target, v, batches.critic_batch(next(stream)), cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        objectives.ema_update(q_target, q, cfg.tau)
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.critic_steps:
            elapsed = time.perf_counter() - started
            log.log({"phase": "critics", "step": done, "lr": scheduler.get_last_lr()[0],
                     "samples_per_s": (done - start_step) * cfg.critic_batch_size / elapsed,
                     **stats})
            bar.set_postfix(loss_q=f"{stats['loss_q']:.4f}", loss_v=f"{stats['loss_v']:.4f}")
        if on_save is not None and cfg.save_every and done % cfg.save_every == 0:
            on_save("critics", done)


@torch.no_grad()
def compute_advantages(q_target: HierarchicalQNetwork, v: ValueNetwork, batches: BatchMaker,
                       batch_size: int = 256) -> torch.Tensor:
    """u_i = Q_target_i(s, a_{<=i}) - V(s) for every sample of the dataset: [N, L]."""
    q_target.eval()
    v.eval()
    out = []
    n = batches.data.num_frames
    for start in range(0, n, batch_size):
        idx = torch.arange(start, min(start + batch_size, n))
        batch = batches.critic_batch(idx)
        out.append(q_target(batch["obs"], batch["chunk_actions"]) - v(batch["obs"]).unsqueeze(-1))
    return torch.cat(out).cpu()


def advantage_weights(advantages: torch.Tensor, cfg: HVDConfig) -> tuple[torch.Tensor, dict]:
    """Eq. 7 on every sample, once (critics are frozen in phase 2): weights [N, L] + stats."""
    u = advantages
    if cfg.advantage_normalization == "std":
        u = u / u.std(dim=0, keepdim=True).clamp(min=1e-8)
    weights = objectives.advantage_weights(u, cfg.alpha, cfg.w_max)
    clipped = objectives.advantage_weights(u, cfg.alpha, float("inf")) >= cfg.w_max
    return weights, {"fraction_clipped": clipped.float().mean().item()}


def weight_diagnostics(advantages: torch.Tensor, weights: torch.Tensor, source: torch.Tensor,
                       level_names: tuple[str, ...], clip_stats: dict) -> dict:
    """Per level: advantage and weight mean/std, overall and per data source."""
    out: dict = {"fraction_clipped": clip_stats["fraction_clipped"], "levels": {}}
    for i, name in enumerate(level_names):
        level = {"adv_mean": advantages[:, i].mean().item(), "adv_std": advantages[:, i].std().item(),
                 "weight_mean": weights[:, i].mean().item(), "weight_std": weights[:, i].std().item(),
                 "weight_mean_by_source": {}}
        for sid, sname in SOURCE_NAMES.items():
            mask = source == sid
            if mask.any():
                level["weight_mean_by_source"][sname] = weights[mask, i].mean().item()
        out["levels"][name] = level
    return out


def fit_policy(adapter, batches: BatchMaker, pool: torch.Tensor, element_weights_of, is_expert,
               cfg: HVDConfig, beta: float, log: RunLog, optimizer, scheduler,
               generator: torch.Generator, start_step: int = 0, on_save=None) -> None:
    """Phase 2: L = L_RL + beta L_BC (Eq. 8-10) over the samples in `pool`.

    `element_weights_of(idx)` gives W [B, T, D] for samples idx (cached Eq. 7 weights, or ones
    for the IL baselines); `is_expert` [N] bool marks D^E.
    """
    adapter.train()
    stream = sample_indices(pool, cfg.policy_batch_size, generator)
    bar = tqdm(range(start_step, cfg.policy_steps), desc="phase 2: policy", unit="step",
               disable=not cfg.progress, initial=start_step, total=cfg.policy_steps)
    started = time.perf_counter()
    params = list(adapter.trainable_parameters())
    for step in bar:
        idx = next(stream)
        batch = batches.policy_batch(idx)
        elements = adapter.per_element_loss(batch)
        loss, l_rl, l_bc = objectives.policy_loss(
            elements, element_weights_of(idx).to(elements.device),
            is_expert[idx].to(elements.device), beta, adapter.loss_mask(batch))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        optimizer.step()
        scheduler.step()
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.policy_steps:
            elapsed = time.perf_counter() - started
            log.log({"phase": "policy", "step": done, "lr": scheduler.get_last_lr()[0],
                     "loss": loss.item(), "loss_rl": l_rl.item(), "loss_bc": l_bc.item(),
                     "samples_per_s": (done - start_step) * cfg.policy_batch_size / elapsed})
            bar.set_postfix(loss=f"{loss.item():.4f}")
        if on_save is not None and cfg.save_every and done % cfg.save_every == 0:
            on_save("policy", done)
