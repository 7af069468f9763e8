"""Where an evidence cell's time goes: one phase-2 step, one phase-1 step and one rollout, by stage.

    python benchmarks/profile_cell.py              # the evidence settings (~10 min on 2 cores)
    python benchmarks/profile_cell.py --quick --out-dir /tmp/p   # a smoke test of the machinery
    python benchmarks/profile_cell.py --render     # docs/PERFORMANCE.md from the committed JSON

Builds an evidence cell's objects (benchmarks/tables.py: the DP cpu preset, COMMON's batch sizes
and learning rates, method hvd) on a small WB-Sim Cup Upright dataset and runs the library's own
loops: `engine.Trainer.fit_critics` (phase 1), `engine.Trainer.fit_policy` (phase 2) and
`sim.evaluate.evaluate` (rollouts). Nothing is re-implemented: each stage is timed by wrapping the
real call from outside (a module's forward hooks, an optimiser's step hooks, a patched function or
method), per step; warm-up steps are dropped, then median, 10th and 90th percentile and mean.

Also measured in the same process: FLOPs per sample (torch.utils.flop_counter) of the DP loss's
forward and backward, of the critic losses and of one replan's DDPM sampling; this CPU's float32
matmul throughput at 1 and 2 threads (the peak the fraction of peak divides by); and LeRobot's own
training step (`update_policy` of lerobot_train.py: forward, accelerator backward, clip, step,
scheduler) on a copy of the same DiffusionPolicy and the same gathered batches, interleaved with
ours round by round so the machine's load hits both. Writes benchmarks/results/profile_cpu.json and
docs/PERFORMANCE.md (its tables and figures are read from that JSON).
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from contextlib import ExitStack, contextmanager
from pathlib import Path
from unittest import mock

import mujoco
import torch
from common import ROOT, command_line, write_results
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from tables import BACKBONES, COMMON, METHODS, PRESETS, RESULTS
from torch.utils.flop_counter import FlopCounterMode

from hvd_adapters import engine, objectives
from hvd_adapters.config import HVDConfig
from hvd_adapters.data.offline import load_lerobot_dataset
from hvd_adapters.sim.env import WBSimEnv
from hvd_adapters.sim.evaluate import evaluate
from hvd_adapters.wrap import HVDPolicy

TASK = "CupUpright"
DOC = ROOT / "docs" / "PERFORMANCE.md"
JSON = RESULTS / "profile_cpu.json"
EVIDENCE = PRESETS["evidence"]
SIZES = {
    # --quick: the machinery end to end in about a minute (the test's size)
    "quick": {"episodes": {0: 1, 1: 1, 2: 1}, "warmup": 2, "critic_steps": 4, "policy_steps": 3,
              "rounds": 1, "lerobot_steps": 3, "rollouts": 1, "rollout_max_steps": 24,
              "matmul_n": 256, "matmul_reps": 2},
    # the evidence settings: enough steps for stable medians under a shared machine's load
    "full": {"episodes": {0: 6, 1: 2, 2: 6}, "warmup": 10, "critic_steps": 400,
             "policy_steps": 60, "rounds": 5, "lerobot_steps": 60, "rollouts": 3,
             "rollout_max_steps": None, "matmul_n": 2048, "matmul_reps": 5},
}


# ---- timing sections ----------------------------------------------------------------------
class Sections:
    """Seconds per named section, summed within a step; `close_step` files the step's record."""

    def __init__(self) -> None:
        self.current: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)
        self.records: list[dict[str, float]] = []
        self.once: dict[str, float] = defaultdict(float)  # set-up and per-episode costs
        self.started: float | None = None

    def add(self, name: str, seconds: float) -> None:
        self.current[name] += seconds
        self.counts[name] += 1

    def timed(self, name: str, fn):
        """`fn` wrapped so that each call adds its time to `name`."""
        @functools.wraps(fn)  # evaluate reads policy.reset's signature
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.add(name, time.perf_counter() - t0)
        return wrapper

    def isolated(self, name: str, fn):
        """`fn` wrapped so its time (nested sections included) goes to `once[name]`, not to the
        step it falls in."""
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            saved, counts = dict(self.current), dict(self.counts)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.once[name] += time.perf_counter() - t0
                self.current = defaultdict(float, saved)
                self.counts = defaultdict(int, counts)
                self.started = time.perf_counter()
        return wrapper

    def start_step(self) -> None:
        self.started = time.perf_counter()

    def close_step(self) -> None:
        record = dict(self.current)
        record["step"] = time.perf_counter() - self.started
        record.update({f"calls:{k}": v for k, v in self.counts.items()})
        self.records.append(record)
        self.current = defaultdict(float)
        self.counts = defaultdict(int)
        self.started = time.perf_counter()

    @contextmanager
    def module(self, name: str, module: torch.nn.Module):
        """Time `module`'s forward (its own hooks)."""
        starts: list[float] = []
        pre = module.register_forward_pre_hook(lambda *_: starts.append(time.perf_counter()))
        post = module.register_forward_hook(
            lambda *_: self.add(name, time.perf_counter() - starts.pop()))
        try:
            yield
        finally:
            pre.remove()
            post.remove()


