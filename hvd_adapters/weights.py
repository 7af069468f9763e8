"""From the critics to phase 2's weights, the one place of the weighting maths: the critic
losses of phase 1 (Eq. 4-6), every sample's advantages once the critics are trained, the
per-level weights (Eq. 7, by the run's weighting settings: presets, normalisation, clipping) or
one whole-body weight per sample, the weighted drawing of phase 2's batch with Eq. 10's BC term,
and the weights' diagnostics (effective sample size, clipped share, by source). Which of them a
run uses is its extraction method's choice (hvd_adapters/extraction/).
"""

from __future__ import annotations

import math
from typing import Protocol

import torch

from hvd_adapters import objectives
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork
from hvd_adapters.data.offline import SOURCE_NAMES
from hvd_adapters.data.windows import BatchMaker


class WeightSettings(Protocol):
    """What the weighting maths reads of a run's settings (HVDConfig is one). A protocol, not
    HVDConfig itself: config.py reads the extraction registry, which builds on this module."""

    alpha: float
    mc_return_mix: float
    weight_clip: float

    def weighting_settings(self) -> dict: ...


def critic_losses(q: HierarchicalQNetwork, q_target: HierarchicalQNetwork, v: ValueNetwork,
                  batch: dict, cfg: WeightSettings) -> tuple[torch.Tensor, dict]:
    """L_Q (Eq. 5) against the chunk target (Eq. 4) + L_V (Eq. 6) against the target copy.

    `u_clipped` is the share of alpha*u above objectives.U_CLIP, where Eq. 6 continues as its
    tangent (the overflow guard) instead of the exponential.
    """
    with torch.no_grad():
        next_value = v(batch["next_obs"])
        target = objectives.chunk_td_target(batch["chunk_return"], next_value,
                                            batch["terminal"], batch["discount"])
        if cfg.mc_return_mix > 0:
            target = objectives.mixed_target(target, batch["mc_return"], batch["mc_discount"],
                                             v(batch["episode_end_obs"]), cfg.mc_return_mix)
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


