"""A LeRobot-based adapter's folder as a LeRobot checkpoint (dp, the generic `lerobot:` family,
pi0): what `PreTrainedPolicy.from_pretrained`, `make_policy` and `lerobot-eval --policy.path`
load unchanged.

    pretrained_model/config.json          LeRobot's config of the policy (with its `type`)
    pretrained_model/model.safetensors    LeRobot's weights (the policy's own save_pretrained)
    pretrained_model/policy_preprocessor.json, policy_postprocessor.json (+ state files)
                                          LeRobot's processors with HVD's statistics (the core
                                          writes them from `lerobot_processors`)
    pretrained_model/hvd_adapter.json     hvd-adapters' metadata: adapter, spec, features, options

A state-only policy: LeRobot's DiffusionConfig (and ACTConfig) refuse a policy without an image
or an environment state ("You must provide at least one image or the environment state among the
inputs", `validate_features`), and `DiffusionModel.compute_loss` asserts that the batch holds one.
The robot's state is read from `observation.state` all the same (`robot_state_feature`), so a
state-only DP is declared with a zero-width environment state, `observation.environment_state` of
shape (0,): the U-Net's conditioning is the state alone. (The generic adapter's state-only ACT
takes the state itself as its environment state, as every state-only DP did before.) Either way
`EnvironmentStateFromState`, the first step of the saved pre-processor, derives that feature
from the state, so a LeRobot user feeds `observation.state` alone.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import ObservationProcessorStep
from safetensors.torch import load_model

from hvd_adapters.adapter import HVD_ADAPTER_NAME, AdapterError, BackboneAdapter

STATE = "observation.state"
ENV_STATE = "observation.environment_state"
WEIGHTS = "model.safetensors"
MODES = {"mean_std": NormalizationMode.MEAN_STD, "min_max": NormalizationMode.MIN_MAX,
         "identity": NormalizationMode.IDENTITY}


def empty_env_state_feature() -> PolicyFeature:
    """The zero-width environment state of a state-only DP (the module docstring)."""
    return PolicyFeature(FeatureType.ENV, (0,))


def derived_env_state_width(config) -> int | None:
    """The width of an environment state that hvd-adapters derived from the state (0: the
    zero-width one, the state's: the state itself); None when the policy has its own or none."""
    env, state = config.input_features.get(ENV_STATE), config.robot_state_feature
    if env is None or state is None or env.type is not FeatureType.ENV:
        return None
    width = tuple(env.shape)
    return width[0] if width in ((0,), tuple(state.shape)) else None


@dataclass
class EnvironmentStateFromState(ObservationProcessorStep):
    """Sets `observation.environment_state` to the first `width` dims of the state (0: the
    zero-width one of a state-only DP; the state's width: the state itself), so that a
    state-only LeRobot policy is fed `observation.state` alone (the module docstring)."""

    width: int = 0

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if STATE in observation:
            observation[ENV_STATE] = torch.as_tensor(observation[STATE])[..., : self.width]
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"width": self.width}

    def transform_features(self, features):
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        observation[ENV_STATE] = PolicyFeature(FeatureType.ENV, (self.width,))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def align_normalization(config, normalization: dict[str, str]) -> None:
    """The config normalises as HVD trains: images as they come, in [0, 1] (VISUAL: IDENTITY),
    the state (and the environment state it doubles as) and the action in the adapter spec's
    modes; an environment state the spec names itself (a conditioned DP's condition: identity)
    in that mode. Only the processors read the mapping (LeRobot 0.6 policies normalise nothing
    inside)."""
    mapping = dict(config.normalization_mapping)
    mapping["VISUAL"] = NormalizationMode.IDENTITY
    mapping["STATE"] = MODES[normalization.get(STATE, "identity")]
    mapping["ENV"] = MODES[normalization[ENV_STATE]] if ENV_STATE in normalization \
        else mapping["STATE"]
    mapping["ACTION"] = MODES[normalization.get("action", "identity")]
    config.normalization_mapping = mapping


def save_lerobot_checkpoint(adapter: BackboneAdapter, policy: PreTrainedPolicy,
                            directory: Path, options: dict[str, Any] | None = None,
                            weights: bool = True) -> None:
    """`policy.save_pretrained(directory)` (LeRobot's config.json + model.safetensors; only the
    config where `weights` is False) and hvd_adapter.json beside it (`options`: the adapter's,
    as they are to be read back; default its own)."""
    directory.mkdir(parents=True, exist_ok=True)
    align_normalization(policy.config, adapter.spec.normalization)
    if weights:
        policy.save_pretrained(directory)
    else:
        policy.config._save_pretrained(directory)
    write_hvd_metadata(adapter, directory, adapter.options if options is None else options)


def write_hvd_metadata(adapter: BackboneAdapter, directory: Path, options: dict[str, Any]) -> None:
    (directory / HVD_ADAPTER_NAME).write_text(json.dumps({
        "adapter": adapter.name,
        "format_version": 1,
        "spec": adapter.spec.to_dict(),
        "features": adapter.features.to_dict(),
        "options": options,
    }, indent=2))


def load_lerobot_weights(policy: torch.nn.Module, directory: Path) -> None:
    """model.safetensors into `policy`, every key of it (LeRobot's own loader only logs a
    mismatch); safetensors' `load_model` restores the tensors `save_model` wrote once."""
    path = directory / WEIGHTS
    if not path.is_file():
        raise AdapterError(f"{directory} is not a LeRobot checkpoint: {WEIGHTS} is missing")
    try:
        missing, unexpected = load_model(policy, str(path), strict=False)
    except RuntimeError as err:  # shape mismatches
        raise AdapterError(f"{path} does not fit the network its config describes: {err}") from err
    if missing or unexpected:
        raise AdapterError(
            f"{path} does not fit the network its config describes (missing "
            f"{sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}); was it written by "
            "another version?")


def lerobot_stats(config, stats: dict[str, dict[str, torch.Tensor]]
                  ) -> dict[str, dict[str, torch.Tensor]]:
    """HVD's statistics for `config`'s processors: an environment state that is the state
    itself is normalised like the state."""
    width = derived_env_state_width(config)
    if width and STATE in stats:
        stats = {**stats, ENV_STATE: dict(stats[STATE])}
    return stats


def default_processors(config, stats: dict[str, dict[str, torch.Tensor]]):
    """LeRobot's own processors of the policy type (`make_pre_post_processors`), with HVD's
    statistics; a state-only policy's pre-processor derives its environment state first."""
    pre, post = make_pre_post_processors(config, dataset_stats=lerobot_stats(config, stats))
    width = derived_env_state_width(config)
    if width is not None:
        pre.steps.insert(0, EnvironmentStateFromState(width))
    return pre, post