def _timed_stream(sections: Sections, sample_indices):
    """engine.sample_indices, each draw timed as "index draw"."""
    def wrapper(*args, **kwargs):
        stream = sample_indices(*args, **kwargs)

        def draws():
            t0 = time.perf_counter()
            for idx in stream:
                sections.add("index draw", time.perf_counter() - t0)
                yield idx
                t0 = time.perf_counter()
        return draws()
    return wrapper


def _timed_optimizer(sections: Sections, make_optimizer):
    """engine.make_optimizer, its step timed by the optimiser's own step hooks."""
    def wrapper(*args, **kwargs):
        optimizer = make_optimizer(*args, **kwargs)
        starts: list[float] = []
        optimizer.register_step_pre_hook(lambda *_: starts.append(time.perf_counter()))
        optimizer.register_step_post_hook(
            lambda *_: sections.add("optimiser step", time.perf_counter() - starts.pop()))
        return optimizer
    return wrapper


def _timed_schedule(sections: Sections, cosine_schedule):
    def wrapper(*args, **kwargs):
        scheduler = cosine_schedule(*args, **kwargs)
        scheduler.step = sections.timed("schedule step", scheduler.step)
        return scheduler
    return wrapper


def _loop_steps(stack: ExitStack, sections: Sections) -> None:
    """Step boundaries of engine.run_phase (its per-step RNG call starts a step, `_finish_step`
    ends it) and the sections every phase shares: index draw, backward, optimiser, schedule."""
    rank_rng, finish_step = engine._rank_rng, engine._finish_step

    def start(*args):
        sections.start_step()
        rank_rng(*args)

    def finish(*args):
        finish_step(*args)
        sections.close_step()

    backward = torch.Tensor.backward
    for target, name, new in (
        (engine, "_rank_rng", start), (engine, "_finish_step", finish),
        (engine, "sample_indices", _timed_stream(sections, engine.sample_indices)),
        (engine, "make_optimizer", _timed_optimizer(sections, engine.make_optimizer)),
        (engine, "cosine_schedule", _timed_schedule(sections, engine.cosine_schedule)),
        (torch.Tensor, "backward", sections.timed("backward", backward)),
    ):
        stack.enter_context(mock.patch.object(target, name, new))


# ---- the cell -----------------------------------------------------------------------------
def cell_config(critic_steps: int, policy_steps: int) -> HVDConfig:
    """An evidence HVD cell's settings (tables._job's: COMMON, dp's, method hvd), nested."""
    flat = {**COMMON, **BACKBONES["dp"]["settings"], **METHODS["hvd"][1],
            "critic_steps": critic_steps, "policy_steps": policy_steps,
            "log_freq": EVIDENCE["log_freq"], "seed": EVIDENCE["seeds"][0], "progress": False}
    nested: dict = {}
    for key, value in flat.items():
        *parents, leaf = key.split(".")
        node = nested
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return HVDConfig.from_dict(nested, where="the evidence cell's settings")


def summary(records: list[dict], stages: dict[str, Callable[[dict], float]], warmup: int) -> dict:
    """Per stage (exclusive times, `stages` name -> record -> seconds): median, p10, p90, mean
    in ms per step and its share of the mean step; "other" is the step's unattributed rest."""
    kept = records[warmup:]
    if not kept:
        raise RuntimeError("no step was measured after the warm-up; raise the step count")
    columns = {name: [1000 * f(r) for r in kept] for name, f in stages.items()}
    steps = [1000 * r["step"] for r in kept]
    columns["other (loop, logging, RNG)"] = [
        s - sum(col[i] for col in columns.values()) for i, s in enumerate(steps)]
    mean_step = statistics.fmean(steps)
    out = {name: _spread(col) | {"share": statistics.fmean(col) / mean_step}
           for name, col in columns.items()}
    return {"stages": out, "step": _spread(steps), "steps_measured": len(kept)}


def _spread(values: list[float]) -> dict:
    ordered = sorted(values)
    pick = lambda q: ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]  # noqa: E731
    return {"median_ms": statistics.median(values), "p10_ms": pick(0.1), "p90_ms": pick(0.9),
            "mean_ms": statistics.fmean(values)}


def _get(key: str):
    return lambda r: r.get(key, 0.0)


