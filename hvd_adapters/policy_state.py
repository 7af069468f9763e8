"""What a run trains and a checkpoint holds: PolicyState, the backbone adapter with HVD's
critics and what training learnt of the data. training.train builds and returns it,
engine.Trainer trains it, checkpoint.py writes and reads it; HVDPolicy (wrap.py) acts with one.
A module below all four, so that none of them imports another to name it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from hvd_adapters.adapter import AdapterError, BackboneAdapter, build_adapter, get_adapter_class
from hvd_adapters.config import HVDConfig
from hvd_adapters.critics.networks import HierarchicalQNetwork, ValueNetwork
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import DatasetError, OfflineData, no_expert_frames_message
from hvd_adapters.extraction import get_method
from hvd_adapters.hierarchy import ActionHierarchy, resolve_hierarchy


@dataclass(eq=False)
class PolicyState:
    """A backbone adapter with HVD's critics and what training learnt of the data."""

    config: HVDConfig
    adapter_name: str
    adapter: BackboneAdapter | None = None  # None: built from the data (prepare)
    hierarchy: ActionHierarchy | None = None
    normalizer: Normalizer | None = None
    q: HierarchicalQNetwork | None = None
    q_target: HierarchicalQNetwork | None = None
    v: ValueNetwork | None = None
    advantages: torch.Tensor | None = None  # [N, L]: u_i per critic chunk, cached for phase 2
    values: torch.Tensor | None = None  # [N]: V(s) beside them
    weight_stats: dict = field(default_factory=dict)
    critic_stats: dict = field(default_factory=dict)  # phase 1's diagnostics
    data_report: dict | None = None  # what loading skipped (short episodes ...), fingerprint
    generator: torch.Generator | None = None  # the run's draws (batches); from config.seed
    run_dirs: set[Path] = field(default_factory=set)  # run folders it trains into

    def __post_init__(self) -> None:
        if self.generator is None:
            self.generator = torch.Generator().manual_seed(self.config.seed)

    @classmethod
    def new(cls, adapter: BackboneAdapter | str, config: HVDConfig) -> PolicyState:
        """An untrained state of `adapter` (an instance, or a registered name: built from the
        data by prepare) under `config`, both checked now, before any data is read."""
        if isinstance(adapter, str):
            get_adapter_class(adapter)  # fail now on an unknown name, not after loading data
            return cls(config.validate(), adapter)
        return cls(config.validate(), adapter.name, adapter)

    def prepare(self, data: OfflineData) -> None:
        """Build what the dataset decides before training: the adapter (when given by name),
        the hierarchy, the normaliser; refuse a dataset whose dims the policy does not fit.
        Idempotent; nothing is written."""
        features = data.features()
        cfg = self.config
        if self.hierarchy is None:
            hierarchy = resolve_hierarchy(cfg.hierarchy, features.action_dim)
            if cfg.level_order:
                hierarchy = hierarchy.reordered(cfg.level_order)
            self.hierarchy = hierarchy
        # a conditioned method's advantage indicators are an input the adapter is built with
        features.condition_dim = get_method(cfg.method).condition_dim(
            cfg, self.hierarchy.num_levels)
        if features.condition_dim and not get_adapter_class(self.adapter_name).accepts_condition:
            raise AdapterError(
                f"method {cfg.method!r} conditions the policy on advantage indicators, but the "
                f"{self.adapter_name!r} adapter takes none (BackboneAdapter.accepts_condition); "
                "use method hvd, or give the adapter a condition input (docs/PLUGINS.md)")
        if self.adapter is None:
            torch.manual_seed(cfg.seed)
            self.adapter = build_adapter(self.adapter_name, features, cfg.adapter_options())
        if self.adapter.features.condition_dim != features.condition_dim:
            raise AdapterError(
                f"method {cfg.method!r} conditions the policy on {features.condition_dim} "
                f"advantage indicator(s), but the given {self.adapter_name!r} adapter was built "
                f"with condition_dim {self.adapter.features.condition_dim}; pass the policy by "
                "name (wrap_policy('dp', ...)) so it is built for the method, or build it with "
                f"DatasetFeatures(..., condition_dim={features.condition_dim})")
        spec = self.adapter.spec
        if spec.action_dim != features.action_dim or spec.state_dim != features.state_dim:
            raise AdapterError(
                f"the {self.adapter_name!r} policy expects action dim {spec.action_dim} and state "
                f"dim {spec.state_dim}, but the dataset {data.root or ''} has "
                f"{features.action_dim} (feature 'action') and {features.state_dim} (feature "
                "'observation.state'); use a policy built for this robot, or a checkpoint "
                "trained on this dataset"
            )
        if self.normalizer is None:
            rows = data.is_expert if cfg.stats_from == "expert" else torch.ones_like(data.is_expert)
            if not rows.any():
                raise DatasetError(no_expert_frames_message(data, cfg.critic_chunk_size))
            self.normalizer = Normalizer.fit(
                {"observation.state": data.state[rows], "action": data.action[rows]},
                spec.normalization,
                fallback={"observation.state": data.state, "action": data.action})
        self.adapter.to(cfg.policy.device)
