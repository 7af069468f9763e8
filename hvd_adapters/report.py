"""The run summary: one page (Markdown + JSON) at the end of a run folder."""

from __future__ import annotations

import json
import resource
from pathlib import Path

from hvd_adapters.checkpoint import RunFolder
from hvd_adapters.critic_diagnostics import diagnostic_lines
from hvd_adapters.extraction import get_method


def write_summary(out: Path, policy, data, policy_name: str, root: Path | None,
                  seconds: float) -> dict:
    """summary.json, summary.md and curves.png of the run folder `out`, from its log and the
    trained policy; `root`: the dataset folder (None: data given in memory)."""
    run = RunFolder(out)
    logs = run.metrics
    records = [json.loads(line) for line in logs.read_text().splitlines()] if logs.exists() else []
    last = {}
    for record in records:
        last[record["phase"]] = record
    method = get_method(policy.config.method)
    summary = {
        "policy": policy_name, "dataset": str(root) if root is not None else None,
        "method": policy.config.method,
        # how the critics' values train the policy, and why (hvd_adapters/extraction/)
        "extraction": method.describe(policy.config, policy.adapter.factorises_by_part),
        # how HVD's per-level weights reach the loss: per element, or per sample (generic
        # LeRobot policies whose loss is only per sample; docs/PLUGINS.md)
        "loss_mode": getattr(policy.adapter, "loss_mode", "element"),
        "hierarchy": policy.hierarchy.to_dict(),
        "frames": data.num_frames, "episodes": data.num_episodes,
        "composition": data.composition(),
        "critic_steps": policy.config.critic_steps if method.trains_critics else 0,
        "policy_steps": policy.config.policy_steps,
        # how phase 2 drew its batch (the IL baselines' weights are 1: always uniform)
        "policy_sampling": (policy.config.policy_sampling
                            if method.trains_critics and not method.condition_dim(
                                policy.config, policy.hierarchy.num_levels) else "uniform"),
        "last_critic_log": last.get("critics"), "last_policy_log": last.get("policy"),
        "weights": _in_hierarchy_order(policy.weight_stats, policy.hierarchy),
        "critic_diagnostics": getattr(policy, "critic_stats", {}),
        # episodes ending without next.done are truncated ends (bootstrapped from V of their
        # last state); a failure or time-out written so never reaches the critic as a failure
        "episodes_not_done": data.episodes_not_done(),
        # which actions a sample's weight scores (the critic chunk) and which it trains
        "chunks": {"critic_chunk": policy.config.critic_chunk_size,
                   "policy_window": policy.adapter.spec.horizon,
                   "policy_window_offset": policy.adapter.spec.action_offset},
        "seconds": round(seconds, 1),
        "device": device_description(policy.config.policy.device),  # where those seconds ran
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "checkpoint": str(run.checkpoints),
        # what reading the dataset skipped (short episodes) and its frames' fingerprint
        "data_report": policy.data_report,
    }
    if records:
        summary["curves"] = plot_curves(records, run.curves_png)
    run.summary_json.write_text(json.dumps(summary, indent=2))
    run.summary_md.write_text(summary_text(summary) + "\n")
    return summary


def device_description(device: str) -> str:
    """Where a run trained, as its summary names it: "cpu (N threads)", or the accelerator's
    own name ("cuda:0: NVIDIA H100 80GB HBM3"), so that a result read later says which machine
    its seconds and its floating-point numbers came from."""
    import torch

    where = torch.device(device)
    if where.type == "cpu":
        threads = torch.get_num_threads()
        return f"cpu ({threads} thread{'' if threads == 1 else 's'})"
    if where.type == "cuda" and torch.cuda.is_available():
        index = where.index if where.index is not None else torch.cuda.current_device()
        return f"cuda:{index}: {torch.cuda.get_device_name(index)}"
    return str(where)


def _in_hierarchy_order(weights: dict, hierarchy) -> dict:
    """weight_stats with its levels in hierarchy order (checkpoints written while
    checkpoint.write_json sorted keys hold them alphabetically)."""
    levels = weights.get("levels") if isinstance(weights, dict) else None
    if not levels or hierarchy is None:
        return weights
    names = [lvl.name for lvl in hierarchy.levels]
    ordered = {n: levels[n] for n in names if n in levels}
    ordered.update({n: v for n, v in levels.items() if n not in ordered})
    return {**weights, "levels": ordered}


