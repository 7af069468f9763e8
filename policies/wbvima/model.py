"""WB-VIMA (Jiang et al. 2025, BEHAVIOR Robot Suite), written from its description.

    point cloud [B, n, N, 6] --PointNet--> token ┐
    state [B, n, S] ---------MLP---------> token ├─ per step: [state, cloud, readout] x n steps
                                 learned readout ┘        │ causal GPT (GEGLU)
                                                          ▼
                               readout of the last step: obs feature c [B, E]
    part 1 (e.g. base):  eps_1(a_1^t, t, c)
    part 2 (torso):      eps_2(a_2^t, t, c, a_1)            a_j: ground truth in training,
    part 3 (arms):       eps_3(a_3^t, t, c, a_1, a_2)       the part's own DDIM sample at inference

Built with `condition_dim` C > 0 (advantage-conditioned extraction), the heads read
c + W z instead of c, z [B, C] the advantage indicators (+1 / -1, 0 = dropped) and W a bias-free
linear embedding, so z = 0 is exactly the unconditional feature c. `sample(..., guidance=w)`
applies classifier-free guidance at every DDIM step of every part,
eps = (1 - w) eps(c) + w eps(c + W z), each later part conditioned on the guided samples of the
earlier ones in both branches.

The decoding order and each part's action dims come from the ActionHierarchy the adapter passes
in (`parts`); nothing here names a body part. Each part draws its own noise and diffusion step,
as WB-VIMA trains, and the loss is the epsilon-MSE of every part's head.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from hvd_adapters.critics.point_cloud import PointNet
from hvd_policies.wbvima.config import WBVIMAConfig
from hvd_policies.wbvima.point_cloud import downsample


def relu_mlp(in_dim: int, hidden_dim: int, hidden_depth: int, out_dim: int) -> nn.Sequential:
    """Linear -> ReLU, `hidden_depth` times, then Linear -> ReLU to `out_dim`."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(hidden_depth):
        layers += [nn.Linear(width, hidden_dim), nn.ReLU()]
        width = hidden_dim
    layers += [nn.Linear(width, out_dim), nn.ReLU()]
    return nn.Sequential(*layers)


# ---- the transformer: a nanoGPT-style pre-LayerNorm block with a GEGLU MLP ------------------


class SelfAttention(nn.Module):
    def __init__(self, n_embd: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head = n_head
        self.dropout = dropout
        self.qkv = nn.Linear(n_embd, 3 * n_embd)
        self.proj = nn.Linear(n_embd, n_embd)
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        b, length, e = x.shape
        q, k, v = self.qkv(x).split(e, dim=-1)
        # [B, L, E] -> [B, heads, L, E / heads]
        q, k, v = (
            z.view(b, length, self.n_head, e // self.n_head).transpose(1, 2) for z in (q, k, v)
        )
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=allowed, dropout_p=self.dropout if self.training else 0.0
        )
        y = y.transpose(1, 2).reshape(b, length, e)
        return self.resid_drop(self.proj(y))


class GEGLU(nn.Module):
    """x -> W_out (GELU(W_a x) * W_g x): the gated MLP of the transformer block."""

    def __init__(self, n_embd: int, hidden: int, dropout: float):
        super().__init__()
        self.fc = nn.Linear(n_embd, 2 * hidden)
        self.out = nn.Linear(hidden, n_embd)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, gate = self.fc(x).chunk(2, dim=-1)
        return self.drop(self.out(F.gelu(a) * gate))


class Block(nn.Module):
    def __init__(self, n_embd: int, n_head: int, mlp_hidden: int, dropout: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(n_embd)
        self.attn = SelfAttention(n_embd, n_head, dropout)
        self.ln_2 = nn.LayerNorm(n_embd)
        self.mlp = GEGLU(n_embd, mlp_hidden, dropout)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), allowed)
        return x + self.mlp(self.ln_2(x))


