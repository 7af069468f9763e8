"""The training engine: HVD's two phases (Algorithm 1) run over an HVDPolicy, apart from it.

HVDPolicy (wrap.py) is what a trained policy is: its adapter, hierarchy, normaliser, critics and
cached advantages, and its inference. The Trainer here is how one is trained on a dataset: it
builds the critics, the optimisers and schedules of both phases, restores them on resume and
decides when a checkpoint is written, handing the phase's training state (optimiser, schedule)
to `checkpoint.save_checkpoint` explicitly. training.train runs it inside a run folder.

Both phases run through one loop, `run_phase`, over a `Phase`: what differs between them (the
samples, the loss of a shard, clipping, the EMA of the target Q) is the Phase's; what they share
(progress bar, per-step RNG, the non-finite guard, checkpoints, SIGINT, the log) is the loop's.

    phase 1 (critic_phase): L_Q (Eq. 5) + L_V (Eq. 6), then the target Q's EMA; afterwards every
        sample's advantages are computed once and cached (weights.compute_advantages)
    phase 2 (policy_phase): L = L_RL + beta L_BC (Eq. 8-10) with the cached weights (Eq. 7),
        or the backbone's own loss given advantage indicators: what phase 2 trains on is the
        run's extraction method's (hvd_adapters/extraction/, PolicyTargets)
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from hvd_adapters import checkpoint as ckpt
from hvd_adapters import objectives
from hvd_adapters.config import HVDConfig
from hvd_adapters.critic_diagnostics import critic_diagnostics, holdout_episodes
from hvd_adapters.critics.build import build_critics
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork
from hvd_adapters.data.offline import OfflineData, load_lerobot_dataset
from hvd_adapters.data.windows import BatchMaker, build_chunk_windows
from hvd_adapters.distributed import (
    all_reduce_sum,
    dist_info,
    is_main_process,
    shard,
    wrap_module,
)
from hvd_adapters.extraction import ExtractionContext, PolicyTargets, get_method
from hvd_adapters.extraction.conditioned import indicator_diagnostics, sample_indicators
from hvd_adapters.objectives import per_element_weights
from hvd_adapters.optim import ParameterEMA, cosine_schedule, make_optimizer
from hvd_adapters.sampling import sample_indices, stream_seed
from hvd_adapters.stopping import Interrupted, NonFiniteLoss, stop_after_step, stop_requested
from hvd_adapters.weights import (
    compute_advantages,
    critic_losses,
    sample_weights,
    weight_diagnostics,
)

# the phases a run's log holds, in order ("weights": the weight diagnostics after phase 1)
PHASE_ORDER = ("critics", "weights", "policy")


# ---- the log ------------------------------------------------------------------------------
class RunLog:
    """Metrics to `logs/metrics.jsonl` and `logs/<phase>.csv` (one CSV per phase)."""

    def __init__(self, run_dir: Path | None, loggers: list[str] | tuple[str, ...] = ()):
        self.dir = (ckpt.RunFolder(run_dir).logs if run_dir is not None and is_main_process()
                    else None)
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.history: list[dict] = []
        self.sinks = [_external_sink(name, self.dir) for name in loggers] if self.dir else []

    def truncate_after(self, phase: str, step: int) -> None:
        """On resume: drop the records a killed run wrote after its last checkpoint."""
        metrics = self.dir / ckpt.METRICS_JSONL if self.dir is not None else None
        if metrics is None or not metrics.is_file():
            return
        order = {name: i for i, name in enumerate(PHASE_ORDER)}
        limit = (order[phase], step)
        lines = metrics.read_text().splitlines()
        records = [json.loads(x) for x in lines if x]
        keep = [r for r in records if (order.get(r["phase"], 0), r["step"]) <= limit]
        metrics.write_text("".join(json.dumps(r) + "\n" for r in keep))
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
        with open(self.dir / ckpt.METRICS_JSONL, "a") as f:
            f.write(json.dumps(record) + "\n")
        path = self.dir / f"{record['phase']}.csv"
        header = None
        if path.exists():  # a resumed run's CSV keeps the columns it was started with
            with open(path, newline="") as f:
                header = next(csv.reader(f), None)
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=header if header and set(header) == set(record)
                                    else list(record))
            if header is None:
                writer.writeheader()
            writer.writerow(record)
        scalars = {f"{record['phase']}/{k}": v for k, v in record.items()
                   if isinstance(v, int | float) and not isinstance(v, bool) and k != "step"}
        for sink in self.sinks:
            sink(scalars, record["step"])


def _external_sink(name: str, log_dir: Path):
    """TensorBoard or Weights & Biases, beside the CSV/JSONL logs (HVDConfig.logger_names(); the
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


# ---- one loop for both phases -------------------------------------------------------------
@dataclass
class Phase:
    """One training phase as `run_phase` runs it.

    `loss(idx)`: the loss of this rank's samples `idx` to back-propagate, and its statistics
    averaged over every rank (what is logged; its "loss*" entries are what the non-finite
    guard checks)."""

    name: str  # "critics" / "policy": names the sample stream, the RNG, the checkpoints
    title: str  # the progress bar's
    what: str  # "critic" / "policy", as errors name it
    steps: int
    batch_size: int  # the global batch
    pool: torch.Tensor  # indices of the samples the phase draws from
    params: list[torch.nn.Parameter]
    loss: Callable[[torch.Tensor], tuple[torch.Tensor, dict]]
    clip_norm: float | None = None  # None: the gradient norm is measured, not clipped
    after_step: Callable[[], None] | None = None
    postfix: tuple[str, ...] = ("loss",)
    pool_probabilities: torch.Tensor | None = None  # None: shuffled epochs; else drawn by these


def run_phase(phase: Phase, cfg: HVDConfig, log: RunLog, optimizer: torch.optim.Optimizer,
              scheduler, start_step: int = 0, on_save=None) -> None:
    """Steps start_step .. phase.steps of `phase`. `on_save(phase, step) -> Path` writes a
    checkpoint: every save_freq steps, on SIGINT, and of the last good state when a loss or
    gradient is not finite (the bad step is not applied)."""
    stream = sample_indices(phase.pool, phase.batch_size, cfg.seed, phase.name, start_step,
                            phase.pool_probabilities)
    stop_after = stop_after_step()
    bar = tqdm(range(start_step, phase.steps), desc=phase.title, unit="step",
               disable=not cfg.progress or not is_main_process(), initial=start_step,
               total=phase.steps)
    started = time.perf_counter()
    for step in bar:
        _rank_rng(cfg.seed, phase.name, step)
        rng_before = torch.get_rng_state()
        loss, stats = phase.loss(shard(next(stream)))
        if not all(math.isfinite(v) for k, v in stats.items() if k.startswith("loss")):
            _non_finite(phase.name, step, f"{phase.what} loss", stats, on_save, rng_before)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if phase.clip_norm is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(phase.params, phase.clip_norm)
        else:
            grad_norm = _grad_norm(phase.params)
        if not torch.isfinite(grad_norm):
            _non_finite(phase.name, step, f"{phase.what} gradient", stats, on_save, rng_before)
        optimizer.step()
        scheduler.step()
        if phase.after_step is not None:
            phase.after_step()
        done = step + 1
        if done % cfg.log_freq == 0 or done == phase.steps:
            elapsed = time.perf_counter() - started
            log.log({"phase": phase.name, "step": done, "lr": scheduler.get_last_lr()[0],
                     **stats, "grad_norm": grad_norm.item(),
                     "samples_per_s": (done - start_step) * phase.batch_size / elapsed})
            bar.set_postfix({k: f"{stats[k]:.4f}" for k in phase.postfix})
        _finish_step(phase.name, done, phase.steps, cfg, on_save, stop_after)


def _rank_rng(seed: int, phase: str, step: int) -> None:
    """Under several ranks each draws its own noise, from an RNG reseeded every step from
    (seed, phase, rank, step): a resumed multi-process run draws what the uninterrupted one
    drew. One process keeps torch's stream as it runs (its checkpoints save its state)."""
    rank, world = dist_info()
    if world > 1:
        torch.manual_seed(stream_seed(seed, f"{phase}-rank{rank}", step))


def _grad_norm(params) -> torch.Tensor:
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.nn.utils.get_total_norm(grads)


def _finish_step(phase: str, done: int, total: int, cfg: HVDConfig, on_save,
                 stop_after) -> None:
    """After a step: checkpoint every save_freq steps, honour SIGINT, the test kill switch."""
    if on_save is not None and cfg.save_freq and done % cfg.save_freq == 0 and done < total:
        on_save(phase, done)
    _, world = dist_info()
    stop = stop_requested()
    if world > 1:  # every rank stops at the same step
        stop = bool(all_reduce_sum(torch.tensor([float(stop)]))[0] > 0)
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
        + ". Check the data for outliers, lower the learning rate, or lower alpha/weight_clip",
        phase, step, path)


