"""%BC (Chen et al. 2021): IL, weights 1, on the top pct_bc_fraction of each task's episodes by
return: the baseline a user with rewards tries first."""

from __future__ import annotations

from hvd_adapters.data.select import top_return_frames
from hvd_adapters.extraction.base import (
    ExtractionContext,
    ExtractionMethod,
    PolicyTargets,
    unit_weights,
)


class PercentBC(ExtractionMethod):
    name = "pct_bc"
    summary = ("%BC: IL (weights 1) on the top pct_bc_fraction of each task's episodes by "
               "return")

    def targets(self, ctx: ExtractionContext) -> PolicyTargets:
        pool = top_return_frames(ctx.data, ctx.cfg.pct_bc_fraction).nonzero().squeeze(1)
        if len(pool) == 0:
            raise ValueError("method pct_bc kept no episode (pct_bc_fraction too small for the "
                             "episodes of a task)")
        return PolicyTargets(pool, unit_weights(ctx.data.num_frames, ctx.num_levels), 0.0)