def profile_phase1(policy: HVDPolicy, trainer: engine.Trainer, warmup: int) -> dict:
    engine.fresh_critics(policy.state, trainer.data)
    batches, sec = trainer.batches, Sections()
    with ExitStack() as stack:
        _loop_steps(stack, sec)
        stack.enter_context(mock.patch.object(
            batches, "critic_batch", sec.timed("batch gather", batches.critic_batch)))
        state = policy.state
        for name, module in (("Q", state.q), ("Q target", state.q_target), ("V", state.v)):
            stack.enter_context(sec.module(name, module))
        for target, name, label in ((engine, "critic_losses", "losses"),
                                    (engine, "_grad_norm", "gradient norm"),
                                    (objectives, "ema_update", "EMA"),
                                    (engine, "compute_advantages", "advantages")):
            stack.enter_context(mock.patch.object(target, name,
                                                  sec.timed(label, getattr(target, name))))
        t0 = time.perf_counter()
        trainer.fit_critics()
        total = time.perf_counter() - t0
    out = summary(sec.records, {
        "batch gather (BatchMaker.critic_batch)": _get("batch gather"),
        "index draw": _get("index draw"),
        "critic forward: Q": _get("Q"),
        "critic forward: Q target": _get("Q target"),
        "critic forward: V (s and s')": _get("V"),
        "losses Eq. 4-6 and stats": lambda r: r.get("losses", 0.0) - r.get("Q", 0.0)
        - r.get("Q target", 0.0) - r.get("V", 0.0),
        "backward": _get("backward"),
        "gradient norm": _get("gradient norm"),
        "optimiser step": _get("optimiser step"),
        "schedule step": _get("schedule step"),
        "EMA of Q target": _get("EMA"),
    }, warmup)
    after = sec.current  # the pass after the loop: advantages, diagnostics, weights
    out["after_loop_s"] = {"fit_critics_total": total,
                           "advantage_pass": after.get("advantages", 0.0)}
    out["samples_per_s"] = policy.config.critic_batch_size / (out["step"]["median_ms"] / 1000)
    return out


PHASE2_STAGES = {
    "batch gather (BatchMaker.policy_batch)": _get("batch gather"),
    "index draw": _get("index draw"),
    "weight lookup (cached Eq. 7 weights)": _get("weights"),
    "noising (DDPM add_noise)": _get("noising"),
    "U-Net forward": _get("unet"),
    "rest of LeRobot DP forward (conditioning, noise draw)":
        lambda r: r.get("dp forward", 0.0) - r.get("noising", 0.0) - r.get("unet", 0.0),
    "HVD loss (Eq. 10)": _get("policy loss"),
    "backward": _get("backward"),
    "gradient clip": _get("clip"),
    "optimiser step": _get("optimiser step"),
    "schedule step": _get("schedule step"),
}


@contextmanager
def phase2_sections(policy: HVDPolicy, trainer: engine.Trainer, sec: Sections):
    batches, adapter = trainer.batches, policy.adapter
    policy_phase = engine.policy_phase

    def timed_phase(adapter_, batches_, pool, element_weights_of, *args, **kwargs):
        return policy_phase(adapter_, batches_, pool, sec.timed("weights", element_weights_of),
                            *args, **kwargs)

    with ExitStack() as stack:
        _loop_steps(stack, sec)
        for target, name, new in (
            (batches, "policy_batch", sec.timed("batch gather", batches.policy_batch)),
            (adapter, "per_element_loss", sec.timed("dp forward", adapter.per_element_loss)),
            (DDPMScheduler, "add_noise", sec.timed("noising", DDPMScheduler.add_noise)),
            (objectives, "policy_loss", sec.timed("policy loss", objectives.policy_loss)),
            (torch.nn.utils, "clip_grad_norm_", sec.timed("clip", torch.nn.utils.clip_grad_norm_)),
            (engine, "policy_phase", timed_phase),
        ):
            stack.enter_context(mock.patch.object(target, name, new))
        stack.enter_context(sec.module("unet", adapter.policy.diffusion.unet))
        yield


