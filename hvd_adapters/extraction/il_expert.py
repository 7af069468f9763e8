"""IL on the expert part: the backbone's own loss, weights 1, on the expert samples D^E alone."""

from __future__ import annotations

from hvd_adapters.extraction.base import (
    ExtractionContext,
    ExtractionMethod,
    PolicyTargets,
    unit_weights,
)


class ILExpert(ExtractionMethod):
    name = "il_expert"
    summary = "IL on the expert part: L = mean over D^E of the backbone's loss (weights 1)"

    def targets(self, ctx: ExtractionContext) -> PolicyTargets:
        pool = ctx.data.is_expert.nonzero().squeeze(1)
        if len(pool) == 0:
            raise ValueError("method il_expert needs expert episodes (source 0); none found")
        return PolicyTargets(pool, unit_weights(ctx.data.num_frames, ctx.num_levels), 0.0)