def summary_text(s: dict) -> str:
    lines = [f"# HVD run: {s['policy']} / {s['method']}", "",
             f"- dataset: {s['dataset']} ({s['frames']} frames, {s['episodes']} episodes)"]
    for source, c in s["composition"].items():
        lines.append(f"  - {source}: {c['episodes']} episodes, {c['frame_share']:.1%} of frames")
    not_done = s.get("episodes_not_done", 0)
    if not_done:
        lines.append(f"- {not_done} of {s['episodes']} episodes end without next.done: they "
                     "are read as truncated (the recording stopped while the task went on) and "
                     "bootstrap from V of their last state. If their task was over (a failure, "
                     "a time-out), mark their last frame done (`hvd-wrap label` does)")
    lines.append("- settings: config.json (every resolved setting of the run)")
    lines.extend(extraction_lines(s.get("extraction")))
    lines.append(f"- steps: critics {s['critic_steps']}, policy {s['policy_steps']} "
                 f"(weights applied per {s['loss_mode']})")
    if s["last_critic_log"]:
        c = s["last_critic_log"]
        lines.append(f"- critics: L_Q {c['loss_q']:.4f}, L_V {c['loss_v']:.4f}, "
                     f"{c['samples_per_s']:.0f} samples/s")
    lines.extend(diagnostic_lines(s.get("critic_diagnostics") or {}))
    if s["weights"].get("indicators"):
        lines.extend(indicator_lines(s["weights"]["indicators"]))
    elif s["weights"]:
        lines.extend(weight_lines(s["weights"]))
        c = s.get("chunks")
        if c and c["critic_chunk"] != c["policy_window"]:
            lines.append(f"  - the critic scores chunks of {c['critic_chunk']} actions, the "
                         f"policy trains windows of {c['policy_window']} (from step h"
                         f"{c['policy_window_offset']:+d}): set critic_chunk_size="
                         f"{c['policy_window']} so a weight scores the actions it weighs")
    if s["last_policy_log"]:
        p = s["last_policy_log"]
        # drawn by weight, Eq. 10's BC term is inside L_RL's weights; L_BC is then the expert
        # samples' plain mean loss, logged for comparison
        weighted = s.get("policy_sampling") == "weighted"
        lines.append(f"- policy: loss {p['loss']:.4f} (L_RL {p['loss_rl']:.4f}, "
                     f"{'expert mean' if weighted else 'L_BC'} {p['loss_bc']:.4f}), "
                     f"{p['samples_per_s']:.0f} samples/s"
                     + (", batch drawn by weight" if weighted else ""))
    if s.get("evaluation"):
        lines.append("- evaluation: " + ", ".join(f"{k} {v}" for k, v in s["evaluation"].items()))
    lines.append(f"- time {s['seconds']} s on {s.get('device', 'an unrecorded device')}, "
                 f"peak memory {s['peak_rss_mb']} MB")
    if s.get("curves"):
        lines.append(f"- training curves: ![curves]({Path(s['curves']).name})")
    lines.append(f"- checkpoints: {s['checkpoint']}")
    return "\n".join(lines)




def extraction_lines(extraction: dict | None) -> list[str]:
    """The summary's extraction line: the method, how it reaches the policy and why."""
    if not extraction:  # a summary written before it said so
        return []
    how = ""
    if "awr_weights" in extraction:
        how = f", {extraction['awr_weights'].replace('_', '-')} weights"
    elif "condition_levels" in extraction:
        how = (f", {extraction['condition_levels'].replace('_', '-')} indicators "
               f"({extraction['condition_positive_share']:.0%} positive per task, dropped "
               f"{extraction['condition_dropout']:.0%}, guidance w = "
               f"{extraction['condition_guidance']:g})")
    line = f"- extraction: {extraction['method']}{how}"
    if extraction.get("why"):
        line += f": {extraction['why']}"
    return [line]


