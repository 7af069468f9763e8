"""WB-VIMA adapter: our own implementation (policies/wbvima/model.py), decoded part by part in
the order of an ActionHierarchy.

Options: {"preset": "tiny" | "cpu" | "full", "hierarchy": <preset name or ActionHierarchy dict>,
<any WBVIMAConfig field>: value}. The hierarchy defaults to "r1_21dof" (base -> torso -> arms)
for 21-dim actions and one flat part otherwise; action dims the hierarchy ignores form one last
part, so every dim is predicted. `per_element_loss` puts each head's epsilon errors at its own
dims, so HVD's per-level weights apply to exactly the part each head predicts.

Built with `features.condition_dim` C > 0, every batch and observation carries "condition"
[B, C] (+1 / -1, 0 = dropped): a bias-free linear embedding of it is added to the observation
feature every head reads, and `guided_sample_actions` applies classifier-free guidance at every
DDIM step of every part (policies/wbvima/model.py, `WBVIMA.sample`). C = 0 builds exactly the
unconditioned network (same parameters, keys and initialisation draws).
"""

from __future__ import annotations

from typing import Any

import torch

from hvd_adapters.adapter import AdapterError, AdapterSpec, BackboneAdapter, DatasetFeatures
from hvd_adapters.hierarchy import ActionHierarchy, HierarchyError, resolve_hierarchy
from hvd_policies.wbvima.config import OPTIMIZER, PRESETS, WBVIMAConfig
from hvd_policies.wbvima.model import WBVIMA

STATE = "observation.state"
POINT_CLOUD = "observation.point_cloud"
UNASSIGNED = "unassigned"  # the part holding dims the hierarchy ignores


def decoding_parts(hierarchy: ActionHierarchy) -> list[tuple[str, list[int]]]:
    """(name, dims) per head in decoding order: the hierarchy's levels, then its ignored dims."""
    parts = [(level.name, list(level.dims)) for level in hierarchy.levels]
    if hierarchy.ignored:
        parts.append((UNASSIGNED, list(hierarchy.ignored)))
    return parts