# ---- the two phases -----------------------------------------------------------------------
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


def critic_phase(q: HierarchicalQNetwork, q_target: HierarchicalQNetwork, v: ValueNetwork,
                 batches: BatchMaker, cfg: HVDConfig,
                 held_out: torch.Tensor | None = None) -> Phase:
    """Phase 1: Q and V on every sample with a TD target outside the `held_out` episodes
    (bool [E]; critic_diagnostics.holdout_episodes); each rank trains on its shard of the
    global batch, DDP averages the gradients, the statistics (means over equal shards) are
    averaged for the log."""
    q.train()
    v.train()
    _, world = dist_info()
    model = wrap_module(CriticLoss(q, v), find_unused=False)

    def loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict]:
        batch = batches.critic_batch(idx, monte_carlo=cfg.mc_return_mix > 0)
        total, stats = model(q_target, batch, cfg)
        stats["loss"] = total.detach().item()
        if world > 1:
            names = sorted(stats)
            means = all_reduce_sum(torch.tensor([stats[k] for k in names])) / world
            stats = dict(zip(names, means.tolist(), strict=True))
        return total, stats

    # a truncated episode's last frame has no state after it, hence no TD target
    # (docs/ARCHITECTURE.md "The method, precisely", item 1)
    trains = batches.windows.has_target
    if held_out is not None:
        trains = trains & ~held_out[batches.data.episode]
    pool = trains.nonzero().squeeze(1)
    return Phase("critics", "phase 1: critics", "critic", cfg.critic_steps, cfg.critic_batch_size,
                 pool, list(q.parameters()) + list(v.parameters()), loss,
                 after_step=lambda: objectives.ema_update(q_target, q, cfg.target_ema_rate),
                 postfix=("loss_q", "loss_v"))


