"""Point-cloud tokeniser for the HVD critic (paper App. C.3: "point clouds ... encoded with
PointNet"), and the PointNet it is made of.

PointNet (Qi et al., 2017) applies one MLP to every point and max-pools over the points, so its
output does not depend on the order of the points. Nothing here knows about a backbone: a cloud
is float [..., N, C] (xyz + rgb: C = 6) in whatever frame and scale the data pipeline uses.
"""

from __future__ import annotations

import torch
from torch import nn


def point_mlp(in_dim: int, hidden_dim: int, hidden_depth: int, out_dim: int) -> nn.Sequential:
    """Linear -> GELU, `hidden_depth` times, then a Linear to `out_dim` (applied per point)."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(hidden_depth):
        layers += [nn.Linear(width, hidden_dim), nn.GELU()]
        width = hidden_dim
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class PointNet(nn.Module):
    """Per-point MLP + max-pool: [..., N, in_dim] -> [..., out_dim]."""

    def __init__(
        self, in_dim: int = 6, hidden_dim: int = 256, hidden_depth: int = 2, out_dim: int = 256
    ):
        super().__init__()
        self.in_dim = in_dim
        self.mlp = point_mlp(in_dim, hidden_dim, hidden_depth, out_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.shape[-1] != self.in_dim:
            raise ValueError(
                f"PointNet expects points [..., N, {self.in_dim}] (xyz + rgb), got "
                f"{tuple(points.shape)}"
            )
        return self.mlp(points).amax(dim=-2)


class PointCloudTokenizer(nn.Module):
    """A point cloud as `num_tokens` critic tokens: [B, N, 6] -> [B, num_tokens, width].

    One PointNet feature (width `hidden`) per cloud, projected to `num_tokens` tokens and
    layer-normalised like the critic's other modality tokens.
    """

    def __init__(self, width: int, num_tokens: int = 1, hidden: int = 128):
        super().__init__()
        if width < 1 or num_tokens < 1 or hidden < 1:
            raise ValueError(
                f"PointCloudTokenizer needs positive sizes, got width={width}, "
                f"num_tokens={num_tokens}, hidden={hidden}"
            )
        self.width = width
        self.num_tokens = num_tokens
        self.pointnet = PointNet(in_dim=6, hidden_dim=hidden, hidden_depth=2, out_dim=hidden)
        self.proj = nn.Linear(hidden, num_tokens * width)
        self.norm = nn.LayerNorm(width)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.dim() != 3:
            raise ValueError(
                f"PointCloudTokenizer expects points [B, N, 6], got {tuple(points.shape)}; "
                "fold any history axis into the batch first"
            )
        feature = self.pointnet(points)  # [B, hidden]
        tokens = self.proj(feature).view(points.shape[0], self.num_tokens, self.width)
        return self.norm(tokens)
