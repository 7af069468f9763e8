"""HVD's policy extraction: AWR + BC with the hierarchical critic's weights (paper Eq. 8-10).

    L = L_RL + beta L_BC,  L_RL = mean over D^O of W * l,  L_BC = mean over D^E of l  (Eq. 10)

W is per part or per sample (`awr_weights`):
- per_part (Eq. 8): each action dim weighted by its level's weight w_i (Eq. 7 on level i's
  credit). Coherent for a policy that factorises by part, p(a | s) = prod_i p(a_i | s, a_<i),
  each factor with its own loss (WB-VIMA): w_i then reweights factor i alone, so each factor
  follows its own part's credit given the parts decoded before it. (That is not whole-body
  AWR: weighting each factor's loss by its own weight is not weighting the joint likelihood by
  the product of the weights; benchmarks/extraction_toy.py measures the difference.)
- whole_body: one weight per sample, from the hierarchical critic's whole-body credit
  u_L = Q_L - V (the sum of the increments), on every dim. Right for a joint denoiser (DP,
  pi0's action expert, most LeRobot policies): a weight per dim would make each dim denoise a
  differently reweighted data set, E[w_d eps_d | x_t] / E[w_d | x_t], the score of no joint
  distribution, so samples could join parts that never went together (docs/TRAINING.md,
  benchmarks/extraction_toy.py).
- auto (the default): per_part where the backbone factorises by part
  (BackboneAdapter.factorises_by_part), else whole_body.
"""

from __future__ import annotations

import torch

from hvd_adapters import weights
from hvd_adapters.extraction.base import (
    ExtractionContext,
    ExtractionMethod,
    PolicyTargets,
    critic_weighted_targets,
)


def weight_mode(awr_weights: str, factorises_by_part: bool) -> str:
    """"per_part" or "whole_body": the setting, or for "auto" the backbone's factorisation."""
    if awr_weights != "auto":
        return awr_weights
    return "per_part" if factorises_by_part else "whole_body"


class HVD(ExtractionMethod):
    name = "hvd"
    trains_critics = True
    summary = ("HVD: L = mean_{D^O} W * l + beta mean_{D^E} l (Eq. 8-10), W from Eq. 7 per part "
               "or per sample")

    def level_weights(self, cfg, advantages: torch.Tensor, values: torch.Tensor | None,
                      factorises_by_part: bool) -> tuple[torch.Tensor, dict]:
        if weight_mode(cfg.awr_weights, factorises_by_part) == "whole_body":
            return weights.whole_body_weights(advantages, cfg, values)
        return weights.level_weights(advantages, cfg, values)

    def targets(self, ctx: ExtractionContext) -> PolicyTargets:
        return critic_weighted_targets(self, ctx, ctx.cfg.beta)

    def describe(self, cfg, factorises_by_part: bool) -> dict:
        mode = weight_mode(cfg.awr_weights, factorises_by_part)
        if cfg.awr_weights != "auto":
            why = f"awr_weights={cfg.awr_weights} was set"
        elif factorises_by_part:
            why = ("the policy decodes part by part (factorises_by_part): a part's weight "
                   "weights its own conditional factor")
        else:
            why = ("the policy denoises the whole action jointly: per-part weights would make "
                   "each dim fit a differently reweighted data set, so every dim takes the "
                   "sample's whole-body weight (Q_L - V)")
        return {"method": self.name, "summary": self.summary, "awr_weights": mode, "why": why}
