"""The two phases of HVD (Algorithm 1): phase 1 trains V and the hierarchical Q (target copy by
EMA); phase 2 freezes them, computes every sample's per-level weights once, and trains the
policy with the reweighted loss. Each step is one short function over a gathered batch.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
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

    def __init__(self, run_dir: Path | None, loggers: list[str] | tuple[str, ...] = ()):
        self.dir = run_dir / "logs" if run_dir is not None and is_main_process() else None
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.history: list[dict] = []
        self.sinks = [_external_sink(name, self.dir) for name in loggers] if self.dir else []

    def truncate_after(self, phase: str, step: int) -> None:
        """On resume: drop the records a killed run wrote after its last checkpoint."""
        if self.dir is None or not (self.dir / "metrics.jsonl").is_file():
            return
        order = {name: i for i, name in enumerate(PHASE_ORDER)}
        limit = (order[phase], step)
        lines = (self.dir / "metrics.jsonl").read_text().splitlines()
        records = [json.loads(x) for x in lines if x]
        keep = [r for r in records if (order.get(r["phase"], 0), r["step"]) <= limit]
        (self.dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in keep))
        for name in PHASE_ORDER:
            path = self.dir / f"{name}.csv"
            path.unlink(missing_ok=True)
            rows = [r for r in keep if r["phase"] == name]
            if rows:
                with open(path, "w", newline="") as f:
                    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                    writer.writeheader()
                    writer.writerows(rows)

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
        scalars = {f"{record['phase']}/{k}": v for k, v in record.items()
                   if isinstance(v, int | float) and not isinstance(v, bool) and k != "step"}
        for sink in self.sinks:
            sink(scalars, record["step"])


def _external_sink(name: str, log_dir: Path):
    """TensorBoard or Weights & Biases, beside the CSV/JSONL logs (HVDConfig.loggers; the
    config checked that the package is installed before the run started)."""
    if name == "tensorboard":
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir=str(log_dir / "tensorboard"))

        def to_tensorboard(scalars: dict, step: int) -> None:
            for key, value in scalars.items():
                writer.add_scalar(key, value, step)
            writer.flush()
        return to_tensorboard
    import wandb

    run = wandb.run or wandb.init(project="hvd-adapters", dir=str(log_dir))
    return lambda scalars, step: run.log(scalars)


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


PHASE_ORDER = ("critics", "weights", "policy")


# ---- stopping: SIGINT, a non-finite loss, and the test-only kill switch --------------------
class TrainingStopped(RuntimeError):
    """Training stopped before the end of a phase; a checkpoint of `step` was written."""

    def __init__(self, message: str, phase: str, step: int, checkpoint: Path | None = None):
        super().__init__(message)
        self.phase, self.step, self.checkpoint = phase, step, checkpoint


class Interrupted(TrainingStopped):
    """SIGINT: the state after the last completed step was saved; `--resume` continues."""


class NonFiniteLoss(TrainingStopped):
    """A NaN/inf loss or gradient: the last good state was saved, the bad step not applied."""


_STOP = {"requested": False}


@contextmanager
def stop_on_sigint():
    """While active, SIGINT asks the training loop to save a checkpoint and stop (a second
    SIGINT interrupts at once)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        if _STOP["requested"]:
            raise KeyboardInterrupt
        _STOP["requested"] = True

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _STOP["requested"] = False


def _stop_after() -> tuple[str, int] | None:
    """HVD_STOP_AFTER_STEP=phase:step (tests only): die like SIGKILL after that step."""
    value = os.environ.get("HVD_STOP_AFTER_STEP")
    if not value:
        return None
    phase, step = value.split(":")
    return phase, int(step)


# ---- distributed (torchrun / accelerate launch; gloo on CPU) ------------------------------
def dist_info() -> tuple[int, int]:
    """(rank, world size); (0, 1) outside torch.distributed."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main_process() -> bool:
    return dist_info()[0] == 0


def shard(idx: torch.Tensor) -> torch.Tensor:
    """This rank's contiguous share of a global batch (the whole batch on one process)."""
    rank, world = dist_info()
    if world == 1:
        return idx
    return torch.tensor_split(idx, world)[rank]