def policy_phase(adapter, batches: BatchMaker, pool: torch.Tensor, element_weights_of,
                 is_expert: torch.Tensor, cfg: HVDConfig, beta: float,
                 pool_probabilities: torch.Tensor | None = None,
                 ema: ParameterEMA | None = None,
                 condition: torch.Tensor | None = None, condition_dropout: float = 0.0) -> Phase:
    """Phase 2: L = L_RL + beta L_BC (Eq. 8-10) over the samples in `pool`, drawn in shuffled
    epochs or, with `pool_probabilities`, in proportion to them; `ema` (the policy's weight
    average) is updated after every step. `condition` [N, C]: each sample's advantage
    indicators, fed as the batch's "condition", all of a sample's set to 0 (dropped) with
    probability `condition_dropout` (drawn from torch's RNG, which checkpoints save: a resumed
    run drops what the uninterrupted one dropped).

    `element_weights_of(idx)` gives W [B, T, D] for samples idx (cached Eq. 7 weights, or ones
    for the IL baselines); `is_expert` [N] bool marks D^E. Under several ranks both means of
    Eq. 10 are rescaled to the global batch's element counts, so the averaged gradient is the
    single-process one."""
    adapter.train()
    _, world = dist_info()
    model = wrap_module(PolicyLoss(adapter), find_unused=True)

    def loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict]:
        batch = batches.policy_batch(idx)
        if condition is not None:
            kept = (torch.rand(len(idx)) >= condition_dropout).to(condition.dtype)
            batch["condition"] = (condition[idx] * kept.unsqueeze(1)).to(cfg.policy.device)
        elements = model(batch)
        mask = adapter.loss_mask(batch)
        expert = is_expert[idx].to(elements.device)
        total, l_rl, l_bc = objectives.policy_loss(
            elements, element_weights_of(idx).to(elements.device), expert, beta, mask)
        if world > 1:
            m = (mask if mask is not None else torch.ones_like(elements)).to(elements.dtype)
            local = torch.stack([m.sum(), (m * expert.to(m.dtype).view(-1, 1, 1)).sum()])
            counts = all_reduce_sum(local).to(elements.dtype).clamp(min=1)
            scale = local * world / counts
            l_rl, l_bc = l_rl * scale[0], l_bc * scale[1]
            total = l_rl + beta * l_bc
            logged = all_reduce_sum(torch.stack([total.detach(), l_rl.detach(), l_bc.detach()]))
            logged = (logged / world).float()
        else:
            logged = torch.stack([total.detach(), l_rl.detach(), l_bc.detach()])
        return total, {"loss": logged[0].item(), "loss_rl": logged[1].item(),
                       "loss_bc": logged[2].item()}

    return Phase("policy", "phase 2: policy", "policy", cfg.policy_steps, cfg.policy_batch_size,
                 pool, list(adapter.trainable_parameters()), loss, clip_norm=10.0,
                 after_step=None if ema is None else ema.update,
                 pool_probabilities=pool_probabilities)