class LeRobotLoop:
    """LeRobot's own DP training step (lerobot_train.update_policy) on a copy of our DP, with
    LeRobot's optimiser and scheduler presets, prepared by accelerate as lerobot-train does."""

    def __init__(self, policy: HVDPolicy, trainer: engine.Trainer):
        from accelerate import Accelerator
        from lerobot.scripts.lerobot_train import update_policy
        from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

        self.update_policy = update_policy
        self.adapter, self.batches = policy.adapter, trainer.batches
        self.batch_size = policy.config.policy_batch_size
        model = copy.deepcopy(policy.adapter.policy)
        optimizer_cfg = model.config.get_optimizer_preset()
        optimizer = optimizer_cfg.build(model.get_optim_params())
        scheduler = model.config.get_scheduler_preset().build(optimizer, EVIDENCE["policy_steps"])
        self.accelerator = Accelerator(step_scheduler_with_optimizer=False, cpu=True)
        self.model, self.optimizer, self.scheduler = self.accelerator.prepare(
            model, optimizer, scheduler)
        self.grad_clip_norm = optimizer_cfg.grad_clip_norm
        meters = {"loss": AverageMeter("loss", ":.3f"), "grad_norm": AverageMeter("grdn", ":.3f"),
                  "lr": AverageMeter("lr", ":0.1e"), "update_s": AverageMeter("updt_s", ":.3f")}
        data = trainer.data
        self.tracker = MetricsTracker(self.batch_size, data.num_frames, data.num_episodes, meters,
                                      accelerator=self.accelerator)
        self.generator = torch.Generator().manual_seed(0)

    def steps(self, n: int) -> list[float]:
        """Seconds of each of n update_policy calls, on batches gathered beforehand (LeRobot's
        DataLoader gathers in worker processes, outside its update)."""
        n_frames = self.batches.data.num_frames
        batches = [self.adapter._lerobot_batch(self.batches.policy_batch(
            torch.randint(0, n_frames, (self.batch_size,), generator=self.generator)))
            for _ in range(n)]
        out = []
        for batch in batches:
            t0 = time.perf_counter()
            self.update_policy(self.tracker, self.model, batch, self.optimizer,
                               self.grad_clip_norm, self.accelerator, self.scheduler)
            out.append(time.perf_counter() - t0)
        return out


def profile_phase2(policy: HVDPolicy, trainer: engine.Trainer, size: dict) -> dict:
    """Rounds of (threads 1, 2) x (ours: Trainer.fit_policy, LeRobot's update_policy)."""
    lerobot = LeRobotLoop(policy, trainer)
    cfg = policy.config
    cfg.policy_steps = size["warmup"] + size["policy_steps"]
    ours: dict[int, list[dict]] = {1: [], 2: []}
    theirs: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(size["rounds"]):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            sec = Sections()
            with phase2_sections(policy, trainer, sec):
                trainer.fit_policy()
            ours[threads] += sec.records[size["warmup"]:]
            theirs[threads] += lerobot.steps(size["warmup"] + size["lerobot_steps"])[
                size["warmup"]:]
    torch.set_num_threads(1)
    out = {}
    for threads in (1, 2):
        s = summary(ours[threads], PHASE2_STAGES, 0)
        s["samples_per_s"] = cfg.policy_batch_size / (s["step"]["median_ms"] / 1000)
        lr = _spread([1000 * t for t in theirs[threads]])
        s["lerobot_update_policy"] = lr | {
            "samples_per_s": cfg.policy_batch_size / (lr["median_ms"] / 1000),
            "steps_measured": len(theirs[threads])}
        s["ours_over_lerobot_samples_per_s"] = lr["median_ms"] / s["step"]["median_ms"]
        out[str(threads)] = s
    return out


