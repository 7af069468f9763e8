"""Diffusion Policy adapter, built on LeRobot 0.6's `DiffusionPolicy`.

LeRobot's `DiffusionModel.compute_loss` forms `F.mse_loss(pred, target, reduction="none")` and
reduces it before returning. Rather than copy that function, `per_element_loss` runs it as it is
and records the two tensors the element-wise loss is made of: the U-Net's prediction (a forward
hook) and the noise it was asked to predict (the scheduler's `add_noise` input). One forward pass,
LeRobot's own noising and timestep sampling, and `native_loss` is exactly its mean.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from hvd_adapters.adapter import AdapterError, AdapterSpec, BackboneAdapter, DatasetFeatures
from policies.dp.config import OPTIMIZER, PRESETS, default_crop_shape

STATE = "observation.state"
ENV_STATE = "observation.environment_state"


class DiffusionPolicyAdapter(BackboneAdapter):
    name = "dp"

    def __init__(self, policy: DiffusionPolicy, spec: AdapterSpec, features: DatasetFeatures,
                 options: dict[str, Any]):
        super().__init__(spec, features, options)
        self.policy = policy

    @classmethod
    def build(cls, features: DatasetFeatures, options: dict[str, Any] | None = None):
        options = dict(options or {})
        preset_name = options.pop("preset", "cpu")
        if preset_name not in PRESETS:
            raise AdapterError(f"unknown dp preset {preset_name!r}; known: {sorted(PRESETS)}")
        fields = {**PRESETS[preset_name], **options.pop("diffusion", {})}
        image_keys = tuple(options.pop("image_keys", sorted(features.image_shapes)))
        if options:
            raise AdapterError(
                f"unknown dp options {sorted(options)}; allowed: preset, diffusion (DiffusionConfig"
                " fields), image_keys"
            )
        input_features = {STATE: PolicyFeature(FeatureType.STATE, (features.state_dim,))}
        for key in image_keys:
            if key not in features.image_shapes:
                raise AdapterError(
                    f"dp: image {key!r} is not in the dataset"
                    f" (it has {sorted(features.image_shapes)})"
                )
            input_features[key] = PolicyFeature(
                FeatureType.VISUAL, tuple(features.image_shapes[key])
            )
        if image_keys and not {"crop_shape", "resize_shape"} & set(fields):
            fields["crop_shape"] = default_crop_shape(features.image_shapes[image_keys[0]])
        if not image_keys:
            # LeRobot's DP refuses a state-only policy; the state doubles as environment state.
            input_features[ENV_STATE] = PolicyFeature(FeatureType.ENV, (features.state_dim,))
        config = DiffusionConfig(
            input_features=input_features,
            output_features={"action": PolicyFeature(FeatureType.ACTION, (features.action_dim,))},
            pretrained_backbone_weights=None,  # no hub downloads; load a checkpoint instead
            device="cpu",
            **{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()},
        )
        policy = DiffusionPolicy(config)
        spec = AdapterSpec(
            action_dim=features.action_dim,
            state_dim=features.state_dim,
            horizon=config.horizon,
            n_action_steps=config.n_action_steps,
            n_obs_steps=config.n_obs_steps,
            action_offset=1 - config.n_obs_steps,  # DP's window starts at the oldest observation
            image_keys=image_keys,
            normalization={STATE: "mean_std", "action": "min_max"},
        )
        saved = {"preset": preset_name, "diffusion": {k: list(v) if isinstance(v, tuple) else v
                                                      for k, v in fields.items()},
                 "image_keys": list(image_keys)}
        return cls(policy, spec, features, saved)

    def _lerobot_batch(self, batch: dict[str, Any]) -> dict[str, Any]:
        out = {STATE: batch[STATE]}
        for key in self.spec.image_keys:
            out[key] = batch[key]
        if not self.spec.image_keys:
            out[ENV_STATE] = batch[STATE]
        if "action" in batch:
            out["action"] = batch["action"]
            out["action_is_pad"] = batch["action_is_pad"]
        return out

    @contextlib.contextmanager
    def _record_loss_terms(self):
        model = self.policy.diffusion
        record: dict[str, torch.Tensor] = {}
        add_noise = model.noise_scheduler.add_noise

        def recording_add_noise(original, noise, timesteps):
            record["noise"] = noise
            record["clean"] = original
            return add_noise(original, noise, timesteps)

        handle = model.unet.register_forward_hook(
            lambda _m, _inp, out: record.__setitem__("pred", out)
        )
        model.noise_scheduler.add_noise = recording_add_noise
        try:
            yield record
        finally:
            handle.remove()
            del model.noise_scheduler.add_noise  # back to the class's method

    def per_element_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        with self._record_loss_terms() as record:
            self.policy.forward(self._lerobot_batch(batch))
        epsilon = self.policy.config.prediction_type == "epsilon"
        target = record["noise"] if epsilon else record["clean"]
        return (record["pred"] - target).pow(2)

    def loss_mask(self, batch: dict[str, Any]) -> torch.Tensor | None:
        if not self.policy.config.do_mask_loss_for_padding:
            return None
        return (~batch["action_is_pad"]).unsqueeze(-1).expand(-1, -1, self.spec.action_dim).float()

    def native_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        loss, _ = self.policy.forward(self._lerobot_batch(batch))
        return loss

    @torch.no_grad()
    def sample_actions(self, obs: dict[str, Any]) -> torch.Tensor:
        self.policy.reset()  # empty queues: LeRobot then uses the batch's own history
        return self.policy.predict_action_chunk(self._lerobot_batch(obs))

    def trainable_parameters(self):
        return [p for p in self.policy.get_optim_params() if p.requires_grad]

    def default_optimizer(self) -> dict[str, Any]:
        return dict(OPTIMIZER)

    def reset(self) -> None:
        self.policy.reset()