def fit_critics(q, q_target, v, batches: BatchMaker, cfg: HVDConfig, log: RunLog,
                optimizer: torch.optim.Optimizer, scheduler, start_step: int = 0,
                on_save=None, held_out: torch.Tensor | None = None) -> None:
    """Phase 1 with a given optimiser and schedule (run_phase over critic_phase)."""
    run_phase(critic_phase(q, q_target, v, batches, cfg, held_out), cfg, log, optimizer,
              scheduler, start_step, on_save)


def fit_policy(adapter, batches: BatchMaker, pool: torch.Tensor, element_weights_of, is_expert,
               cfg: HVDConfig, beta: float, log: RunLog, optimizer, scheduler,
               start_step: int = 0, on_save=None,
               pool_probabilities: torch.Tensor | None = None,
               ema: ParameterEMA | None = None, condition: torch.Tensor | None = None,
               condition_dropout: float = 0.0) -> None:
    """Phase 2 with a given optimiser and schedule (run_phase over policy_phase)."""
    run_phase(policy_phase(adapter, batches, pool, element_weights_of, is_expert, cfg, beta,
                           pool_probabilities, ema, condition, condition_dropout),
              cfg, log, optimizer, scheduler, start_step, on_save)


# ---- the trainer --------------------------------------------------------------------------
@dataclass
class TrainingState:
    """What a mid-phase checkpoint holds beyond the policy: the phase's optimiser and schedule
    (training_state/optimizer.safetensors and state.json) and, with policy_ema_decay, the
    policy's weight average (training_state/policy_ema.safetensors)."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    ema: ParameterEMA | None = None


def as_data(data: OfflineData | str | Path) -> OfflineData:
    return data if isinstance(data, OfflineData) else load_lerobot_dataset(data)


def batch_maker(policy, data: OfflineData) -> BatchMaker:
    """The batches of both phases over `data`, normalised by the policy's normaliser."""
    cfg = policy.config
    windows = build_chunk_windows(data, cfg.critic_chunk_size, cfg.gamma, cfg.reward_scale)
    return BatchMaker(data, policy.normalizer, windows, policy.adapter.spec, cfg.policy.device)


def fresh_critics(policy, data: OfflineData) -> None:
    """Fresh Q, its target copy and V for the policy's hierarchy on the policy's device
    (seeded from seed + 1), set on the policy."""
    cfg = policy.config
    critics = build_critics(cfg, data.features(), policy.hierarchy, seed=cfg.seed + 1,
                            device=cfg.policy.device)
    policy.q, policy.q_target, policy.v = critics.q, critics.q_target, critics.v