def profile_rollout(policy: HVDPolicy, size: dict) -> dict:
    """Episodes of evaluate() (in this process), per env step and per replan."""
    sec, adapter = Sections(), policy.adapter
    with ExitStack() as stack:
        for target, name, new in (
            (WBSimEnv, "step", _closing(sec, sec.timed("env step", WBSimEnv.step))),
            (WBSimEnv, "reset", sec.isolated("env reset", WBSimEnv.reset)),
            (WBSimEnv, "_obs", sec.timed("state vector", WBSimEnv._obs)),
            (mujoco, "mj_step", sec.timed("mj_step", mujoco.mj_step)),
            (DDPMScheduler, "step", sec.timed("scheduler step", DDPMScheduler.step)),
            (policy, "select_action", sec.timed("select_action", policy.select_action)),
            (policy, "reset", sec.isolated("policy reset", policy.reset)),
            (policy, "_frame", sec.timed("obs processing", policy._frame)),
            (policy, "_history_batch", sec.timed("obs processing", policy._history_batch)),
            (policy.normalizer, "unnormalize", sec.timed("unnormalise",
                                                         policy.normalizer.unnormalize)),
            (adapter, "sample_actions", sec.timed("sampling", adapter.sample_actions)),
        ):
            stack.enter_context(mock.patch.object(target, name, new))
        stack.enter_context(sec.module("unet", adapter.policy.diffusion.unet))
        t0 = time.perf_counter()
        report = evaluate(lambda: policy, tasks=[TASK], episodes_per_task=size["rollouts"],
                          num_workers=1, seed=10_000 + EVIDENCE["seeds"][0],
                          max_steps=size["rollout_max_steps"])
        total = time.perf_counter() - t0
    sel = lambda r: r.get("select_action", 0.0)  # noqa: E731
    stages = {
        "DDPM sampling: U-Net forward": _get("unet"),
        "DDPM sampling: scheduler step": _get("scheduler step"),
        "DDPM sampling: rest (conditioning, noise, queues)":
            lambda r: r.get("sampling", 0.0) - r.get("unet", 0.0) - r.get("scheduler step", 0.0),
        "observation processing (normalise, history)": _get("obs processing"),
        "action unnormalise": _get("unnormalise"),
        "rest of select_action": lambda r: sel(r) - r.get("sampling", 0.0)
        - r.get("obs processing", 0.0) - r.get("unnormalise", 0.0),
        "MuJoCo mj_step": _get("mj_step"),
        "state vector (env._obs)": _get("state vector"),
        "task logic, rest of env.step":
            lambda r: r.get("env step", 0.0) - r.get("mj_step", 0.0) - r.get("state vector", 0.0),
    }
    out = summary(sec.records, stages, 0)
    replans = [r for r in sec.records if r.get("calls:sampling", 0)]
    if not replans:
        raise RuntimeError("the rollout made no replan; raise rollout_max_steps")
    denoise = [r["calls:unet"] / r["calls:sampling"] for r in replans]
    out["per_replan"] = {
        "replans": len(replans),
        "denoising_steps": statistics.median(denoise),
        "sampling": _spread([1000 * r["sampling"] for r in replans]),
        "unet_forward_per_denoising_step": _spread(
            [1000 * r["unet"] / r["calls:unet"] for r in replans]),
        "scheduler_step_per_denoising_step": _spread(
            [1000 * r["scheduler step"] / r["calls:scheduler step"] for r in replans]),
    }
    out["per_env_step_mj_step"] = _spread([1000 * r["mj_step"] for r in sec.records])
    out["episodes"] = [{"length": e["length"], "success": e["success"]}
                       for e in report["tasks"][TASK]["episodes"]]
    out["evaluate_total_s"] = total
    out["once_s"] = dict(sec.once)
    return out


def _closing(sec: Sections, step):
    """env.step that ends the rollout's step record (policy's action, then the simulator)."""
    def wrapper(*args, **kwargs):
        try:
            return step(*args, **kwargs)
        finally:
            sec.close_step()
    return wrapper


# ---- FLOPs and the CPU's peak -------------------------------------------------------------
def flops(policy: HVDPolicy, trainer: engine.Trainer) -> dict:
    """Per sample: the DP loss's forward and backward at the policy batch, the critic losses'
    at the critic batch; per replan: one select_action's DDPM sampling (all matmul/conv FLOPs
    torch's counter knows)."""
    cfg, batches, adapter = policy.config, trainer.batches, policy.adapter
    out = {}
    idx = torch.arange(cfg.policy_batch_size)
    batch = batches.policy_batch(idx)
    with FlopCounterMode(display=False) as forward:
        loss = adapter.per_element_loss(batch).mean()
    with FlopCounterMode(display=False) as backward:
        loss.backward()
    out["phase2_per_sample"] = _per_sample(forward, backward, cfg.policy_batch_size)
    idx = torch.arange(cfg.critic_batch_size)
    batch = batches.critic_batch(idx)
    with FlopCounterMode(display=False) as forward:
        state = policy.state
        loss, _ = engine.critic_losses(state.q, state.q_target, state.v, batch, cfg)
    with FlopCounterMode(display=False) as backward:
        loss.backward()
    out["critic_per_sample"] = _per_sample(forward, backward, cfg.critic_batch_size)
    for p in [*adapter.trainable_parameters(), *policy.state.q.parameters(),
              *policy.state.v.parameters()]:
        p.grad = None
    env = WBSimEnv(TASK)
    obs, _ = env.reset(seed=0)
    env.close()
    policy.reset(seed=0)
    with FlopCounterMode(display=False) as sampling:
        policy.select_action(obs)
    out["sampling_per_replan"] = sampling.get_total_flops()
    return out


def _per_sample(forward: FlopCounterMode, backward: FlopCounterMode, batch: int) -> dict:
    f, b = forward.get_total_flops() / batch, backward.get_total_flops() / batch
    return {"forward": f, "backward": b, "total": f + b}


def matmul_gflops(n: int, reps: int) -> dict:
    """A float32 n x n matmul (2 n^3 FLOPs), best and median GFLOP/s at 1 and 2 threads."""
    out = {}
    a, b = torch.randn(n, n), torch.randn(n, n)
    c = torch.empty(n, n)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        torch.matmul(a, b, out=c)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            torch.matmul(a, b, out=c)
            times.append(time.perf_counter() - t0)
        work = 2 * n**3 / 1e9
        out[str(threads)] = {"best": work / min(times), "median": work / statistics.median(times)}
    torch.set_num_threads(1)
    return out