class GPT(nn.Module):
    """Learned position embeddings, `n_layer` blocks, a final LayerNorm; masks come from outside."""

    def __init__(self, n_positions: int, config: WBVIMAConfig):
        super().__init__()
        e = config.n_embd
        self.pos_emb = nn.Embedding(n_positions, e)
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(
            Block(e, config.n_head, config.mlp_ratio * e, config.dropout)
            for _ in range(config.n_layer)
        )
        self.ln_f = nn.LayerNorm(e)

    def forward(
        self, tokens: torch.Tensor, position_ids: torch.Tensor, allowed: torch.Tensor
    ) -> torch.Tensor:
        x = self.drop(tokens + self.pos_emb(position_ids))
        for block in self.blocks:
            x = block(x, allowed)
        return self.ln_f(x)


# ---- one conditional diffusion head per body part -----------------------------------------


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps: [B] -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
    angles = t.float().unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish over the chunk's time axis: [B, C_in, T] -> [B, C_out, T]."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(n_groups, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(self.norm(self.conv(x)))


class FiLMResBlock(nn.Module):
    """Two conv blocks, the first's output scaled and shifted by the condition (FiLM)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv_1 = ConvBlock(c_in, c_out, kernel_size, n_groups)
        self.conv_2 = ConvBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Linear(cond_dim, 2 * c_out)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(F.mish(cond)).unsqueeze(-1).chunk(2, dim=1)  # [B, C_out, 1]
        h = self.conv_1(x) * (1 + scale) + shift
        return self.conv_2(h) + self.skip(x)


class PartDenoiser(nn.Module):
    """eps(a^t, t, cond) for one part's chunk [B, T, D_part]; cond = obs feature + earlier parts."""

    def __init__(self, action_dim: int, cond_dim: int, config: WBVIMAConfig):
        super().__init__()
        d = config.diffusion_step_embed_dim
        self.step_dim = d
        self.step_mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        widths = (action_dim, *config.head_channels)
        self.blocks = nn.ModuleList(
            FiLMResBlock(c_in, c_out, cond_dim + d, config.head_kernel_size, config.head_n_groups)
            for c_in, c_out in zip(widths[:-1], widths[1:], strict=True)
        )
        self.out = nn.Conv1d(widths[-1], action_dim, 1)

    def forward(self, noisy: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        cond = torch.cat([cond, self.step_mlp(timestep_embedding(t, self.step_dim))], dim=-1)
        x = noisy.transpose(1, 2)  # [B, D_part, T]
        for block in self.blocks:
            x = block(x, cond)
        return self.out(x).transpose(1, 2)


# ---- the whole policy ------------------------------------------------------------------------


class WBVIMA(nn.Module):
    """Observation encoder + transformer + one diffusion head per part, in decoding order.

    parts: (name, action dims) in decoding order, covering every action dim exactly once.
    condition_dim: size of the conditioning input z (0: none, no extra parameters).
    """

    def __init__(
        self,
        config: WBVIMAConfig,
        state_dim: int,
        parts: Sequence[tuple[str, Sequence[int]]],
        use_point_cloud: bool,
        condition_dim: int = 0,
    ):
        super().__init__()
        self.config = config
        self.parts = [(name, list(dims)) for name, dims in parts]
        self.action_dim = sum(len(dims) for _, dims in self.parts)
        e = config.n_embd
        self.state_mlp = relu_mlp(
            state_dim, config.prop_hidden_dim, config.prop_hidden_depth, config.prop_output_dim
        )
        self.state_proj = nn.Linear(config.prop_output_dim, e)
        self.pointnet = None
        if use_point_cloud:
            self.pointnet = PointNet(
                6,
                config.pointnet_hidden_dim,
                config.pointnet_hidden_depth,
                config.pointnet_output_dim,
            )
            self.point_proj = nn.Linear(config.pointnet_output_dim, e)
        self.readout = nn.Parameter(torch.zeros(e))
        self.tokens_per_step = 3 if use_point_cloud else 2
        self.transformer = GPT(2 * config.n_obs_steps, config)
        # Per step: observation tokens share a position, the readout token takes the next one.
        # A token sees tokens up to itself, never a readout token (readouts only read).
        n_obs = self.tokens_per_step - 1
        length = config.n_obs_steps * self.tokens_per_step
        step, slot = (
            torch.arange(length) // self.tokens_per_step,
            torch.arange(length) % self.tokens_per_step,
        )
        is_readout = slot == n_obs
        causal = torch.ones(length, length, dtype=torch.bool).tril()
        self.register_buffer("position_ids", 2 * step + is_readout.long(), persistent=False)
        self.register_buffer("allowed", causal & ~is_readout.unsqueeze(0), persistent=False)

        self.heads = nn.ModuleDict()
        earlier = 0
        for name, dims in self.parts:
            self.heads[name] = PartDenoiser(len(dims), e + config.horizon * earlier, config)
            earlier += len(dims)
        schedule = {
            "num_train_timesteps": config.num_train_timesteps,
            "beta_schedule": config.beta_schedule,
            "beta_start": config.beta_start,
            "beta_end": config.beta_end,
            "clip_sample": config.clip_sample,
            "prediction_type": "epsilon",
        }
        self.train_scheduler = DDPMScheduler(**schedule)
        self.sample_scheduler = DDIMScheduler(**schedule, set_alpha_to_one=True, steps_offset=0)
        # Built last, and only when asked for, so that an unconditioned WB-VIMA keeps its
        # parameters, state_dict keys and initialisation draws. No bias: z = 0 adds nothing.
        if condition_dim < 0:
            raise ValueError(f"condition_dim={condition_dim} must be >= 0")
        self.condition_dim = condition_dim
        self.condition_embed = nn.Linear(condition_dim, e, bias=False) if condition_dim else None

    # ---- observation -> feature -----------------------------------------------------------
    def encode(self, state: torch.Tensor, point_cloud: torch.Tensor | None) -> torch.Tensor:
        """state [B, n, S], point_cloud [B, n, N, 6] -> the last step's readout feature [B, E]."""
        b, n = state.shape[:2]
        if n != self.config.n_obs_steps:
            raise ValueError(
                f"WB-VIMA reads {self.config.n_obs_steps} observation steps, the batch has {n}"
            )
        tokens = [self.state_proj(self.state_mlp(state))]  # [B, n, E] each
        if self.pointnet is not None:
            if point_cloud is None:
                raise ValueError("this WB-VIMA reads observation.point_cloud; the batch has none")
            if point_cloud.shape[-2] > self.config.num_points:
                point_cloud = downsample(
                    point_cloud, self.config.num_points, self.config.downsample
                )
            tokens.append(self.point_proj(self.pointnet(point_cloud)))
        tokens.append(self.readout.expand(b, n, -1))
        seq = torch.stack(tokens, dim=2).reshape(b, n * self.tokens_per_step, -1)
        out = self.transformer(seq, self.position_ids, self.allowed)
        return out[:, -1]  # the last token is the newest step's readout

    def condition_feature(
        self, feature: torch.Tensor, condition: torch.Tensor | None
    ) -> torch.Tensor:
        """The feature the heads read: obs feature [B, E] + embedding of condition [B, C]
        (the obs feature itself on an unconditioned WB-VIMA, whose condition must be None)."""
        if self.condition_embed is None:
            if condition is not None:
                raise ValueError("this WB-VIMA was built without a condition input "
                                 "(condition_dim 0) but was given one")
            return feature
        if condition is None:
            raise ValueError(
                f"this WB-VIMA is conditioned (condition_dim {self.condition_dim}); "
                "the batch has no 'condition'"
            )
        if tuple(condition.shape) != (feature.shape[0], self.condition_dim):
            raise ValueError(
                f"condition must be [B={feature.shape[0]}, condition_dim={self.condition_dim}], "
                f"got {list(condition.shape)}"
            )
        return feature + self.condition_embed(
            condition.to(device=feature.device, dtype=feature.dtype)
        )

    def _condition(self, feature: torch.Tensor, earlier: Sequence[torch.Tensor]) -> torch.Tensor:
        """[obs feature, earlier parts' chunks flattened] -> [B, E + T * D_earlier]."""
        return torch.cat([feature, *(a.flatten(1) for a in earlier)], dim=-1)

    # ---- training ---------------------------------------------------------------------------
    def part_errors(
        self, feature: torch.Tensor, action: torch.Tensor, condition: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Squared epsilon errors per part, {name: [B, T, D_part]}; earlier parts condition
        later heads with their ground-truth actions. condition [B, C]: a conditioned model's z."""
        feature = self.condition_feature(feature, condition)
        errors, earlier = {}, []
        for name, dims in self.parts:
            target = action[..., dims]
            noise = torch.randn_like(target)
            t = torch.randint(
                0, self.config.num_train_timesteps, (action.shape[0],), device=action.device
            )
            noisy = self.train_scheduler.add_noise(target, noise, t)
            pred = self.heads[name](noisy, t, self._condition(feature, earlier))
            errors[name] = (pred - noise).pow(2)
            earlier.append(target)
        return errors

    def assemble(self, per_part: dict[str, torch.Tensor]) -> torch.Tensor:
        """{name: [B, T, D_part]} -> [B, T, action_dim], each part at its own dims."""
        first = next(iter(per_part.values()))
        out = first.new_zeros(*first.shape[:2], self.action_dim)
        for name, dims in self.parts:
            out[..., dims] = per_part[name]
        return out

    def compute_loss(
        self,
        state: torch.Tensor,
        point_cloud: torch.Tensor | None,
        action: torch.Tensor,
        valid: torch.Tensor | None = None,
        condition: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """WB-VIMA's training loss: every head's epsilon-MSE over its own dims, the parts
        combined by their share of the dims (= the mean over all elements).

        valid [B, T] (1 = a step inside the episode) drops padded steps when given;
        condition [B, C] is a conditioned model's z.
        """
        errors = self.part_errors(self.encode(state, point_cloud), action, condition)
        if valid is None:
            valid = action.new_ones(action.shape[:2])
        valid = valid.to(action.dtype).unsqueeze(-1)
        count = valid.sum().clamp(min=1) * self.action_dim
        return sum((err * valid).sum() for err in errors.values()) / count

    # ---- inference ----------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        feature: torch.Tensor,
        condition: torch.Tensor | None = None,
        guidance: float = 1.0,
    ) -> torch.Tensor:
        """DDIM, part by part in decoding order: obs feature [B, E] -> actions [B, T, action_dim].

        condition [B, C]: a conditioned model's z. guidance w != 1 samples with classifier-free
        guidance, eps = (1 - w) eps(z = 0) + w eps(z) at every step of every part, the guided
        samples of earlier parts conditioning later ones in both branches; w = 1 evaluates only
        the conditioned branch (the plain conditioned sample, bit for bit).
        """
        guided = guidance != 1.0
        if guided and condition is None:
            raise ValueError("classifier-free guidance needs a conditioned WB-VIMA and a condition")
        conditioned = self.condition_feature(feature, condition)
        if guided:
            unconditioned = self.condition_feature(feature, torch.zeros_like(condition))
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(self.config.num_inference_steps)
        b = feature.shape[0]
        decoded: dict[str, torch.Tensor] = {}
        for name, dims in self.parts:
            head, earlier = self.heads[name], list(decoded.values())
            cond = self._condition(conditioned, earlier)
            if guided:  # both branches in one batch: [unconditional; conditional]
                both = torch.cat([self._condition(unconditioned, earlier), cond])
            x = torch.randn(
                b, self.config.horizon, len(dims), device=feature.device, dtype=feature.dtype
            )
            for t in scheduler.timesteps:
                if guided:
                    step = t.expand(2 * b).to(feature.device)
                    eps_u, eps_c = head(torch.cat([x, x]), step, both).chunk(2)
                    eps = (1 - guidance) * eps_u + guidance * eps_c
                else:
                    eps = head(x, t.expand(b).to(feature.device), cond)
                x = scheduler.step(eps, t, x).prev_sample
            decoded[name] = x
        return self.assemble(decoded)