class Trainer:
    """Trains a PolicyState on one dataset, into `run_dir` (None: nothing is written).

    `resume`: the training state of a checkpoint (`checkpoint.resume_run`); the run then continues
    bit-identically: the phase's optimiser, schedule and RNG are restored, the log is cut back to
    the checkpoint, the sample stream restarts at its step."""

    def __init__(self, policy, data: OfflineData | str | Path, run_dir: str | Path | None = None):
        self.policy = policy
        self.data = as_data(data)
        self.run = Path(run_dir) if run_dir is not None else None
        self.cfg: HVDConfig = policy.config
        policy.prepare(self.data)
        self._batches: BatchMaker | None = None
        self._log: RunLog | None = None

    @property
    def batches(self) -> BatchMaker:
        if self._batches is None:
            self._batches = batch_maker(self.policy, self.data)
        return self._batches

    @property
    def log(self) -> RunLog:
        if self._log is None:
            self._log = RunLog(self.run, self.cfg.logger_names())
        return self._log

    def fit(self, resume: dict | None = None,
            phases: tuple[str, ...] = ("critics", "policy")) -> None:
        """The phases named: both; `("critics",)` stops after phase 1 (a later `--resume` of the
        run folder continues with phase 2); `("policy",)` runs phase 2 alone."""
        if "critics" in phases:
            self.fit_critics(resume)
            if resume is not None and resume["phase"] == "critics" and not resume["complete"]:
                resume = None  # phase 1 was resumed and finished here: phase 2 starts afresh
        if "policy" in phases:
            self.fit_policy(resume)

    # ---- phase 1 -------------------------------------------------------------------------
    def fit_critics(self, resume: dict | None = None) -> None:
        policy, cfg, data = self.policy, self.cfg, self.data
        method = get_method(cfg.method)
        if not method.trains_critics:
            return  # the IL baselines have no critics
        if resume is not None and (resume["phase"] != "critics" or resume["complete"]):
            return  # phase 1 finished before the checkpoint
        if policy.q is None:
            fresh_critics(policy, data)
        batches = self.batches
        params = list(policy.q.parameters()) + list(policy.v.parameters())
        optimizer = make_optimizer(params, cfg.critic_lr, cfg.critic_weight_decay)
        scheduler = cosine_schedule(optimizer, 0, cfg.critic_steps, 0.1)
        start = self._restore(resume, optimizer, scheduler)
        held_out = holdout_episodes(data, cfg.critic_holdout, cfg.seed)
        fit_critics(policy.q, policy.q_target, policy.v, batches, cfg, self.log, optimizer,
                    scheduler, start, self._saver(TrainingState(optimizer, scheduler)), held_out)
        policy.advantages, policy.values = compute_advantages(policy.q_target, policy.v, batches)
        policy.critic_stats = critic_diagnostics(
            policy.advantages, policy.values, batches.windows, data, held_out,
            policy.hierarchy.names, cfg.critic_chunk_size)
        if method.condition_dim(cfg, policy.hierarchy.num_levels):
            indicators = sample_indicators(cfg, policy.advantages, data, batches.critic_rows)
            policy.weight_stats = {"indicators": indicator_diagnostics(
                indicators, data.source, method.indicator_names(cfg, policy.hierarchy.names))}
        else:
            weights, clip_stats = method.level_weights(cfg, policy.advantages, policy.values,
                                                       policy.adapter.factorises_by_part)
            policy.weight_stats = weight_diagnostics(
                policy.advantages, weights, data.source, policy.hierarchy.names, clip_stats)
        self.log.log({"phase": "weights", "step": cfg.critic_steps,
                      **_flatten("w", policy.weight_stats)})
        if self.run is not None:
            ckpt.save_checkpoint(policy, self.run, "critics", cfg.critic_steps, complete=True)

    # ---- phase 2 -------------------------------------------------------------------------
    def fit_policy(self, resume: dict | None = None) -> None:
        policy, cfg, data = self.policy, self.cfg, self.data
        if resume is not None and resume["phase"] == "policy" and resume["complete"]:
            return  # the run had finished
        if resume is not None and resume["phase"] == "critics" and not resume["complete"]:
            raise RuntimeError("fit_critics must finish the checkpoint's phase 1 first")
        method = get_method(cfg.method)
        if resume is not None and method.trains_critics and resume["phase"] == "policy" \
                and policy.advantages is None:
            missing = ckpt.CheckpointFolder(resume["checkpoint"]).advantages
            raise ckpt.CheckpointError(f"{resume['checkpoint']}: phase-2 checkpoint without "
                                       f"{missing}; it is damaged")
        batches = self.batches
        targets = self._policy_targets(batches)
        pool, weights, beta = targets.pool, targets.level_weights, targets.beta
        spec = policy.adapter.spec
        level_of_dim = policy.hierarchy.level_of_dim(spec.action_dim)

        probabilities = None
        if cfg.policy_sampling == "weighted" and targets.weighted_draw:
            # draw by each sample's Eq. 10 weight, its elements weighted by c / s_b: the same
            # objective in expectation, with the batch spent on the samples that count
            probabilities, bc_term = sample_weights(weights, level_of_dim, data.is_expert, beta)
            beta = 0.0  # the BC term is inside the element weights now

            def element_weights_of(idx: torch.Tensor) -> torch.Tensor:
                w = per_element_weights(weights[idx], level_of_dim, spec.horizon)
                return ((w + bc_term[idx].view(-1, 1, 1))
                        / probabilities[idx].clamp(min=1e-12).view(-1, 1, 1))
        else:
            def element_weights_of(idx: torch.Tensor) -> torch.Tensor:
                return per_element_weights(weights[idx], level_of_dim, spec.horizon)

        opt = policy.adapter.default_optimizer()
        lr = cfg.policy_lr if cfg.policy_lr is not None else opt["lr"]
        wd = cfg.policy_weight_decay if cfg.policy_weight_decay is not None else opt["weight_decay"]
        warmup = (cfg.policy_warmup_steps if cfg.policy_warmup_steps is not None
                  else opt["warmup_steps"])
        warmup = min(warmup, cfg.policy_steps // 10)
        optimizer = make_optimizer(policy.adapter.trainable_parameters(), lr, wd, opt["betas"],
                                   opt["eps"])
        scheduler = cosine_schedule(optimizer, warmup, cfg.policy_steps,
                                    opt["min_lr"] / lr if lr else 0.0)
        ema = (ParameterEMA(policy.adapter.trainable_parameters(), cfg.policy_ema_decay)
               if cfg.policy_ema_decay > 0 else None)
        start = self._restore(resume, optimizer, scheduler, ema)
        fit_policy(policy.adapter, batches, pool, element_weights_of, data.is_expert, cfg, beta,
                   self.log, optimizer, scheduler, start,
                   self._saver(TrainingState(optimizer, scheduler, ema)),
                   None if probabilities is None else probabilities[pool], ema,
                   targets.condition, targets.condition_dropout)
        if ema is not None:  # the run's policy is the average (mid-phase checkpoints: the raw)
            ema.copy_to_params()
        if self.run is not None:
            ckpt.save_checkpoint(policy, self.run, "policy", cfg.policy_steps, complete=True)

    def _policy_targets(self, batches: BatchMaker) -> PolicyTargets:
        """What phase 2 trains on: the run's extraction method's targets."""
        policy = self.policy
        return get_method(self.cfg.method).targets(ExtractionContext(
            cfg=self.cfg, data=self.data, num_levels=policy.hierarchy.num_levels,
            factorises_by_part=policy.adapter.factorises_by_part,
            critic_rows=batches.critic_rows, advantages=policy.advantages,
            values=policy.values))

    # ---- checkpoints and resume ----------------------------------------------------------
    def _saver(self, training: TrainingState):
        """on_save(phase, step) for the loop: a mid-phase checkpoint with this training state."""
        if self.run is None:
            return None
        run = self.run

        def on_save(phase: str, step: int) -> Path | None:
            return ckpt.save_checkpoint(self.policy, run, phase, step, training=training)
        return on_save

    def _restore(self, resume: dict | None, optimizer, scheduler,
                 ema: ParameterEMA | None = None) -> int:
        """Load a checkpoint's optimiser, schedule, RNG (and the policy's weight average)
        into this phase; its start step."""
        if resume is None:
            return 0
        if not resume["complete"]:  # before the log is touched: a misfit then changes nothing
            folder = ckpt.CheckpointFolder(resume["checkpoint"])
            ckpt.load_optimizer(optimizer, resume["optimizer"], resume["optimizer_tensors"],
                                folder.training_state)
            if ema is not None:
                ckpt.load_policy_ema(ema, resume, folder)
        done_phase = "weights" if resume["phase"] == "critics" and resume["complete"] else None
        self.log.truncate_after(done_phase or resume["phase"], resume["step"])
        if not resume["complete"]:  # mid-phase; else the phase after it starts from step 0
            scheduler.load_state_dict(resume["scheduler"])
        torch.set_rng_state(resume["rng"]["torch"])
        self.policy.generator.set_state(resume["rng"]["generator"])
        return 0 if resume["complete"] else int(resume["step"])


def _flatten(prefix: str, tree: dict) -> dict:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}_{key}"
        if isinstance(value, dict):
            out.update(_flatten(name, value))
        else:
            out[name] = value
    return out