# ---- the run ------------------------------------------------------------------------------
def machine() -> dict:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text()
                .splitlines() if line.startswith("model name")), platform.processor())
    return {"cpu": cpu, "cpus": os.cpu_count(), "torch": torch.__version__,
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "mkl_num_threads": os.environ.get("MKL_NUM_THREADS"),
            "torch_parallel": torch.__config__.parallel_info().splitlines()[:8]}


def git_commit() -> dict:
    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout
    return {"commit": git("rev-parse", "HEAD").strip(),
            "uncommitted_changes": bool(git("status", "--porcelain", "--untracked-files=no"))}


def run(size_name: str, work: Path) -> dict:
    size = SIZES[size_name]
    load_start = os.getloadavg()
    torch.set_num_threads(1)  # as an evidence cell runs (common.run_jobs: OMP_NUM_THREADS=1)
    started = time.perf_counter()
    peak_start = matmul_gflops(size["matmul_n"], size["matmul_reps"])
    from hvd_adapters.sim.dataset import make_dataset

    t0 = time.perf_counter()
    root = make_dataset(work / "data", tasks=[TASK], episodes_per_source=size["episodes"],
                        seed=0, log=lambda *_: None)
    data_s = time.perf_counter() - t0
    cfg = cell_config(size["warmup"] + size["critic_steps"], size["warmup"] + size["policy_steps"])
    policy = HVDPolicy("dp", cfg)
    trainer = engine.Trainer(policy.state, load_lerobot_dataset(root))
    phase1 = profile_phase1(policy, trainer, size["warmup"])
    phase2 = profile_phase2(policy, trainer, size)
    rollout = profile_rollout(policy, size)
    counted = flops(policy, trainer)
    peak_end = matmul_gflops(size["matmul_n"], size["matmul_reps"])
    peak = {t: max(peak_start[t]["best"], peak_end[t]["best"]) for t in peak_start}
    per_step = counted["phase2_per_sample"]["total"] * cfg.policy_batch_size
    reached = {}
    for t, p2 in phase2.items():
        gflops = per_step / (p2["step"]["median_ms"] / 1000) / 1e9
        compute = sum(p2["stages"][k]["median_ms"] for k in ("U-Net forward", "backward"))
        reached[t] = {"step_gflops": gflops, "fraction_of_peak": gflops / peak[t],
                      "forward_backward_gflops": per_step / (compute / 1000) / 1e9,
                      "forward_backward_fraction_of_peak":
                          per_step / (compute / 1000) / 1e9 / peak[t]}
    return {
        "benchmark": "profile", **git_commit(), "command": command_line(), "size": size_name,
        "settings": {"task": TASK, "episodes_per_source": size["episodes"],
                     "frames": trainer.data.num_frames, "dp_preset": "cpu",
                     "critic_preset": cfg.critic_preset, "critic_chunk_size": cfg.critic_chunk_size,
                     "critic_batch_size": cfg.critic_batch_size,
                     "policy_batch_size": cfg.policy_batch_size, "policy_lr": cfg.policy_lr,
                     "method": cfg.method, "policy_sampling": cfg.policy_sampling,
                     "warmup_steps_dropped": size["warmup"],
                     "critic_steps_measured": size["critic_steps"],
                     "policy_steps_measured_per_round": size["policy_steps"],
                     "rounds": size["rounds"], "rollouts": size["rollouts"],
                     "rollout_max_steps": size["rollout_max_steps"],
                     "matmul_n": size["matmul_n"]},
        "machine": machine(),
        "load_average": {"start": list(load_start), "end": list(os.getloadavg())},
        "wall_s": time.perf_counter() - started, "dataset_s": data_s,
        "matmul_gflops": {"start": peak_start, "end": peak_end, "peak": peak},
        "flops": counted, "phase1": phase1, "phase2": phase2, "rollout": rollout,
        "phase2_reached": reached,
    }


# ---- the doc ------------------------------------------------------------------------------
def _stage_table(stages: dict, unit: str) -> list[str]:
    lines = [f"| stage | median ms/{unit} | p10-p90 | mean ms | share |",
             "|---|---:|---:|---:|---:|"]
    for name, s in stages.items():
        lines.append(f"| {name} | {s['median_ms']:.2f} | {s['p10_ms']:.2f}-{s['p90_ms']:.2f} | "
                     f"{s['mean_ms']:.2f} | {100 * s['share']:.1f} % |")
    return lines


