"""The HVD objectives, one function per equation (docs/ARCHITECTURE.md "The method, precisely").

Equation numbers are the HVD paper's; the formulas are those of docs/ARCHITECTURE.md, which
correct the paper's typos. Nothing else lives here: no networks, no data handling.

Shapes: B samples, L hierarchy levels, T the backbone's prediction horizon, D action dims.
"""

from __future__ import annotations

import torch

# exp(U_CLIP) ~ 2.7e8: far above any useful weight, far below float32 overflow (exp(88)).
U_CLIP = 20.0
# Below this |alpha*u|, expm1(x)/x is replaced by its Taylor series 1 + x/2 + x^2/6.
SMALL_X = 1e-4


def chunk_td_target(
    chunk_return: torch.Tensor,
    next_value: torch.Tensor,
    done: torch.Tensor,
    discount_to_next: torch.Tensor,
) -> torch.Tensor:
    """Chunk TD target (Eq. 4, method item 1): y = R + gamma^n * (1 - done) * V(s^{h+n}).

    `chunk_return` [B] is R = sum_{j=h}^{h+n-1} gamma^(j-h) r_j, folded in by the data loader;
    `discount_to_next` [B] is gamma^n with n = k, or the shorter length of a chunk cut at the
    episode end; `done` [B] is 1 where the chunk reached a terminal step (no bootstrap).
    V is held without gradient, as in IQL/IDQL.
    """
    return chunk_return + discount_to_next * (1.0 - done.float()) * next_value.detach()


def mixed_target(td_target: torch.Tensor, mc_return: torch.Tensor, mc_discount: torch.Tensor,
                 end_value: torch.Tensor, mix: float) -> torch.Tensor:
    """Monte-Carlo mixing of the chunk target (not in the paper; a lambda-return between the
    one-chunk TD target and the episode's observed return): y = (1 - mix) y_TD + mix y_MC with
    y_MC = G_h + gamma^(e-h) V(s_e) on a truncated end (mc_discount 0 on a terminal end).
    The observed return carries the episode's outcome to every chunk at once, where TD needs
    one bootstrap per chunk to bring it back."""
    mc = mc_return + mc_discount * end_value.detach()
    return (1.0 - mix) * td_target + mix * mc