@torch.no_grad()
def compute_advantages(q_target: HierarchicalQNetwork, v: ValueNetwork, batches: BatchMaker,
                       batch_size: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """u_i = Q_target_i(s, a_{<=i}) - V(s) for every sample of the dataset, [N, L], and V(s),
    [N] (for HVDConfig.state_value_share).

    A chunk without a TD target (a truncated episode's last frame) was never fitted: its
    advantage is 0, no evidence either way."""
    q_target.eval()
    v.eval()
    n = batches.data.num_frames
    advantages = torch.zeros(n, q_target.hierarchy.num_levels)
    values = torch.zeros(n)
    for start in range(0, n, batch_size):
        idx = torch.arange(start, min(start + batch_size, n))
        # the sample's own observation only: a critic batch's next observation would double the
        # frames read and the pass's peak memory (3 cameras, 256 samples: ~0.35 GB of floats)
        obs = batches.observation(idx)
        value = v(obs)
        advantages[idx] = (q_target(obs, batches.chunk_actions(idx)) - value.unsqueeze(-1)).cpu()
        values[idx] = value.cpu()
    return advantages * batches.windows.has_target.unsqueeze(1), values


def level_weights(advantages: torch.Tensor, cfg: WeightSettings,
                  values: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Per-level weights [N, L] of every sample (paper Eq. 8's W per part), once (critics are
    frozen in phase 2), by the run's weighting settings (HVDConfig.weighting_settings), + their
    stats: `credit_weights` of each level's credit (step 0 below)."""
    settings = cfg.weighting_settings()
    u = objectives.level_credit(advantages.float(), settings["level_credit"])
    return credit_weights(u, cfg, values, settings)


def whole_body_weights(advantages: torch.Tensor, cfg: WeightSettings,
                       values: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """One weight per sample, on every level [N, L]: `credit_weights` of the hierarchical
    critic's whole-body credit u_L = Q_L - V(s) (the sum of the increments) on every level,
    i.e. the flat formula on the top level's credit. Computed on the credit repeated per level
    (not on one column, broadcast), so that where every level's own credit equals u_L the
    per-part weights are these, bit for bit (a column's sums run in the same order)."""
    whole = advantages[:, -1:].float().expand(-1, advantages.shape[1]).contiguous()
    return credit_weights(whole, cfg, values, cfg.weighting_settings())


def credit_weights(u: torch.Tensor, cfg: WeightSettings, values: torch.Tensor | None,
                   settings: dict) -> tuple[torch.Tensor, dict]:
    """Weights [N, C] of credits u [N, C] (one column per level, or one for the whole body) by
    the weighting `settings`, + their stats.

    0. the credits: each level's by `level_credit` (objectives.level_credit: u_i = Q_i - V as
       cached, or the increments Q_i - Q_{i-1}; level_weights), or the whole body's u_L
       (whole_body_weights); then, with state_value_share kappa < 1, + (1 - kappa)
       (V(s) - mean V) on every column (`values`: V(s), [N]), i.e. Q_i (or the increment)
       compared with kappa V(s) + (1 - kappa) mean V;
    1. advantages u [N, L]: as they are, divided by each level's std ("std"), or centred and
       divided ("standardize");
    2. a weight function of alpha_w * u: Eq. 7 ("eq7"), AWR's exp ("exp") or the filter
       1[u > 0]; alpha_w is weight_temperature, alpha (Eq. 6's temperature, the paper's tie), or per
       level the temperature whose weights have an effective sample size of target_ess * N;
    3. clipped at weight_clip; with weight_normalization "mean", each level scaled to mean 1 with no
       weight above weight_clip times the mean.
    """
    if settings["state_value_share"] < 1:
        if values is None:
            raise ValueError("state_value_share < 1 needs the values V(s) cached with the "
                             "advantages; this run's phase 1 predates them: train its critics "
                             "again (hvd-wrap critics)")
        centred = (values.float() - values.float().mean()).unsqueeze(1)
        u = u + (1.0 - settings["state_value_share"]) * centred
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
        alpha_w = (settings["weight_temperature"] if settings["weight_temperature"] is not None
                   else cfg.alpha)
        temperature = torch.full((levels,), float(alpha_w))
    if settings["weight_normalization"] == "mean":
        # Mean 1 per level, and no weight above weight_clip times that mean. Scaled in log space
        # (the weights' constant factor cancels), so neither exp's overflow clip nor weight_clip
        # acts on the raw scale, where both depend on the temperature: at a sharp target_ess a whole
        # high-advantage mode passed a raw weight_clip, the clip made the weights a filter of that
        # mode and the ESS stayed above the target (0.36-0.54 for 0.2 on WB-Sim).
        if function == "filter":
            log_w = torch.log(_weight_function(u, function, temperature, float("inf")).double())
        else:
            log_w = _log_weight(temperature.double() * u.double(), function)
        log_total = torch.logsumexp(log_w, 0, keepdim=True)
        # a level whose weights are all 0 (the filter with no positive advantage) stays 0
        unclipped = torch.where(torch.isfinite(log_total),
                                torch.exp(log_w - log_total + math.log(len(u))), 0.0)
        cap = _cap_over_mean(unclipped, cfg.weight_clip)
        weights = unclipped.clamp(max=cap)
        weights = (weights / weights.mean(dim=0, keepdim=True).clamp(min=1e-12)).float()
        clipped = (unclipped >= cap).float()
    else:
        unclipped = _weight_function(u, function, temperature, float("inf"))
        weights = unclipped.clamp(max=cfg.weight_clip)
        clipped = (unclipped >= cfg.weight_clip).float()
    return weights, {"fraction_clipped": clipped.mean().item(),
                     "fraction_clipped_by_level": clipped.mean(dim=0).tolist(),
                     "weight_alpha_by_level": temperature.tolist(), **settings}


def _cap_over_mean(weights: torch.Tensor, ratio: float, iterations: int = 200) -> torch.Tensor:
    """Per column of weights [N, L], the cap c with c = ratio * mean(min(w, c)): capped there,
    no weight exceeds `ratio` times the column's mean. The fixed-point iteration from
    c = ratio * mean(w) falls monotonically to it. A column with no more than N / ratio
    positive weights has no such cap (all of its weight sits on fewer samples than that): it
    is left uncapped (inf)."""
    cap = ratio * weights.mean(dim=0, keepdim=True)
    for _ in range(iterations):
        new = ratio * weights.clamp(max=cap).mean(dim=0, keepdim=True)
        if torch.allclose(new, cap, rtol=1e-9, atol=0.0):
            cap = new
            break
        cap = new
    possible = (weights > 0).sum(dim=0, keepdim=True) * ratio > len(weights)
    return torch.where(possible, cap, torch.full_like(cap, float("inf")))


def _weight_function(u: torch.Tensor, function: str, alpha: torch.Tensor, weight_clip: float
                     ) -> torch.Tensor:
    if function == "filter":
        return objectives.filter_weights(u)
    if function == "exp":
        return objectives.exp_advantage_weights(u, alpha, weight_clip)
    return objectives.eq7_weights(u, alpha, weight_clip)


def sample_weights(level_weights: torch.Tensor, level_of_dim: torch.Tensor,
                   is_expert: torch.Tensor, beta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One weight per sample whose draws reproduce Eq. 10 in expectation.

    Over a batch drawn uniformly, Eq. 10 is in expectation (1/N) sum_b mean_{t,d} c[b, t, d] l,
    with c = W + beta 1[b in D^E] / p_E (Eq. 8's weights plus the BC term; p_E the expert share
    of the samples). Drawing b with probability s_b / sum(s), s_b = mean_d c[b, d] scaled to
    mean 1, and weighting its elements by c / s_b (beta 0 in `policy_loss`) gives the same
    expectation. level_weights [N, L]; level_of_dim [D]; is_expert [N] bool. Returns (s [N],
    the BC term beta 1[b in D^E] / p_E [N] that c adds to W)."""
    per_dim = objectives.per_element_weights(level_weights, level_of_dim, 1)[:, 0]  # [N, D]
    expert = is_expert.to(per_dim.dtype)
    bc_term = beta * expert / expert.mean().clamp(min=1e-12)
    s = per_dim.mean(1) + bc_term
    return s / s.mean().clamp(min=1e-12), bc_term


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """Kish's ESS as a share of the samples, per column: (sum w)^2 / (N sum w^2), in (0, 1]."""
    w = weights.double()
    return (w.sum(0) ** 2 / (len(w) * (w * w).sum(0)).clamp(min=1e-300)).float()


def ess_temperature(u: torch.Tensor, function: str, target: float,
                    lo: float = 1e-3, hi: float = 1e3, iterations: int = 60) -> float:
    """The temperature alpha_w whose weights of u [N] reach ESS/N = target, by bisection in
    log alpha. ESS is computed from log-weights, unclipped (ESS falls monotonically as alpha
    grows only without the weight_clip and overflow clips); the run's stats show the ESS the clipped
    weights reach (with weight_normalization "mean", the target unless weight_clip caps many).
    Where even `hi` keeps ESS above the target (equal advantages), `hi` is returned."""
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
                 "weight_temperature": None if math.isnan(alpha_w) else alpha_w,
                 "ess": ess[i].item(), "weight_mean_by_source": {}}
        for sid, sname in SOURCE_NAMES.items():
            mask = source == sid
            if mask.any():
                level["weight_mean_by_source"][sname] = weights[mask, i].mean().item()
        out["levels"][name] = level
    out["nearly_flat"] = bool((weights.std(dim=0) < FLAT_WEIGHT_STD).all())
    return out
