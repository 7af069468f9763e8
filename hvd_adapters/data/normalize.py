"""Normalisation statistics: computed once, stored with the checkpoint (JSON).

By default from the expert subset (the authors' workflow computes them on the optimal dataset
and reuses them for the mixed one, docs/ARCHITECTURE.md "Data"); from all data by a switch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

MODES = ("mean_std", "min_max", "identity")
EPS = 1e-6
MIN_SPREAD = 1e-4  # a dim whose range or std is below this "does not move"


def _stats(x: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"mean": x.mean(0), "std": x.std(0, unbiased=False), "min": x.min(0).values,
            "max": x.max(0).values}


@dataclass
class Normalizer:
    modes: dict[str, str]
    stats: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    @classmethod
    def fit(cls, values: dict[str, torch.Tensor], modes: dict[str, str],
            fallback: dict[str, torch.Tensor] | None = None) -> Normalizer:
        """Statistics of `values` (e.g. the expert frames). A dim that does not move there
        (range or std below MIN_SPREAD: an arm the expert never uses) takes its statistics from
        `fallback` (e.g. all frames) instead: scaled by the expert's zero range, the other
        sources' small motions of that dim would become values of 1e4 and more."""
        stats = {}
        for key, mode in modes.items():
            if mode not in MODES:
                raise ValueError(f"normalisation mode {mode!r} for {key!r}; allowed: {MODES}")
            if key not in values:
                continue
            x = values[key].double().reshape(-1, values[key].shape[-1])
            if x.shape[0] == 0:
                raise ValueError(f"no frames to compute {key!r} statistics from")
            stat = _stats(x)
            if fallback is not None and key in fallback:
                wide = _stats(fallback[key].double().reshape(-1, x.shape[-1]))
                still = (stat["max"] - stat["min"] < MIN_SPREAD) | (stat["std"] < MIN_SPREAD)
                stat = {name: torch.where(still, wide[name], stat[name]) for name in stat}
            stats[key] = {name: value.tolist() for name, value in stat.items()}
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
