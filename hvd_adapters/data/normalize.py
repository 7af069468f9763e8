"""Normalisation statistics: computed once, stored with the checkpoint (JSON).

By default from the expert subset (the authors' workflow computes them on the optimal dataset
and reuses them for the mixed one, DESIGN.md "Data"); from all data by a switch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

MODES = ("mean_std", "min_max", "identity")
EPS = 1e-6


@dataclass
class Normalizer:
    modes: dict[str, str]
    stats: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    @classmethod
    def fit(cls, values: dict[str, torch.Tensor], modes: dict[str, str]) -> Normalizer:
        stats = {}
        for key, mode in modes.items():
            if mode not in MODES:
                raise ValueError(f"normalisation mode {mode!r} for {key!r}; allowed: {MODES}")
            if key not in values:
                continue
            x = values[key].double().reshape(-1, values[key].shape[-1])
            if x.shape[0] == 0:
                raise ValueError(f"no frames to compute {key!r} statistics from")
            stats[key] = {
                "mean": x.mean(0).tolist(), "std": x.std(0, unbiased=False).tolist(),
                "min": x.min(0).values.tolist(), "max": x.max(0).values.tolist(),
            }
        return cls(modes=dict(modes), stats=stats)

    def _stat(self, key: str, name: str, like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(self.stats[key][name], dtype=like.dtype, device=like.device)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes.get(key, "identity")
        if mode == "identity" or key not in self.stats:
            return x
        if mode == "mean_std":
            return (x - self._stat(key, "mean", x)) / (self._stat(key, "std", x) + EPS)
        lo, hi = self._stat(key, "min", x), self._stat(key, "max", x)
        return (x - lo) / (hi - lo).clamp(min=EPS) * 2.0 - 1.0

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes.get(key, "identity")
        if mode == "identity" or key not in self.stats:
            return x
        if mode == "mean_std":
            return x * (self._stat(key, "std", x) + EPS) + self._stat(key, "mean", x)
        lo, hi = self._stat(key, "min", x), self._stat(key, "max", x)
        return (x + 1.0) / 2.0 * (hi - lo).clamp(min=EPS) + lo

    def to_dict(self) -> dict:
        return {"modes": self.modes, "stats": self.stats}

    @classmethod
    def from_dict(cls, data: dict) -> Normalizer:
        return cls(modes=dict(data["modes"]), stats=dict(data["stats"]))