def render(result: dict) -> str:
    """docs/PERFORMANCE.md: every figure read from the profile's JSON."""
    p1, p2, ro = result["phase1"], result["phase2"], result["rollout"]
    fl, peak, reached = result["flops"], result["matmul_gflops"]["peak"], result["phase2_reached"]
    st = result["settings"]
    load = result["load_average"]
    one, two = p2["1"], p2["2"]
    gather = one["stages"]["batch gather (BatchMaker.policy_batch)"]["share"]
    unet = sum(one["stages"][k]["share"] for k in ("U-Net forward", "backward"))
    optim = one["stages"]["optimiser step"]["share"]
    sampling = sum(s["share"] for k, s in ro["stages"].items() if k.startswith("DDPM"))
    sim = sum(ro["stages"][k]["share"] for k in
              ("MuJoCo mj_step", "state vector (env._obs)", "task logic, rest of env.step"))
    rp = ro["per_replan"]
    lines = [
        "# Performance: where an evidence cell's time goes",
        "",
        "Generated by `benchmarks/profile_cell.py` from `benchmarks/results/profile_cpu.json`; "
        "do not edit by hand.",
        f"Command: `{result['command']}`, at commit `{result['commit']}`"
        + (" (with uncommitted changes)" if result["uncommitted_changes"] else "") + ".",
        "",
        f"Machine: {result['machine']['cpus']} cores ({result['machine']['cpu']}), torch "
        f"{result['machine']['torch']}, OMP_NUM_THREADS={result['machine']['omp_num_threads']}, "
        f"MKL_NUM_THREADS={result['machine']['mkl_num_threads']}. The cores are shared with "
        "other jobs, so absolute times move with the load; the ratios (ours / LeRobot, shares of "
        "a step) were measured in one run, interleaved round by round. Load average (1, 5, 15 "
        f"min) at the start {', '.join(f'{x:.2f}' for x in load['start'])}, at the end "
        f"{', '.join(f'{x:.2f}' for x in load['end'])}.",
        "",
        f"The cell: DP `cpu` preset (U-Net down_dims 64/128/256, horizon 16, DDPM "
        f"{rp['denoising_steps']:.0f} steps), critic preset `{st['critic_preset']}`, chunk "
        f"{st['critic_chunk_size']}, critic batch {st['critic_batch_size']}, policy batch "
        f"{st['policy_batch_size']}, method `{st['method']}` (sampling `{st['policy_sampling']}`), "
        f"on a WB-Sim {st['task']} dataset of {st['frames']} frames. Each step runs the library's "
        f"own loop (`engine.Trainer`, `sim.evaluate.evaluate`); stages are timed by wrapping the "
        f"real calls; {st['warmup_steps_dropped']} warm-up steps dropped. Times are exclusive: "
        "\"other\" is what no stage covers.",
        "",
        f"## Phase 2 (policy), one thread: {one['steps_measured']} steps",
        "",
        *_stage_table(one["stages"], "step"),
        f"| **step** | **{one['step']['median_ms']:.2f}** | {one['step']['p10_ms']:.2f}-"
        f"{one['step']['p90_ms']:.2f} | {one['step']['mean_ms']:.2f} | 100 % |",
        "",
        f"## Phase 2 (policy), two threads: {two['steps_measured']} steps",
        "",
        *_stage_table(two["stages"], "step"),
        f"| **step** | **{two['step']['median_ms']:.2f}** | {two['step']['p10_ms']:.2f}-"
        f"{two['step']['p90_ms']:.2f} | {two['step']['mean_ms']:.2f} | 100 % |",
        "",
        f"## Phase 1 (critics), one thread: {p1['steps_measured']} steps",
        "",
        *_stage_table(p1["stages"], "step"),
        f"| **step** | **{p1['step']['median_ms']:.2f}** | {p1['step']['p10_ms']:.2f}-"
        f"{p1['step']['p90_ms']:.2f} | {p1['step']['mean_ms']:.2f} | 100 % |",
        "",
        f"Phase 1 reaches {p1['samples_per_s']:.0f} samples/s; the advantage pass after its loop "
        f"took {p1['after_loop_s']['advantage_pass']:.2f} s.",
        "",
        f"## Rollout, one thread: {ro['steps_measured']} env steps, {rp['replans']} replans, "
        f"{len(ro['episodes'])} episodes",
        "",
        *_stage_table(ro["stages"], "env step"),
        f"| **env step** | **{ro['step']['median_ms']:.2f}** | {ro['step']['p10_ms']:.2f}-"
        f"{ro['step']['p90_ms']:.2f} | {ro['step']['mean_ms']:.2f} | 100 % |",
        "",
        f"Per replan (every {ro['steps_measured'] / rp['replans']:.1f} env steps): DDPM sampling "
        f"{rp['sampling']['median_ms']:.1f} ms (median; p10-p90 {rp['sampling']['p10_ms']:.1f}-"
        f"{rp['sampling']['p90_ms']:.1f}), of which {rp['denoising_steps']:.0f} denoising steps at "
        f"{rp['unet_forward_per_denoising_step']['median_ms']:.2f} ms of U-Net forward and "
        f"{rp['scheduler_step_per_denoising_step']['median_ms']:.3f} ms of scheduler step each. "
        f"MuJoCo's mj_step takes {ro['per_env_step_mj_step']['median_ms']:.2f} ms per env step. "
        "A replan falls on one env step in every few, so the table's medians of the sampling "
        "rows are those of the other steps; its means and shares are per env step on average.",
        "",
        "## FLOPs and this CPU's peak",
        "",
        "| | forward | backward | total |",
        "|---|---:|---:|---:|",
        *(f"| {name} (FLOPs/sample) | {fl[key]['forward'] / 1e6:.1f} M | "
          f"{fl[key]['backward'] / 1e6:.1f} M | {fl[key]['total'] / 1e6:.1f} M |"
          for name, key in (("DP loss, phase 2", "phase2_per_sample"),
                            ("critic losses, phase 1", "critic_per_sample"))),
        "",
        f"One replan's DDPM sampling: {fl['sampling_per_replan'] / 1e6:.1f} MFLOPs.",
        "",
        "| threads | matmul peak GFLOP/s | phase-2 step GFLOP/s | fraction of peak | "
        "forward+backward GFLOP/s | its fraction |",
        "|---:|---:|---:|---:|---:|---:|",
        *(f"| {t} | {peak[t]:.1f} | {reached[t]['step_gflops']:.2f} | "
          f"{100 * reached[t]['fraction_of_peak']:.1f} % | "
          f"{reached[t]['forward_backward_gflops']:.2f} | "
          f"{100 * reached[t]['forward_backward_fraction_of_peak']:.1f} % |" for t in ("1", "2")),
        "",
        f"The peak is the best of a float32 {st['matmul_n']}x{st['matmul_n']} `torch.matmul`, "
        "timed at the start and the end of the run.",
        "",
        "## Ours against LeRobot's own training step",
        "",
        "LeRobot's `update_policy` (lerobot_train.py: forward, accelerator backward, gradient "
        "clip, optimiser and scheduler step) on a copy of the same DiffusionPolicy, with LeRobot's "
        "optimiser and scheduler presets, on batches gathered from the same data before each "
        "round (its DataLoader gathers outside the update); ours is the whole phase-2 step, "
        "gather included.",
        "",
        "| threads | ours samples/s | LeRobot samples/s | ours / LeRobot |",
        "|---:|---:|---:|---:|",
        *(f"| {t} | {p2[t]['samples_per_s']:.0f} | "
          f"{p2[t]['lerobot_update_policy']['samples_per_s']:.0f} | "
          f"{p2[t]['ours_over_lerobot_samples_per_s']:.2f} |" for t in ("1", "2")),
        "",
        "## What the profile says",
        "",
        f"- Phase 2 at one thread: the U-Net's forward and the backward take "
        f"{100 * unet:.0f} % of a step, the batch gather {100 * gather:.1f} %, the optimiser "
        f"step {100 * optim:.1f} %; the step reaches "
        f"{100 * reached['1']['fraction_of_peak']:.1f} % of the matmul peak. A second thread "
        f"changes the step from {one['step']['median_ms']:.1f} to "
        f"{two['step']['median_ms']:.1f} ms.",
        f"- Rollout: DDPM sampling takes {100 * sampling:.0f} % of the time per env step, the "
        f"simulator (mj_step, state vector, task logic) {100 * sim:.0f} %.",
        f"- Ours / LeRobot's own step: {one['ours_over_lerobot_samples_per_s']:.2f} at one "
        f"thread, {two['ours_over_lerobot_samples_per_s']:.2f} at two.",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="a tiny run that checks the machinery")
    p.add_argument("--out-dir", type=Path, help="write the JSON and the doc here (default: "
                   "benchmarks/results/profile_cpu.json and docs/PERFORMANCE.md)")
    p.add_argument("--render", action="store_true",
                   help="only rewrite the doc from the JSON (no measuring)")
    args = p.parse_args()
    out_json = args.out_dir / JSON.name if args.out_dir else JSON
    out_doc = args.out_dir / DOC.name if args.out_dir else DOC
    if args.render:
        if not out_json.is_file():
            raise SystemExit(f"--render: {out_json} does not exist; run the profile first")
        out_doc.write_text(render(json.loads(out_json.read_text())))
        return 0
    out_json.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as work:
        result = run("quick" if args.quick else "full", Path(work))
    write_results(out_json, result)
    out_doc.write_text(render(result))
    print(f"wrote {out_json} and {out_doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