class WBVIMAAdapter(BackboneAdapter):
    name = "wbvima"
    # one diffusion head per part, each its own conditional factor p(a_i | s, a_<i)
    factorises_by_part = True
    accepts_condition = True
    supports_condition_guidance = True

    def __init__(
        self,
        model: WBVIMA,
        hierarchy: ActionHierarchy,
        spec: AdapterSpec,
        features: DatasetFeatures,
        options: dict[str, Any],
    ):
        super().__init__(spec, features, options)
        self.model = model
        self.hierarchy = hierarchy

    @classmethod
    def contract_features(cls) -> DatasetFeatures:
        """The contract suite's inputs: the 21-dof robot with a 64-point xyz+rgb cloud."""
        return DatasetFeatures(
            action_dim=21,
            state_dim=24,
            point_cloud_shape=(64, 6),
            tasks=["insert the pen into the holder"],
        )

    @classmethod
    def build(cls, features: DatasetFeatures, options: dict[str, Any] | None = None):
        options = dict(options or {})
        preset = options.pop("preset", "cpu")
        if preset not in PRESETS:
            raise AdapterError(f"unknown wbvima preset {preset!r}; known: {sorted(PRESETS)}")
        default_hierarchy = "r1_21dof" if features.action_dim == 21 else "flat"
        try:
            hierarchy = resolve_hierarchy(
                options.pop("hierarchy", default_hierarchy), features.action_dim
            )
        except HierarchyError as err:
            raise AdapterError(f"wbvima: {err}") from err
        unknown = sorted(set(options) - set(WBVIMAConfig.field_names()))
        if unknown:
            raise AdapterError(
                f"unknown wbvima options {unknown}; allowed: preset, hierarchy and the "
                "WBVIMAConfig fields in policies/wbvima/config.py"
            )
        try:
            config = WBVIMAConfig(**{**PRESETS[preset], **options})
        except (TypeError, ValueError) as err:
            raise AdapterError(f"wbvima preset {preset!r} with {options}: {err}") from err
        if features.point_cloud_shape is not None and features.point_cloud_shape[-1] != 6:
            raise AdapterError(
                f"wbvima reads xyz + rgb point clouds [N, 6]; the dataset's are "
                f"{features.point_cloud_shape}"
            )
        condition_dim = features.condition_dim
        if isinstance(condition_dim, bool) or not isinstance(condition_dim, int) \
                or condition_dim < 0:
            raise AdapterError(f"wbvima: condition_dim must be an int >= 0, got {condition_dim!r}")
        use_point_cloud = config.use_point_cloud and features.point_cloud_shape is not None
        model = WBVIMA(
            config, features.state_dim, decoding_parts(hierarchy), use_point_cloud, condition_dim
        )
        normalization = {STATE: "mean_std", "action": "min_max"}
        if use_point_cloud:
            normalization[POINT_CLOUD] = "identity"  # metric xyz, rgb in [0, 1]
        spec = AdapterSpec(
            action_dim=features.action_dim,
            state_dim=features.state_dim,
            horizon=config.horizon,
            n_action_steps=config.n_action_steps,
            n_obs_steps=config.n_obs_steps,
            action_offset=0,  # the chunk starts at the current step h
            use_point_cloud=use_point_cloud,
            normalization=normalization,
        )
        saved = {"preset": preset, "hierarchy": hierarchy.to_dict(), **config.to_dict()}
        return cls(model, hierarchy, spec, features, saved)

    def _encode(self, batch: dict[str, Any]) -> torch.Tensor:
        point_cloud = batch.get(POINT_CLOUD) if self.spec.use_point_cloud else None
        return self.model.encode(batch[STATE], point_cloud)

    def _condition_of(self, batch: dict[str, Any]) -> torch.Tensor | None:
        """batch["condition"] [B, C] of a conditioned adapter; None on an unconditioned one."""
        if not self.features.condition_dim:
            return None
        if "condition" not in batch:
            raise AdapterError(
                f"this wbvima policy is conditioned (condition_dim "
                f"{self.features.condition_dim}); the batch has no 'condition'"
            )
        condition = torch.as_tensor(batch["condition"])
        expected = (batch[STATE].shape[0], self.features.condition_dim)
        if tuple(condition.shape) != expected:
            raise AdapterError(
                f"wbvima: 'condition' must be [B, condition_dim] = {list(expected)}, got "
                f"{list(condition.shape)}"
            )
        return condition

    def _valid_steps(self, batch: dict[str, Any]) -> torch.Tensor | None:
        return ~batch["action_is_pad"] if self.model.config.mask_loss_for_padding else None

    # ---- the contract -------------------------------------------------------------------
    def per_element_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        errors = self.model.part_errors(
            self._encode(batch), batch["action"], self._condition_of(batch)
        )
        return self.model.assemble(errors)

    def loss_mask(self, batch: dict[str, Any]) -> torch.Tensor | None:
        valid = self._valid_steps(batch)
        if valid is None:
            return None
        return valid.unsqueeze(-1).expand(-1, -1, self.spec.action_dim).float()

    def native_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        point_cloud = batch.get(POINT_CLOUD) if self.spec.use_point_cloud else None
        return self.model.compute_loss(
            batch[STATE],
            point_cloud,
            batch["action"],
            self._valid_steps(batch),
            self._condition_of(batch),
        )

    @torch.no_grad()
    def sample_actions(self, obs: dict[str, Any]) -> torch.Tensor:
        actions = self.model.sample(self._encode(obs), self._condition_of(obs))
        return actions[:, : self.spec.n_action_steps]

    @torch.no_grad()
    def guided_sample_actions(self, obs: dict[str, Any], weight: float) -> torch.Tensor:
        """Classifier-free guidance at every DDIM step of every part: eps = (1 - weight) *
        eps(condition 0) + weight * eps(condition); weight 1 is `sample_actions` itself."""
        weight = float(weight)
        if weight == 1.0:
            return self.sample_actions(obs)
        if not self.features.condition_dim:
            raise AdapterError(
                f"this wbvima policy was built without a condition (condition_dim 0), so it "
                f"has nothing to guide (condition_guidance {weight}); set condition_guidance=1"
            )
        actions = self.model.sample(self._encode(obs), self._condition_of(obs), weight)
        return actions[:, : self.spec.n_action_steps]

    def default_optimizer(self) -> dict[str, Any]:
        return dict(OPTIMIZER)