def q_loss(q_values: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Hierarchical TD loss (Eq. 5): L_Q = mean_h sum_i (y - Q_i)^2.

    q_values [B, L], target [B] (the same target for every level: each Q_i estimates the
    whole-body return given the actions of levels <= i).
    """
    return (target.detach().unsqueeze(-1) - q_values).pow(2).sum(dim=-1).mean()


def value_loss(
    q_target_values: torch.Tensor, value: torch.Tensor, alpha: float = 1.0
) -> torch.Tensor:
    """Exponential (LINEX) value loss (Eq. 6, IDQL):
    u_i = Q_target_i - V, L_V = mean sum_i [exp(alpha u_i) - alpha u_i - 1].

    q_target_values [B, L] come from the slowly updated copy of Q (no gradient), value [B].
    Above x = alpha*u = U_CLIP the loss continues as its tangent line, so it cannot overflow and
    still pushes V up with a bounded gradient; below it is the formula itself (exp(x) -> 0).
    """
    u = q_target_values.detach() - value.unsqueeze(-1)
    x = alpha * u
    x_safe = x.clamp(max=U_CLIP)
    exact = torch.expm1(x_safe) - x_safe
    slope = torch.expm1(torch.tensor(U_CLIP, dtype=x.dtype))
    tangent = (torch.expm1(torch.tensor(U_CLIP, dtype=x.dtype)) - U_CLIP) + slope * (x - U_CLIP)
    return torch.where(x > U_CLIP, tangent, exact).sum(dim=-1).mean()


def level_credit(advantage: torch.Tensor, mode: str = "paper") -> torch.Tensor:
    """Each level's own advantage (method item 3, "Level credit") from u [B, L], where
    u_i = Q_i(s, a_<=i) - V(s) is Eq. 7's input.

    - "paper": u_i itself; it carries every earlier level's error (a base mistake lowers the
      torso's and arms' u too);
    - "increment": delta_i = Q_i - Q_{i-1} with Q_0 = V, i.e. delta_1 = u_1 and
      delta_i = u_i - u_{i-1}: the share of the whole-body advantage that level i's own actions
      add. The increments sum to u_L = Q_L - V exactly.
    """
    if mode == "paper":
        return advantage
    if mode == "increment":
        return torch.diff(advantage, dim=-1, prepend=torch.zeros_like(advantage[..., :1]))
    raise ValueError(f"level_credit {mode!r} is not one of ('paper', 'increment')")


def eq7_weights(
    advantage: torch.Tensor, alpha: float | torch.Tensor = 1.0, weight_clip: float = 100.0
) -> torch.Tensor:
    """Per-level advantage weights (Eq. 7): w_i = alpha |exp(alpha u_i) - 1| / |u_i|, clipped at
    weight_clip.

    This is |f'(u)| / |u| of Eq. 6's loss f(u) = exp(alpha u) - alpha u. Written with
    x = alpha u it is alpha^2 * |expm1(x) / x|, whose limit at u -> 0 is alpha^2; near 0 the
    Taylor series avoids 0/0, and x is clipped so exp cannot overflow. Input any shape;
    `alpha` a float or a tensor broadcast against it (one temperature per level).
    """
    x = (alpha * advantage).clamp(-U_CLIP, U_CLIP)
    small = x.abs() < SMALL_X
    safe_x = torch.where(small, torch.ones_like(x), x)
    ratio = torch.where(small, 1.0 + x / 2.0 + x * x / 6.0, torch.expm1(safe_x) / safe_x)
    return (alpha * alpha * ratio.abs()).clamp(max=weight_clip)


def exp_advantage_weights(
    advantage: torch.Tensor, alpha: float | torch.Tensor = 1.0, weight_clip: float = 100.0
) -> torch.Tensor:
    """AWR's exponential weights (Peng et al. 2019; IQL's policy extraction), an alternative to
    Eq. 7 that offline-RL users know: w_i = exp(alpha * u_i), clipped at weight_clip.

    Unlike Eq. 7 it is 1 at u = 0 whatever alpha is, so alpha sharpens the weights without
    inflating L_RL against beta * L_BC. `alpha` a float or a tensor broadcast against u (one
    temperature per level). Input any shape.
    """
    x = (alpha * advantage).clamp(-U_CLIP, U_CLIP)
    return torch.exp(x).clamp(max=weight_clip)


def filter_weights(advantage: torch.Tensor) -> torch.Tensor:
    """Advantage-filtered BC (a baseline, not the paper's): w_i = 1 where u_i > 0, else 0."""
    return (advantage > 0).to(advantage.dtype)


def per_element_weights(
    level_weights: torch.Tensor, level_of_dim: torch.Tensor, horizon: int
) -> torch.Tensor:
    """Broadcast per-level weights to the policy loss's elements (Eq. 8):
    W[b, t, d] = w_{level(d)}[b], for every step t of the backbone's horizon.

    level_weights [B, L]; level_of_dim [D] (long, -1 for ignored dims, which get weight 1).
    Returns [B, T, D].
    """
    gathered = level_weights[:, level_of_dim.clamp(min=0)]  # [B, D]
    ignored = (level_of_dim < 0).unsqueeze(0)
    gathered = torch.where(ignored, torch.ones_like(gathered), gathered)
    return gathered.unsqueeze(1).expand(-1, horizon, -1)


def policy_loss(
    element_loss: torch.Tensor,
    element_weights: torch.Tensor,
    is_expert: torch.Tensor,
    beta: float = 1.0,
    element_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reweighted policy loss (Eq. 8-10): L = L_RL + beta * L_BC.

    L_RL = mean over all samples (offline set D^O, experts included), steps and dims of W * l;
    L_BC = mean over the expert samples (D^E) in the batch, steps and dims of l (0 when the batch
    has none). element_loss, element_weights, element_mask [B, T, D]; is_expert [B] bool.
    `element_mask` (1 = real element) drops padded elements from both means, as the backbone's
    own loss does; with all weights 1, no mask and beta = 0, L is the backbone's native mean loss.
    Returns (L, L_RL, L_BC).
    """
    if element_mask is None:
        element_mask = torch.ones_like(element_loss)
    element_mask = element_mask.to(element_loss.dtype)
    l_rl = (element_weights * element_loss * element_mask).sum() / element_mask.sum().clamp(min=1)
    expert = is_expert.to(element_loss.dtype).view(-1, 1, 1)
    expert_mask = element_mask * expert
    l_bc = (element_loss * expert_mask).sum() / expert_mask.sum().clamp(min=1)
    return l_rl + beta * l_bc, l_rl, l_bc


def ema_update(target: torch.nn.Module, online: torch.nn.Module, tau: float) -> None:
    """Slowly updated critic copy for Eq. 6: theta_target <- (1 - tau) theta_target + tau theta."""
    with torch.no_grad():
        for p_t, p in zip(target.parameters(), online.parameters(), strict=True):
            p_t.lerp_(p, tau)
