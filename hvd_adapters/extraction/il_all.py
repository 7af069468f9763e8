"""IL on all data: the backbone's own loss, weights 1, on every sample (imitates the mistakes)."""

from __future__ import annotations

import torch

from hvd_adapters.extraction.base import (
    ExtractionContext,
    ExtractionMethod,
    PolicyTargets,
    unit_weights,
)


class ILAll(ExtractionMethod):
    name = "il_all"
    summary = "IL on all data: L = mean over D^O of the backbone's loss (weights 1)"

    def targets(self, ctx: ExtractionContext) -> PolicyTargets:
        n = ctx.data.num_frames
        return PolicyTargets(torch.arange(n), unit_weights(n, ctx.num_levels), 0.0)
