"""Advantage-conditioned extraction (RECAP, pi*0.6 arXiv 2511.14759; CFGRL arXiv 2505.23458),
flat or per part: the policy is trained with its own loss (weights 1) on all data, conditioned
on advantage indicators, and sampled with every indicator positive.

    I_i(s, a) = +1 if c_i(s, a) > q_{1 - p}(c_i | task) else -1      (p: condition_positive_share)
    L = mean over D^O of l(a | s, I)  with I set to 0 (dropped) for a share condition_dropout
    sample a ~ pi(a | s, I = +1), or with classifier-free guidance
    v = (1 - w) v(s, I = 0) + w v(s, I = +1)                        (w: condition_guidance)

c_i is level i's credit: per part, each level's own (level_credit: the increments
delta_i = Q_i - Q_{i-1} by default), one indicator per level, so the policy learns
p(a | s, base good, torso good, arms good): one coherent joint distribution, for any backbone,
joint denoisers included; flat, the whole-body credit u_L = Q_L - V, one indicator (RECAP on
this critic). Expert frames are positive on every indicator unless condition_expert_positive
is off, so "all positive" is a combination the data holds (docs/TRAINING.md).
CFGRL shows w acting as AWR's inverse temperature, chosen at run time.
"""

from __future__ import annotations

import torch

from hvd_adapters import objectives
from hvd_adapters.data.offline import SOURCE_NAMES
from hvd_adapters.extraction.base import (
    ExtractionContext,
    ExtractionMethod,
    PolicyTargets,
    require_critics,
    unit_weights,
)


def indicator_credit(cfg, advantages: torch.Tensor) -> torch.Tensor:
    """The credit each indicator reads, per critic chunk: [N, L] per part (the run's
    level_credit), [N, 1] flat (u_L = Q_L - V)."""
    if cfg.condition_levels == "flat":
        return advantages[:, -1:].float()
    return objectives.level_credit(advantages.float(), cfg.weighting_settings()["level_credit"])


def advantage_indicators(credit: torch.Tensor, task_index: torch.Tensor,
                         positive_share: float) -> torch.Tensor:
    """+1 where a column's credit [N, C] is above that task's (1 - positive_share) quantile of
    it, else -1: per task, since tasks differ in how much a chunk can gain."""
    out = -torch.ones_like(credit)
    for task in task_index.unique():
        rows = task_index == task
        threshold = torch.quantile(credit[rows].double(), 1.0 - positive_share, dim=0)
        out[rows] = torch.where(credit[rows].double() > threshold, 1.0, -1.0).to(out.dtype)
    return out


def sample_indicators(cfg, advantages: torch.Tensor, data, critic_rows: torch.Tensor
                      ) -> torch.Tensor:
    """Each policy sample's indicators [N, C]: those of the critic chunk of the actions it
    trains, expert samples positive (condition_expert_positive)."""
    per_chunk = advantage_indicators(indicator_credit(cfg, advantages), data.task_index,
                                     cfg.condition_positive_share)
    indicators = per_chunk[critic_rows]
    if cfg.condition_expert_positive:
        indicators[data.is_expert] = 1.0
    return indicators


# Below this share of the non-expert samples, "every indicator positive" (what inference
# samples) is mostly expert frames: the conditioned policy then imitates little beyond the
# experts. Measured on DP Cup Upright per part: 0.017 and 0.020 (docs/EVIDENCE.md, the grid).
RARE_ALL_POSITIVE_SHARE = 0.05


def indicator_diagnostics(indicators: torch.Tensor, source: torch.Tensor,
                          names: tuple[str, ...]) -> dict:
    """Per indicator, the positive share overall and by source; how often every indicator is
    positive outside the expert frames (the combination sampled must occur in the data), what
    share of those all-positive samples are expert frames, and whether that combination is
    rare outside them (RARE_ALL_POSITIVE_SHARE)."""
    levels = {}
    for i, name in enumerate(names):
        column = indicators[:, i] > 0
        levels[name] = {"positive_share": column.float().mean().item(),
                        "positive_share_by_source": {
                            sname: column[source == sid].float().mean().item()
                            for sid, sname in SOURCE_NAMES.items() if (source == sid).any()}}
    all_positive = (indicators > 0).all(dim=1)
    others = source != 0
    outside = all_positive[others].float().mean().item() if others.any() else None
    return {"levels": levels,
            "all_positive_share": all_positive.float().mean().item(),
            "all_positive_share_outside_expert": outside,
            "expert_share_of_all_positive": ((~others[all_positive]).float().mean().item()
                                             if all_positive.any() else None),
            "all_positive_rare": outside is not None and outside < RARE_ALL_POSITIVE_SHARE}


class AdvantageConditioned(ExtractionMethod):
    name = "conditioned"
    trains_critics = True
    summary = ("advantage-conditioned BC: L = mean_{D^O} l(a | s, I), I_i = 1[c_i above the "
               "task's quantile], dropped with condition_dropout; sampled with I = +1")

    def condition_dim(self, cfg, num_levels: int) -> int:
        return 1 if cfg.condition_levels == "flat" else num_levels

    def indicator_names(self, cfg, level_names: tuple[str, ...]) -> tuple[str, ...]:
        return ("whole_body",) if cfg.condition_levels == "flat" else tuple(level_names)

    def targets(self, ctx: ExtractionContext) -> PolicyTargets:
        advantages, _ = require_critics(ctx, self.name)
        n = ctx.data.num_frames
        return PolicyTargets(torch.arange(n), unit_weights(n, ctx.num_levels), 0.0,
                             condition=sample_indicators(ctx.cfg, advantages, ctx.data,
                                                         ctx.critic_rows),
                             condition_dropout=ctx.cfg.condition_dropout)

    def describe(self, cfg, factorises_by_part: bool) -> dict:
        return {"method": self.name, "summary": self.summary,
                "condition_levels": cfg.condition_levels,
                "condition_positive_share": cfg.condition_positive_share,
                "condition_dropout": cfg.condition_dropout,
                "condition_expert_positive": cfg.condition_expert_positive,
                "condition_guidance": cfg.condition_guidance,
                "why": ("the policy learns p(a | s, indicators) on all data with weights 1, and "
                        "is sampled with every indicator positive: a coherent joint "
                        "distribution whatever the backbone's factorisation")}