def indicator_lines(indicators: dict) -> list[str]:
    """The summary's advantage-indicator diagnostics (conditioned extraction): per indicator
    the positive share by source, and how often every one is positive outside the experts."""
    lines = ["- advantage indicators (positive share):"]
    for name, level in indicators["levels"].items():
        by = ", ".join(f"{k} {v:.2f}" for k, v in level["positive_share_by_source"].items())
        lines.append(f"  - {name}: {level['positive_share']:.2f} (by source: {by})")
    outside = indicators.get("all_positive_share_outside_expert")
    if outside is not None:
        lines.append(f"  - every indicator positive: {indicators['all_positive_share']:.2f} of "
                     f"the samples, {outside:.2f} outside the expert frames")
    if indicators.get("all_positive_rare"):
        expert = indicators.get("expert_share_of_all_positive")
        lines.append(
            f"  - every indicator is positive on only {outside:.2f} of the non-expert samples, "
            + (f"so {expert:.0%} of what inference conditions on (all positive) is expert "
               "frames: the policy imitates little beyond the experts"
               if expert is not None else "and on no sample at all: inference conditions on "
               "a combination the data lacks")
            + ("; try condition_levels=flat (one indicator, from the whole-body credit)"
               if len(indicators["levels"]) > 1 else
               "; try a higher condition_positive_share"))
    return lines


def weight_lines(weights: dict) -> list[str]:
    """The summary's weight diagnostics: per level, the mean weight by source, the spread, the
    clipped share, the temperature and the ESS; in words, when the weights are nearly flat."""
    settings = weights.get("settings", {})
    how = ", ".join(f"{k} {v}" for k, v in settings.items() if v is not None)
    lines = [f"- weights ({how or 'Eq. 7'}; clipped {weights['fraction_clipped']:.1%}):"]
    for name, lvl in weights["levels"].items():
        by = ", ".join(f"{k} {v:.3f}" for k, v in lvl["weight_mean_by_source"].items())
        extra = ""
        if "ess" in lvl:
            alpha = lvl.get("weight_temperature")
            extra = (f", ESS {lvl['ess']:.2f}, clipped {lvl['fraction_clipped']:.1%}"
                     + (f", alpha_w {alpha:.3g}" if alpha is not None else ""))
        lines.append(f"  - {name}: mean {lvl['weight_mean']:.3f} +- {lvl['weight_std']:.3f} "
                     f"(by source: {by}){extra}")
    if weights.get("nearly_flat"):
        lines.append("  - every level's weight std is below 0.05: the weights are nearly flat, "
                     "so HVD is acting as BC on all data plus BC on the experts; try "
                     "weighting=normalized (or a higher weight_temperature / lower target_ess)")
    return lines


def plot_curves(records: list[dict], path: Path) -> str:
    """Training curves (critic losses, policy loss) as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("critics", ["loss_q", "loss_v"]), ("policy", ["loss", "loss_rl", "loss_bc"])]
    panels = [(phase, keys) for phase, keys in panels if any(r["phase"] == phase for r in records)]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.2), squeeze=False)
    for ax, (phase, keys) in zip(axes[0], panels, strict=True):
        rows = [r for r in records if r["phase"] == phase]
        for key in keys:
            ax.plot([r["step"] for r in rows], [r[key] for r in rows], label=key)
        ax.set_title(f"phase {'1: critics' if phase == 'critics' else '2: policy'}")
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def add_evaluation(run_dir: Path, report: dict) -> None:
    """Put a rollout evaluation (hvd_adapters.sim.evaluate) into the run's summary."""
    run = RunFolder(run_dir)
    path = run.summary_json
    if not path.is_file():
        return
    summary = json.loads(path.read_text())
    summary["evaluation"] = {
        "success_rate": round(report["average"]["success_rate"], 3),
        "stage_score": round(report["average"]["stage_score"], 3),
        **{f"{task} success": round(r["success_rate"], 3) for task, r in report["tasks"].items()},
    }
    path.write_text(json.dumps(summary, indent=2))
    run.summary_md.write_text(summary_text(summary) + "\n")
