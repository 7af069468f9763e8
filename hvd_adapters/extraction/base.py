"""What an extraction method is: the inputs phase 2 gives it and the targets it returns."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import torch

from hvd_adapters.data.offline import OfflineData
from hvd_adapters.weights import WeightSettings


class ExtractionSettings(WeightSettings, Protocol):
    """What the extraction methods read of a run's settings (HVDConfig is one; its fields say
    what each means). A protocol: config.py reads this package's registry, so the methods do
    not import config."""

    method: str
    beta: float
    awr_weights: str
    level_credit: str | None
    state_value_share: float | None
    pct_bc_fraction: float
    condition_levels: str
    condition_positive_share: float
    condition_dropout: float
    condition_expert_positive: bool
    condition_guidance: float

    def preset_weighting_settings(self) -> dict: ...


@dataclass
class ExtractionContext:
    """What phase 2 knows when it asks a method for its targets.

    `advantages` [N, L] and `values` [N] are the critics' cached u_i = Q_i - V(s) and V(s) per
    critic chunk (None for a method without critics); `critic_rows` [N] maps policy sample h to
    the critic chunk of the actions it trains (BatchMaker.critic_rows); `factorises_by_part`
    is the backbone's (BackboneAdapter.factorises_by_part)."""

    cfg: ExtractionSettings
    data: OfflineData
    num_levels: int
    factorises_by_part: bool
    critic_rows: torch.Tensor
    advantages: torch.Tensor | None = None
    values: torch.Tensor | None = None


@dataclass
class PolicyTargets:
    """What phase 2 trains on (L = L_RL + beta L_BC, Eq. 8-10):

    `pool` the policy samples it draws from; `level_weights` [N, L] each sample's per-level
    weight (ones for IL); `beta` the BC term's weight; `weighted_draw` whether
    policy_sampling "weighted" may draw the batch in proportion to the weights (the same
    objective in expectation); `condition` [N, C] each sample's advantage indicators (+1 / -1)
    for a conditioned method, dropped (set to 0) together with probability
    `condition_dropout` at every step."""

    pool: torch.Tensor
    level_weights: torch.Tensor
    beta: float
    weighted_draw: bool = False
    condition: torch.Tensor | None = None
    condition_dropout: float = 0.0


class ExtractionMethod(ABC):
    """One way of training the policy from the data (and the critics' values).

    Subclasses set `name` (their module's name), `trains_critics`, `summary` (the method in
    one line, with its equation) and implement `targets`."""

    name: ClassVar[str] = ""
    trains_critics: ClassVar[bool] = False
    summary: ClassVar[str] = ""

    def check(self, cfg: ExtractionSettings) -> None:
        """Refuse settings this method cannot run with (ConfigError), before a run starts."""
        return  # a method with no settings of its own takes any

    def weighting_settings(self, cfg: ExtractionSettings) -> dict:
        """The weighting settings its weights use: the run's preset, overridden by explicit
        settings (HVDConfig.preset_weighting_settings)."""
        return cfg.preset_weighting_settings()

    def condition_dim(self, cfg: ExtractionSettings, num_levels: int) -> int:
        """How many advantage indicators the policy is conditioned on (0: none)."""
        return 0

    def level_weights(self, cfg: ExtractionSettings, advantages: torch.Tensor,
                      values: torch.Tensor | None, factorises_by_part: bool
                      ) -> tuple[torch.Tensor, dict]:
        """Per-level weights [N, L] of every critic chunk, and their statistics; only for a
        method whose weights come from the critics."""
        raise ValueError(f"method {self.name!r} has no critic weights")

    @abstractmethod
    def targets(self, ctx: ExtractionContext) -> PolicyTargets:
        """What phase 2 trains on: every method's own (its file's one required method)."""

    def describe(self, cfg: ExtractionSettings, factorises_by_part: bool) -> dict[str, Any]:
        """What the run summary says of the extraction: the method, and how its weights or
        indicators reach the policy and why."""
        return {"method": self.name, "summary": self.summary}


def unit_weights(num_frames: int, num_levels: int) -> torch.Tensor:
    """Weights 1 for every sample and level (the IL baselines, conditioned BC)."""
    return torch.ones(num_frames, num_levels)


def require_critics(ctx: ExtractionContext, name: str) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The cached advantages and values, refused when phase 1 has not run or ran on another
    dataset."""
    if ctx.advantages is None:
        raise RuntimeError(f"fit_critics must run before fit_policy for method {name!r}")
    if ctx.advantages.shape[0] != ctx.data.num_frames:
        raise ValueError("fit_policy got another dataset than the critics were fitted on")
    return ctx.advantages, ctx.values


def critic_weighted_targets(method: ExtractionMethod, ctx: ExtractionContext,
                            beta: float) -> PolicyTargets:
    """Every sample, weighted by `method`'s level_weights of the critics' credit and drawn in
    proportion to them (policy_sampling "weighted"), with BC weight `beta`."""
    advantages, values = require_critics(ctx, method.name)
    critic_weights, _ = method.level_weights(ctx.cfg, advantages, values, ctx.factorises_by_part)
    # policy sample h trains the window from h + action_offset: the critic chunk there
    return PolicyTargets(torch.arange(ctx.data.num_frames), critic_weights[ctx.critic_rows],
                         beta, weighted_draw=True)