def _all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    import torch.distributed as dist

    out = values.detach().clone().double()
    dist.all_reduce(out)
    return out


def _rank_rng(seed: int, phase: str, step: int) -> None:
    """Under DDP each rank draws its own noise, from an RNG reseeded every step from
    (seed, phase, rank, step): a resumed DDP run draws what the uninterrupted one drew."""
    rank, world = dist_info()
    if world > 1:
        torch.manual_seed(stream_seed(seed, f"{phase}-rank{rank}", step))


# ---- the sample stream: a pure function of (seed, phase, step) ----------------------------
def stream_seed(seed: int, phase: str, epoch: int) -> int:
    digest = hashlib.sha256(f"hvd:{seed}:{phase}:{epoch}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def sample_indices(pool: torch.Tensor, batch_size: int, seed: int, phase: str,
                   start_step: int = 0) -> Iterator[torch.Tensor]:
    """Endless shuffled epochs over `pool` (indices of the samples a phase trains on).

    Epoch e's order is a permutation drawn from a generator seeded by (seed, phase, e), so the
    batch of step s depends on (seed, phase, s) only: a resumed run at step s re-creates
    exactly the batches an uninterrupted run would have drawn. An epoch is
    max(len(pool) // batch_size, 1) batches (the remainder is dropped; a pool smaller than
    one batch is yielded whole).
    """
    n = len(pool)
    per_epoch = max(n // batch_size, 1)
    epoch, position = divmod(start_step, per_epoch)
    while True:
        gen = torch.Generator().manual_seed(stream_seed(seed, phase, epoch))
        order = pool[torch.randperm(n, generator=gen)]
        for b in range(position, per_epoch):
            yield order if n < batch_size else order[b * batch_size:(b + 1) * batch_size]
        position, epoch = 0, epoch + 1


def _grad_norm(params) -> torch.Tensor:
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.nn.utils.get_total_norm(grads)


def _finish_step(phase: str, done: int, total: int, cfg: HVDConfig, on_save,
                 stop_after) -> None:
    """After a step: checkpoint every save_every steps, honour SIGINT, the test kill switch."""
    if on_save is not None and cfg.save_every and done % cfg.save_every == 0 and done < total:
        on_save(phase, done)
    rank, world = dist_info()
    stop = _STOP["requested"]
    if world > 1:  # every rank stops at the same step
        stop = bool(_all_reduce_sum(torch.tensor([float(stop)]))[0] > 0)
    if stop and done < total:
        path = on_save(phase, done) if on_save is not None else None
        raise Interrupted(f"interrupted at {phase} step {done}; a checkpoint was saved"
                          + (f" at {path}; continue with --resume" if path else ""),
                          phase, done, path)
    if stop_after == (phase, done):
        os._exit(137)


def _non_finite(phase: str, step: int, what: str, stats: dict, on_save,
                rng_before: torch.Tensor) -> None:
    torch.set_rng_state(rng_before)  # the checkpoint is the state before the bad step
    path = on_save(phase, step) if on_save is not None and step > 0 else None
    shown = {k: v for k, v in stats.items() if k.startswith("loss")}
    raise NonFiniteLoss(
        f"{phase} step {step + 1}: the {what} is not finite ({shown}); the step was not applied"
        + (f"; the last good state (step {step}) is saved at {path}" if path else "")
        + ". Check the data for outliers, lower the learning rate, or lower alpha/w_max",
        phase, step, path)


class CriticLoss(torch.nn.Module):
    """Q and V as one module whose forward is the phase-1 loss (so DDP hooks fire)."""

    def __init__(self, q: HierarchicalQNetwork, v: ValueNetwork):
        super().__init__()
        self.q, self.v = q, v

    def forward(self, q_target, batch: dict, cfg: HVDConfig):
        return critic_losses(self.q, q_target, self.v, batch, cfg)


class PolicyLoss(torch.nn.Module):
    """The adapter as a module whose forward is per_element_loss (so DDP hooks fire)."""

    def __init__(self, adapter):
        super().__init__()
        self.adapter = adapter

    def forward(self, batch: dict) -> torch.Tensor:
        return self.adapter.per_element_loss(batch)


def _ddp(module: torch.nn.Module, find_unused: bool) -> torch.nn.Module:
    if dist_info()[1] == 1:
        return module
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(module, find_unused_parameters=find_unused)


def critic_losses(q: HierarchicalQNetwork, q_target: HierarchicalQNetwork, v: ValueNetwork,
                  batch: dict, cfg: HVDConfig) -> tuple[torch.Tensor, dict]:
    """L_Q (Eq. 5) against the chunk target (Eq. 4) + L_V (Eq. 6) against the target copy.

    `u_clipped` is the share of alpha*u above objectives.U_CLIP, where Eq. 6 continues as its
    tangent (the overflow guard) instead of the exponential.
    """
    with torch.no_grad():
        next_value = v(batch["next_obs"])
        target = objectives.chunk_td_target(batch["chunk_return"], next_value,
                                            batch["terminal"], batch["discount"])
        if cfg.mc_mix > 0:
            target = objectives.mixed_target(target, batch["mc_return"], batch["mc_discount"],
                                             v(batch["episode_end_obs"]), cfg.mc_mix)
        q_tgt = q_target(batch["obs"], batch["chunk_actions"])
    q_values = q(batch["obs"], batch["chunk_actions"])
    value = v(batch["obs"])
    loss_q = objectives.q_loss(q_values, target)
    loss_v = objectives.value_loss(q_tgt, value, cfg.alpha)
    u = q_tgt - value.detach().unsqueeze(-1)
    stats = {"loss_q": loss_q.item(), "loss_v": loss_v.item(), "target_mean": target.mean().item(),
             "v_mean": value.mean().item(),
             "u_clipped": (cfg.alpha * u > objectives.U_CLIP).float().mean().item()}
    for i, name in enumerate(q.hierarchy.names):
        stats[f"q_{name}_mean"] = q_values[:, i].mean().item()
        stats[f"adv_{name}_mean"] = (q_tgt[:, i] - value).mean().item()
    return loss_q + loss_v, stats


def fit_critics(q, q_target, v, batches: BatchMaker, cfg: HVDConfig, log: RunLog,
                optimizer: torch.optim.Optimizer, scheduler, start_step: int = 0,
                on_save=None) -> None:
    """Phase 1. `on_save(phase, step) -> Path` writes a checkpoint (every save_every steps, on
    SIGINT, and of the last good state on a non-finite loss). Under torch.distributed each
    rank trains on its shard of every global batch and DDP averages the gradients."""
    q.train()
    v.train()
    _, world = dist_info()
    model = _ddp(CriticLoss(q, v), find_unused=False)
    # a truncated episode's last frame has no state after it, hence no TD target (DESIGN item 1)
    pool = batches.windows.has_target.nonzero().squeeze(1)
    stream = sample_indices(pool, cfg.critic_batch_size, cfg.seed, "critics", start_step)
    params = list(q.parameters()) + list(v.parameters())
    stop_after = _stop_after()
    bar = tqdm(range(start_step, cfg.critic_steps), desc="phase 1: critics", unit="step",
               disable=not cfg.progress or not is_main_process(), initial=start_step,
               total=cfg.critic_steps)
    started = time.perf_counter()
    for step in bar:
        _rank_rng(cfg.seed, "critics", step)
        rng_before = torch.get_rng_state()
        batch = batches.critic_batch(shard(next(stream)), monte_carlo=cfg.mc_mix > 0)
        loss, stats = model(q_target, batch, cfg)
        loss_value = loss.detach()
        stats["loss"] = loss_value.item()
        if world > 1:  # every stat is a mean over an equal shard: average them for the log
            names = sorted(stats)
            means = _all_reduce_sum(torch.tensor([stats[k] for k in names])) / world
            stats = dict(zip(names, means.tolist(), strict=True))
            loss_value = torch.tensor(stats["loss"])
        if not torch.isfinite(loss_value):
            _non_finite("critics", step, "critic loss", stats, on_save, rng_before)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = _grad_norm(params)
        if not torch.isfinite(grad_norm):
            _non_finite("critics", step, "critic gradient", {"loss": loss_value.item()},
                        on_save, rng_before)
        optimizer.step()
        scheduler.step()
        objectives.ema_update(q_target, q, cfg.tau)
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.critic_steps:
            elapsed = time.perf_counter() - started
            log.log({"phase": "critics", "step": done, "lr": scheduler.get_last_lr()[0],
                     "samples_per_s": (done - start_step) * cfg.critic_batch_size / elapsed,
                     "grad_norm": grad_norm.item(), **stats})
            bar.set_postfix(loss_q=f"{stats['loss_q']:.4f}", loss_v=f"{stats['loss_v']:.4f}")
        _finish_step("critics", done, cfg.critic_steps, cfg, on_save, stop_after)


@torch.no_grad()
def compute_advantages(q_target: HierarchicalQNetwork, v: ValueNetwork, batches: BatchMaker,
                       batch_size: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """u_i = Q_target_i(s, a_{<=i}) - V(s) for every sample of the dataset, [N, L], and V(s),
    [N] (for HVDConfig.value_baseline).

    A chunk without a TD target (a truncated episode's last frame) was never fitted: its
    advantage is 0, no evidence either way."""
    q_target.eval()
    v.eval()
    out, values = [], []
    n = batches.data.num_frames
    for start in range(0, n, batch_size):
        idx = torch.arange(start, min(start + batch_size, n))
        batch = batches.critic_batch(idx)
        value = v(batch["obs"])
        out.append(q_target(batch["obs"], batch["chunk_actions"]) - value.unsqueeze(-1))
        values.append(value)
    advantages = torch.cat(out).cpu()
    return advantages * batches.windows.has_target.unsqueeze(1), torch.cat(values).cpu()


def advantage_weights(advantages: torch.Tensor, cfg: HVDConfig,
                      values: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Per-level weights [N, L] of every sample, once (critics are frozen in phase 2), by the
    run's weighting settings (HVDConfig.weighting_settings), + their stats.

    0. with value_baseline kappa < 1, u_i + (1 - kappa) (V(s) - mean V) (`values`: V(s), [N]),
       i.e. Q_i compared with kappa V(s) + (1 - kappa) mean V;
    1. advantages u [N, L]: as they are, divided by each level's std ("std"), or centred and
       divided ("standardize");
    2. a weight function of alpha_w * u: Eq. 7 ("eq7"), AWR's exp ("exp") or the filter
       1[u > 0]; alpha_w is weight_alpha, alpha (Eq. 6's temperature, the paper's tie), or per
       level the temperature whose weights have an effective sample size of target_ess * N;
    3. clipped at w_max; with weight_normalization "mean", each level scaled to mean 1.
    """
    settings = cfg.weighting_settings()
    u = advantages.float()
    if settings["value_baseline"] < 1:
        if values is None:
            raise ValueError("value_baseline < 1 needs the values V(s) cached with the "
                             "advantages; this run's phase 1 predates them: train its critics "
                             "again (hvd-wrap critics)")
        centred = (values.float() - values.float().mean()).unsqueeze(1)
        u = u + (1.0 - settings["value_baseline"]) * centred
    if settings["advantage_normalization"] == "std":
        u = u / u.std(dim=0, keepdim=True).clamp(min=1e-8)
    elif settings["advantage_normalization"] == "standardize":
        u = (u - u.mean(dim=0, keepdim=True)) / u.std(dim=0, keepdim=True).clamp(min=1e-8)
    function = settings["weight_function"]
    levels = u.shape[1]
    if function == "filter":
        temperature = torch.full((levels,), float("nan"))
    elif settings["target_ess"] is not None:
        temperature = torch.tensor([ess_temperature(u[:, i], function, settings["target_ess"])
                                    for i in range(levels)])
    else:
        alpha_w = settings["weight_alpha"] if settings["weight_alpha"] is not None else cfg.alpha
        temperature = torch.full((levels,), float(alpha_w))
    unclipped = _weight_function(u, function, temperature, float("inf"))
    weights = unclipped.clamp(max=cfg.w_max)
    clipped = (unclipped >= cfg.w_max).float()
    if settings["weight_normalization"] == "mean":
        weights = weights / weights.mean(dim=0, keepdim=True).clamp(min=1e-12)
    return weights, {"fraction_clipped": clipped.mean().item(),
                     "fraction_clipped_by_level": clipped.mean(dim=0).tolist(),
                     "weight_alpha_by_level": temperature.tolist(), **settings}


def _weight_function(u: torch.Tensor, function: str, alpha: torch.Tensor, w_max: float
                     ) -> torch.Tensor:
    if function == "filter":
        return objectives.filter_weights(u)
    if function == "exp":
        return objectives.exp_advantage_weights(u, alpha, w_max)
    return objectives.advantage_weights(u, alpha, w_max)


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """Kish's ESS as a share of the samples, per column: (sum w)^2 / (N sum w^2), in (0, 1]."""
    w = weights.double()
    return (w.sum(0) ** 2 / (len(w) * (w * w).sum(0)).clamp(min=1e-300)).float()


def ess_temperature(u: torch.Tensor, function: str, target: float,
                    lo: float = 1e-3, hi: float = 1e3, iterations: int = 60) -> float:
    """The temperature alpha_w whose weights of u [N] reach ESS/N = target, by bisection in
    log alpha. ESS is computed from log-weights, unclipped (ESS falls monotonically as alpha
    grows only without the w_max and overflow clips); the run's stats show the ESS the clipped
    weights reach. Where even `hi` keeps ESS above the target (equal advantages), `hi` is
    returned."""
    z = u.double()

    def ess(alpha: float) -> float:
        log_w = _log_weight(alpha * z, function)
        n = torch.tensor(float(len(z)), dtype=torch.float64)
        return torch.exp(2 * torch.logsumexp(log_w, 0) - torch.log(n)
                         - torch.logsumexp(2 * log_w, 0)).item()

    if ess(hi) >= target:
        return hi
    if ess(lo) <= target:
        return lo
    log_lo, log_hi = math.log(lo), math.log(hi)
    for _ in range(iterations):
        mid = 0.5 * (log_lo + log_hi)
        if ess(math.exp(mid)) > target:
            log_lo = mid
        else:
            log_hi = mid
    return math.exp(0.5 * (log_lo + log_hi))


def _log_weight(x: torch.Tensor, function: str) -> torch.Tensor:
    """log of the weight function at x = alpha_w * u, up to a constant: exp -> x; Eq. 7 ->
    log|expm1(x) / x| (stable for large |x|; its alpha^2 factor cancels in the ESS)."""
    if function == "exp":
        return x
    small = x.abs() < 1e-4
    safe = torch.where(small, torch.ones_like(x), x)
    positive = safe + torch.log(-torch.expm1(-safe)) - torch.log(safe)  # x > 0
    negative = torch.log(-torch.expm1(safe)) - torch.log(-safe)  # x < 0
    return torch.where(small, x / 2, torch.where(safe > 0, positive, negative))


# Below this weight std on every level the weights cannot change what phase 2 learns much.
FLAT_WEIGHT_STD = 0.05


def weight_diagnostics(advantages: torch.Tensor, weights: torch.Tensor, source: torch.Tensor,
                       level_names: tuple[str, ...], clip_stats: dict) -> dict:
    """Per level: advantage and weight mean/std, overall and per data source, the clipped share,
    the temperature used, the ESS; and whether the weights are nearly flat."""
    ess = effective_sample_size(weights)
    out: dict = {"fraction_clipped": clip_stats["fraction_clipped"], "levels": {},
                 "settings": {k: clip_stats[k] for k in clip_stats
                              if k not in ("fraction_clipped", "fraction_clipped_by_level",
                                           "weight_alpha_by_level")}}
    for i, name in enumerate(level_names):
        alpha_w = clip_stats["weight_alpha_by_level"][i]
        level = {"adv_mean": advantages[:, i].mean().item(),
                 "adv_std": advantages[:, i].std().item(),
                 "weight_mean": weights[:, i].mean().item(),
                 "weight_std": weights[:, i].std().item(),
                 "fraction_clipped": clip_stats["fraction_clipped_by_level"][i],
                 "weight_alpha": None if math.isnan(alpha_w) else alpha_w,
                 "ess": ess[i].item(), "weight_mean_by_source": {}}
        for sid, sname in SOURCE_NAMES.items():
            mask = source == sid
            if mask.any():
                level["weight_mean_by_source"][sname] = weights[mask, i].mean().item()
        out["levels"][name] = level
    out["nearly_flat"] = bool((weights.std(dim=0) < FLAT_WEIGHT_STD).all())
    return out


def fit_policy(adapter, batches: BatchMaker, pool: torch.Tensor, element_weights_of, is_expert,
               cfg: HVDConfig, beta: float, log: RunLog, optimizer, scheduler,
               start_step: int = 0, on_save=None) -> None:
    """Phase 2: L = L_RL + beta L_BC (Eq. 8-10) over the samples in `pool`.

    `element_weights_of(idx)` gives W [B, T, D] for samples idx (cached Eq. 7 weights, or ones
    for the IL baselines); `is_expert` [N] bool marks D^E. Under torch.distributed each rank
    takes its shard of every global batch; both means of Eq. 10 are rescaled to the global
    batch's element counts, so the averaged gradient is the single-process one.
    """
    adapter.train()
    _, world = dist_info()
    model = _ddp(PolicyLoss(adapter), find_unused=True)
    stream = sample_indices(pool, cfg.policy_batch_size, cfg.seed, "policy", start_step)
    stop_after = _stop_after()
    bar = tqdm(range(start_step, cfg.policy_steps), desc="phase 2: policy", unit="step",
               disable=not cfg.progress or not is_main_process(), initial=start_step,
               total=cfg.policy_steps)
    started = time.perf_counter()
    params = list(adapter.trainable_parameters())
    for step in bar:
        _rank_rng(cfg.seed, "policy", step)
        rng_before = torch.get_rng_state()
        idx = shard(next(stream))
        batch = batches.policy_batch(idx)
        elements = model(batch)
        mask = adapter.loss_mask(batch)
        expert = is_expert[idx].to(elements.device)
        loss, l_rl, l_bc = objectives.policy_loss(
            elements, element_weights_of(idx).to(elements.device), expert, beta, mask)
        if world > 1:
            m = (mask if mask is not None else torch.ones_like(elements)).to(elements.dtype)
            local = torch.stack([m.sum(), (m * expert.to(m.dtype).view(-1, 1, 1)).sum()])
            total = _all_reduce_sum(local).to(elements.dtype).clamp(min=1)
            scale = local * world / total
            l_rl, l_bc = l_rl * scale[0], l_bc * scale[1]
            loss = l_rl + beta * l_bc
            logged = _all_reduce_sum(torch.stack([loss.detach(), l_rl.detach(), l_bc.detach()]))
            logged = (logged / world).float()
        else:
            logged = torch.stack([loss.detach(), l_rl.detach(), l_bc.detach()])
        stats = {"loss": logged[0].item(), "loss_rl": logged[1].item(), "loss_bc": logged[2].item()}
        if not torch.isfinite(logged).all():
            _non_finite("policy", step, "policy loss", stats, on_save, rng_before)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, 10.0)
        if not torch.isfinite(grad_norm):
            _non_finite("policy", step, "policy gradient", stats, on_save, rng_before)
        optimizer.step()
        scheduler.step()
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.policy_steps:
            elapsed = time.perf_counter() - started
            log.log({"phase": "policy", "step": done, "lr": scheduler.get_last_lr()[0], **stats,
                     "grad_norm": grad_norm.item(),
                     "samples_per_s": (done - start_step) * cfg.policy_batch_size / elapsed})
            bar.set_postfix(loss=f"{stats['loss']:.4f}")
        _finish_step("policy", done, cfg.policy_steps, cfg, on_save, stop_after)
