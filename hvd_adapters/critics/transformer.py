"""A Gemma-style decoder block you can read whole (paper Table 10: width 256, depth 4, MLP 1024,
4 heads, 1 KV head): RMSNorm, grouped-query attention with an explicit boolean mask, GeGLU MLP.

Our own rather than transformers' GemmaModel because the critic's one custom piece is its mask
(level i sees the observation and levels <= i only, Eq. 3-5), which is the product, and a
20-line block keeps that mask visible instead of routed through a library's mask machinery.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))  # Gemma scales by (1 + w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x32 = x.float()
        normed = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)
        return (normed * (1.0 + self.weight.float())).to(x.dtype)


class Attention(nn.Module):
    def __init__(self, width: int, num_heads: int, num_kv_heads: int, dropout: float):
        super().__init__()
        if width % num_heads or num_heads % num_kv_heads:
            raise ValueError(
                f"width {width}, heads {num_heads}, kv heads {num_kv_heads} do not divide"
            )
        self.num_heads, self.num_kv_heads = num_heads, num_kv_heads
        self.head_dim = width // num_heads
        self.q = nn.Linear(width, width, bias=False)
        self.kv = nn.Linear(width, 2 * num_kv_heads * self.head_dim, bias=False)
        self.o = nn.Linear(width, width, bias=False)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape  # x [B, N, width]; allowed [N, N] bool, True = may attend
        q = self.q(x).view(b, n, self.num_heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(x).view(b, n, 2, self.num_kv_heads, self.head_dim).unbind(2)
        rep = self.num_heads // self.num_kv_heads
        k = k.transpose(1, 2).repeat_interleave(rep, dim=1)
        v = v.transpose(1, 2).repeat_interleave(rep, dim=1)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=allowed, dropout_p=self.dropout if self.training else 0.0
        )
        return self.o(out.transpose(1, 2).reshape(b, n, -1))


class GeGLU(nn.Module):
    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.gate_up = nn.Linear(width, 2 * hidden, bias=False)
        self.down = nn.Linear(hidden, width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, up = self.gate_up(x).chunk(2, dim=-1)
        return self.down(F.gelu(gate, approximate="tanh") * up)


class DecoderBlock(nn.Module):
    def __init__(self, width: int, mlp_dim: int, num_heads: int, num_kv_heads: int, dropout: float):
        super().__init__()
        self.attn_norm = RMSNorm(width)
        self.attn = Attention(width, num_heads, num_kv_heads, dropout)
        self.mlp_norm = RMSNorm(width)
        self.mlp = GeGLU(width, mlp_dim)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.attn_norm(x), allowed)
        return x + self.mlp(self.mlp_norm(x))


class Decoder(nn.Module):
    def __init__(self, width: int, depth: int, mlp_dim: int, num_heads: int, num_kv_heads: int,
                 dropout: float = 0.0):
        super().__init__()
        self.blocks = nn.ModuleList(
            DecoderBlock(width, mlp_dim, num_heads, num_kv_heads, dropout) for _ in range(depth)
        )
        self.norm = RMSNorm(width)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, allowed)
        return self.norm(x)
