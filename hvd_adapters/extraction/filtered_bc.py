"""Advantage-filtered BC (a baseline, not the paper's): per level, weight 1 where the level's
advantage is > 0, else 0, scaled to mean 1 (BC on the kept elements, no BC term)."""

from __future__ import annotations

import torch

from hvd_adapters import weights
from hvd_adapters.extraction.base import (
    ExtractionContext,
    ExtractionMethod,
    PolicyTargets,
    critic_weighted_targets,
)


class FilteredBC(ExtractionMethod):
    name = "filtered_bc"
    trains_critics = True
    summary = "advantage-filtered BC: w_i = 1[u_i > 0], scaled to mean 1, per level"

    def weighting_settings(self, cfg) -> dict:
        """Its own weighting: 1 where u > 0 (u_i = Q_i - V unless level_credit says
        otherwise), scaled to mean 1; state_value_share as set (default 1)."""
        baseline = cfg.state_value_share if cfg.state_value_share is not None else 1.0
        return {"state_value_share": baseline, "advantage_normalization": "none",
                "weight_function": "filter", "weight_temperature": None, "target_ess": None,
                "weight_normalization": "mean", "level_credit": cfg.level_credit or "paper"}

    def level_weights(self, cfg, advantages: torch.Tensor, values: torch.Tensor | None,
                      factorises_by_part: bool) -> tuple[torch.Tensor, dict]:
        return weights.level_weights(advantages, cfg, values)

    def targets(self, ctx: ExtractionContext) -> PolicyTargets:
        return critic_weighted_targets(self, ctx, 0.0)  # the kept ones only: no BC term
