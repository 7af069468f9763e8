"""Point-cloud preprocessing for WB-VIMA: down-sampling to N_pcd points and workspace cropping.

Clouds are float tensors [..., N, C] whose first three channels are xyz (C = 6 with rgb).
Down-sampling keeps the leading batch axes; cropping yields a variable number of points, so it
works on one cloud [N, C] (use `workspace_mask` for batches).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def _gather(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """points [..., N, C], index [..., M] -> [..., M, C]."""
    return torch.gather(points, -2, index.unsqueeze(-1).expand(*index.shape, points.shape[-1]))


def _check(points: torch.Tensor, num_points: int) -> None:
    if points.dim() < 2 or points.shape[-1] < 3:
        raise ValueError(f"expected a cloud [..., N, C>=3] (xyz first), got {tuple(points.shape)}")
    if points.shape[-2] == 0:
        raise ValueError("cannot sample from an empty cloud (was it cropped to nothing?)")
    if num_points < 1:
        raise ValueError(f"num_points must be positive, got {num_points}")


def random_sample(
    points: torch.Tensor, num_points: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """`num_points` points drawn uniformly without replacement, independently per cloud.

    A cloud with fewer points keeps all of them and repeats randomly chosen ones to fill up.
    """
    _check(points, num_points)
    n = points.shape[-2]
    batch = points.shape[:-2]
    keys = torch.rand(*batch, n, generator=generator, device=points.device)
    order = keys.argsort(dim=-1)  # a random permutation per cloud
    if num_points <= n:
        return _gather(points, order[..., :num_points])
    extra = torch.randint(0, n, (*batch, num_points - n), generator=generator, device=points.device)
    return _gather(points, torch.cat([order, extra], dim=-1))


def farthest_point_indices(xyz: torch.Tensor, num_points: int, start: int = 0) -> torch.Tensor:
    """Farthest-point sampling: [..., N, 3] -> long [..., num_points] (num_points <= N).

    Greedy: start at point `start`, then repeatedly take the point farthest (Euclidean) from
    all points taken so far. Deterministic; the chosen points are distinct.
    """
    n = xyz.shape[-2]
    if num_points > n:
        raise ValueError(f"farthest-point sampling of {num_points} points from a cloud of {n}")
    flat = xyz.reshape(-1, n, xyz.shape[-1])  # [M, N, 3]
    chosen = torch.empty(flat.shape[0], num_points, dtype=torch.long, device=xyz.device)
    nearest = torch.full(flat.shape[:2], float("inf"), dtype=xyz.dtype, device=xyz.device)
    current = torch.full((flat.shape[0],), start, dtype=torch.long, device=xyz.device)
    rows = torch.arange(flat.shape[0], device=xyz.device)
    for i in range(num_points):
        chosen[:, i] = current
        dist = (flat - flat[rows, current].unsqueeze(1)).pow(2).sum(-1)  # [M, N]
        nearest = torch.minimum(nearest, dist)
        current = nearest.argmax(dim=-1)
    return chosen.view(*xyz.shape[:-2], num_points)


def farthest_point_sample(points: torch.Tensor, num_points: int) -> torch.Tensor:
    """`num_points` points spread over the cloud by farthest-point sampling on xyz.

    A cloud with fewer points keeps all of them and repeats its first points to fill up.
    """
    _check(points, num_points)
    n = points.shape[-2]
    if num_points > n:
        index = torch.arange(num_points, device=points.device) % n
        return points[..., index, :]
    return _gather(points, farthest_point_indices(points[..., :3], num_points))


def workspace_mask(
    points: torch.Tensor, low: Sequence[float], high: Sequence[float]
) -> torch.Tensor:
    """bool [..., N]: the points whose xyz lie in the box low <= xyz <= high (both inclusive)."""
    lo = torch.as_tensor(low, dtype=points.dtype, device=points.device)
    hi = torch.as_tensor(high, dtype=points.dtype, device=points.device)
    if lo.shape != (3,) or hi.shape != (3,) or bool((lo > hi).any()):
        raise ValueError(
            f"workspace bounds must be two xyz triples with low <= high, got {low}, {high}"
        )
    xyz = points[..., :3]
    return ((xyz >= lo) & (xyz <= hi)).all(dim=-1)


def crop_to_workspace(
    points: torch.Tensor, low: Sequence[float], high: Sequence[float]
) -> torch.Tensor:
    """One cloud [N, C] cut to the robot's workspace box: [M, C], M <= N, order kept."""
    if points.dim() != 2:
        raise ValueError(
            f"crop_to_workspace takes one cloud [N, C], got {tuple(points.shape)}; "
            "use workspace_mask for batches"
        )
    return points[workspace_mask(points, low, high)]


def downsample(points: torch.Tensor, num_points: int, method: str = "random") -> torch.Tensor:
    """[..., N, C] -> [..., num_points, C] by "random" or "fps" (farthest-point) sampling."""
    if method == "random":
        return random_sample(points, num_points)
    if method == "fps":
        return farthest_point_sample(points, num_points)
    raise ValueError(f"unknown down-sampling method {method!r}; use 'random' or 'fps'")
