"""Diffusion Policy adapter, built on LeRobot 0.6's `DiffusionPolicy`.

The element-wise loss is LeRobot's own, read by the diffusion recorder of
policies/lerobot_generic/recorders.py (one forward pass, LeRobot's own noising and timestep
sampling; `native_loss` is exactly its mean).

The adapter's folder is a LeRobot checkpoint (policies/lerobot_generic/checkpoint.py). A
state-only DP is declared with a zero-width environment state (that module's docstring), so
LeRobot's DP reads `observation.state` alone; DPs saved before that (no option `env_state`)
fed the state twice, as `observation.environment_state` too, and still load so
(`env_state: "state"`).

A conditioned DP (`features.condition_dim` C > 0: advantage-conditioned extraction, the batch
convention of hvd_adapters/adapter.py) declares an environment state of width C and is fed
`batch["condition"]` there, the same at every observation step: LeRobot's own global
conditioning (the state, the image features, then the environment state, FiLM in every U-Net
block) reads it, and the folder stays a LeRobot checkpoint. The condition is not normalised
(spec and LeRobot config: identity). `guided_sample_actions` runs LeRobot's reverse process
with classifier-free guidance: at each step the U-Net's output is (1 - w) out(condition 0) +
w out(condition) (Ho & Salimans 2022), the unconditional one read with the condition's columns
of the global conditioning zeroed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy, _make_noise_scheduler
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.utils import get_device_from_parameters, get_dtype_from_parameters
from lerobot.utils.constants import OBS_IMAGES
from safetensors.torch import load_file

from hvd_adapters.adapter import (
    HVD_ADAPTER_NAME,
    AdapterError,
    AdapterSpec,
    BackboneAdapter,
    DatasetFeatures,
    read_adapter_config,
)
from hvd_policies.dp.config import OPTIMIZER, PRESETS, default_crop_shape
from hvd_policies.lerobot_generic.checkpoint import (
    align_normalization,
    default_processors,
    empty_env_state_feature,
    load_lerobot_weights,
    save_lerobot_checkpoint,
)
from hvd_policies.lerobot_generic.recorders import ELEMENT_LOSSES

STATE = "observation.state"
ENV_STATE = "observation.environment_state"
# The sampler of a trained DP (option `inference`, LeRobot's DiffusionConfig names): DDIM
# (Song et al. 2021, Eq. 12 with eta = 0) reuses the DDPM's betas, so its forward process
# (`add_noise`, Ho et al. 2020 Eq. 4), and with it training, is the DDPM's; only the reverse steps
# differ, `num_inference_steps` of them, evenly spaced over the training timesteps.
INFERENCE_SCHEDULERS = ("DDPM", "DDIM")
INFERENCE_FIELDS = ("noise_scheduler_type", "num_inference_steps")
# a state-only DP's environment state: zero-width ("empty"), or the state doubled ("state": DPs
# saved before the zero-width one)
ENV_STATE_MODES = ("empty", "state")


def use_sampler(policy: DiffusionPolicy, inference: dict[str, Any]) -> None:
    """Sample `policy` with the reverse process `inference` names (INFERENCE_FIELDS; a field
    left out keeps the config's): its config says so too, so LeRobot's `from_pretrained` of the
    saved checkpoint samples the same way."""
    unknown = sorted(set(inference) - set(INFERENCE_FIELDS))
    if unknown:
        raise AdapterError(f"dp option inference: unknown fields {unknown}; allowed: "
                           f"{', '.join(INFERENCE_FIELDS)}")
    config = policy.config
    scheduler = inference.get("noise_scheduler_type", config.noise_scheduler_type)
    if scheduler not in INFERENCE_SCHEDULERS:
        raise AdapterError(f"dp option inference.noise_scheduler_type={scheduler!r}: one of "
                           f"{INFERENCE_SCHEDULERS}")
    steps = inference.get("num_inference_steps", config.num_inference_steps)
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool)
                              or not 1 <= steps <= config.num_train_timesteps):
        raise AdapterError(f"dp option inference.num_inference_steps={steps!r}: an integer from 1 "
                           f"to num_train_timesteps ({config.num_train_timesteps}), or null for "
                           "all of them")
    config.noise_scheduler_type, config.num_inference_steps = scheduler, steps
    policy.diffusion.noise_scheduler = _make_noise_scheduler(
        scheduler, num_train_timesteps=config.num_train_timesteps, beta_start=config.beta_start,
        beta_end=config.beta_end, beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample, clip_sample_range=config.clip_sample_range,
        prediction_type=config.prediction_type)
    policy.diffusion.num_inference_steps = steps or config.num_train_timesteps


class DiffusionPolicyAdapter(BackboneAdapter):
    name = "dp"
    accepts_condition = True
    condition_deploy = ("set observation.environment_state to torch.ones({dim}) (every indicator "
                        "positive) in each observation")
    supports_condition_guidance = True  # over features.condition_dim > 0 (module docstring)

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
        env_state = options.pop("env_state", "empty")
        if env_state not in ENV_STATE_MODES:
            raise AdapterError(f"dp option env_state={env_state!r}: one of {ENV_STATE_MODES}")
        inference = dict(options.pop("inference", {}))
        if options:
            raise AdapterError(
                f"unknown dp options {sorted(options)}; allowed: preset, diffusion (DiffusionConfig"
                " fields), image_keys, env_state, inference"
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
        condition_dim = features.condition_dim
        if not isinstance(condition_dim, int) or isinstance(condition_dim, bool) \
                or condition_dim < 0:
            raise AdapterError(f"dp: condition_dim={condition_dim!r}; a non-negative integer")
        if condition_dim and env_state == "state":
            raise AdapterError(
                "dp option env_state='state' (the state doubled as the environment state, DPs "
                f"saved before the zero-width one) cannot take a condition (condition_dim "
                f"{condition_dim}): a conditioned DP feeds the condition as its environment "
                "state; build it with env_state 'empty' (the default)")
        if condition_dim:
            # the condition as the environment state (the module docstring), images or not
            input_features[ENV_STATE] = PolicyFeature(FeatureType.ENV, (condition_dim,))
        elif not image_keys:
            # LeRobot's DP wants an image or an environment state: a zero-width one (the module
            # docstring), or, for a DP saved before, the state doubled
            input_features[ENV_STATE] = (empty_env_state_feature() if env_state == "empty" else
                                         PolicyFeature(FeatureType.ENV, (features.state_dim,)))
        config = DiffusionConfig(
            input_features=input_features,
            output_features={"action": PolicyFeature(FeatureType.ACTION, (features.action_dim,))},
            pretrained_backbone_weights=None,  # no hub downloads; load a checkpoint instead
            device="cpu",
            **{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()},
        )
        policy = DiffusionPolicy(config)
        use_sampler(policy, inference)
        normalization = {STATE: "mean_std", "action": "min_max"}
        if condition_dim:
            normalization[ENV_STATE] = "identity"  # the condition's +1 / -1 / 0 as they are
        align_normalization(config, normalization)
        spec = AdapterSpec(
            action_dim=features.action_dim,
            state_dim=features.state_dim,
            horizon=config.horizon,
            n_action_steps=config.n_action_steps,
            n_obs_steps=config.n_obs_steps,
            action_offset=1 - config.n_obs_steps,  # DP's window starts at the oldest observation
            image_keys=image_keys,
            normalization=normalization,
        )
        saved = {"preset": preset_name, "diffusion": {k: list(v) if isinstance(v, tuple) else v
                                                      for k, v in fields.items()},
                 "image_keys": list(image_keys), "env_state": env_state}
        if inference:
            saved["inference"] = inference
        return cls(policy, spec, features, saved)

    def _lerobot_batch(self, batch: dict[str, Any]) -> dict[str, Any]:
        out = {STATE: batch[STATE]}
        for key in self.spec.image_keys:
            out[key] = batch[key]
        if self.features.condition_dim:
            out[ENV_STATE] = self._condition(batch)
        elif not self.spec.image_keys:
            state = batch[STATE]
            out[ENV_STATE] = state.new_zeros((*state.shape[:-1], 0)) \
                if self.options["env_state"] == "empty" else state
        if "action" in batch:
            out["action"] = batch["action"]
            out["action_is_pad"] = batch["action_is_pad"]
        return out

    def _condition(self, batch: dict[str, Any]) -> torch.Tensor:
        """batch["condition"] [B, C] as the environment state, [B, n_obs_steps, C]: the same
        at every observation step."""
        width = self.features.condition_dim
        condition = batch.get("condition")
        state = batch[STATE]
        if condition is None:
            raise AdapterError(f"this dp was built with condition_dim {width}: every batch and "
                               "observation needs 'condition', float [B, "
                               f"{width}] (+1 positive, -1 not positive, 0 unconditional)")
        condition = torch.as_tensor(condition)
        if tuple(condition.shape) != (state.shape[0], width):
            raise AdapterError(f"dp: 'condition' has shape {tuple(condition.shape)}; this dp "
                               f"wants [B, condition_dim] = [{state.shape[0]}, {width}]")
        condition = condition.to(device=state.device, dtype=state.dtype)
        return condition.unsqueeze(1).expand(-1, state.shape[1], -1)

    def per_element_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        return ELEMENT_LOSSES["diffusion"].compute(self.policy, self._lerobot_batch(batch))

    def loss_mask(self, batch: dict[str, Any]) -> torch.Tensor | None:
        return ELEMENT_LOSSES["diffusion"].mask(self.policy, self._lerobot_batch(batch))

    def native_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        loss, _ = self.policy.forward(self._lerobot_batch(batch))
        return loss

    @torch.no_grad()
    def sample_actions(self, obs: dict[str, Any]) -> torch.Tensor:
        self.policy.reset()  # empty queues: LeRobot then uses the batch's own history
        return self.policy.predict_action_chunk(self._lerobot_batch(obs))

    @torch.no_grad()
    def guided_sample_actions(self, obs: dict[str, Any], weight: float) -> torch.Tensor:
        """`sample_actions` with classifier-free guidance (the module docstring): LeRobot's
        `predict_action_chunk` -> `generate_actions` -> `conditional_sample` with the U-Net's
        output (1 - weight) out(condition 0) + weight out(obs["condition"]) at every reverse step
        of the adapter's sampler (`use_sampler`). The same draws as `sample_actions`: weight 1
        is it, exactly."""
        width = self.features.condition_dim
        weight = float(weight)
        if not width:
            if weight == 1.0:
                return self.sample_actions(obs)
            raise AdapterError(f"this dp was built without a condition (condition_dim 0): no "
                               f"classifier-free guidance (condition_guidance {weight}); set "
                               "condition_guidance=1")
        policy, model = self.policy, self.policy.diffusion
        config = policy.config
        policy.reset()  # as sample_actions: the batch's own history
        batch = self._lerobot_batch(obs)
        if config.image_features:  # predict_action_chunk's offline path
            batch = dict(batch)
            for key in config.image_features:
                if batch[key].ndim == 4:
                    batch[key] = batch[key].unsqueeze(1)
            batch[OBS_IMAGES] = torch.stack([batch[key] for key in config.image_features], dim=-4)
        batch_size, n_obs_steps = batch[STATE].shape[:2]
        if n_obs_steps != config.n_obs_steps:
            raise AdapterError(f"dp: the observation has {n_obs_steps} steps of history; this "
                               f"dp takes n_obs_steps {config.n_obs_steps}")
        # generate_actions: the global conditioning, per observation step [state, images, env
        # state]; the unconditional one zeroes the condition's columns (no second image pass:
        # a training-mode random crop draws nothing more than sample_actions does)
        cond = model._prepare_global_conditioning(batch)  # (B, n_obs_steps * F)
        per_step = cond.view(batch_size, n_obs_steps, -1)
        uncond = torch.cat([per_step[..., :-width], per_step.new_zeros(
            (batch_size, n_obs_steps, width))], dim=-1).flatten(start_dim=1)
        # conditional_sample, the U-Net's output guided
        sample = torch.randn(size=(batch_size, config.horizon, config.action_feature.shape[0]),
                             dtype=get_dtype_from_parameters(model),
                             device=get_device_from_parameters(model))
        scheduler = model.noise_scheduler
        scheduler.set_timesteps(model.num_inference_steps)
        for t in scheduler.timesteps:
            timesteps = torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device)
            output = model.unet(sample, timesteps, global_cond=cond)
            if weight != 1.0:  # (1 - 1) out(0) + 1 out(c) is out(c): no second pass
                output = (1.0 - weight) * model.unet(sample, timesteps, global_cond=uncond) \
                    + weight * output
            sample = scheduler.step(output, t, sample).prev_sample
        start = n_obs_steps - 1  # generate_actions: n_action_steps from the current observation
        return sample[:, start:start + config.n_action_steps]

    def trainable_parameters(self):
        return [p for p in self.policy.get_optim_params() if p.requires_grad]

    def default_optimizer(self) -> dict[str, Any]:
        return dict(OPTIMIZER)

    def reset(self) -> None:
        self.policy.reset()

    # ---- persistence: a LeRobot checkpoint + hvd_adapter.json ---------------------------
    def save_pretrained(self, directory: str | Path) -> None:
        save_lerobot_checkpoint(self, self.policy, Path(directory))

    def lerobot_processors(self, dataset_stats):
        if self.features.condition_dim:
            # the environment state is the condition, fed as it is (identity): nothing derives
            # it from the state (as default_processors would for an env state of the state's
            # width), and no statistics of it
            stats = {k: v for k, v in dataset_stats.items() if k != ENV_STATE}
            return make_pre_post_processors(self.policy.config, dataset_stats=stats)
        return default_processors(self.policy.config, dataset_stats)

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> DiffusionPolicyAdapter:
        directory = Path(directory)
        config = read_adapter_config(directory)
        if config["adapter"] != cls.name:
            raise AdapterError(f"{directory} holds a {config['adapter']!r} checkpoint, not "
                               f"'dp'; load it with --policy {config['adapter']}")
        features = DatasetFeatures.from_dict(config["features"])
        # a DP saved before the crop default (config.IMAGE_CROP_RATIO) was built without a crop
        config["options"].setdefault("diffusion", {}).setdefault("crop_shape", None)
        if (directory / HVD_ADAPTER_NAME).is_file():
            adapter = cls.build(features, config["options"])
            load_lerobot_weights(adapter.policy, directory)
            return adapter
        # saved before the folder was a LeRobot checkpoint: the adapter's own state dict, and a
        # state-only DP fed the state twice
        adapter = cls.build(features, {"env_state": "state", **config["options"]})
        missing, unexpected = adapter.load_state_dict(
            load_file(str(directory / "model.safetensors")), strict=False)
        if missing or unexpected:
            raise AdapterError(f"{directory / 'model.safetensors'} does not fit the dp network "
                               f"its config describes (missing {sorted(missing)[:5]}, unexpected "
                               f"{sorted(unexpected)[:5]})")
        return adapter
