"""Settings of the generic LeRobot adapter: option names, per-policy presets, contract inputs.

A preset is a dict of fields of the policy's own LeRobot config class (`ACTConfig`,
`SmolVLAConfig`, ...), applied before the option "config" (the user's own overrides). The
"default" preset is LeRobot's defaults with hub downloads switched off; "tiny" builds a
network small enough for the CPU contract suite. A policy type without a preset entry still
builds: with LeRobot's defaults and the user's overrides.
"""

from __future__ import annotations

from typing import Any

from hvd_adapters.adapter import DatasetFeatures

# option -> what it means (the JSON saved with a checkpoint holds these and nothing else)
OPTION_KEYS = {
    "type": "LeRobot policy type (lerobot.policies.factory names: act, smolvla, ...)",
    "path": "a local LeRobot checkpoint folder (config.json + model.safetensors) to start from",
    "preset": "default | tiny (see PRESETS)",
    "config": "overrides of the LeRobot config's fields",
    "image_keys": "cameras to feed (default: all of the dataset's)",
    "loss_mode": "auto | element | sample (auto: element where hvd-adapters knows how)",
}
LOSS_MODES = ("auto", "element", "sample")

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "act": {
        # no torchvision download of the ImageNet ResNet: load a checkpoint (option path) instead
        "default": {"pretrained_backbone_weights": None},
        "tiny": {"pretrained_backbone_weights": None, "chunk_size": 8, "n_action_steps": 8,
                 "dim_model": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
                 "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 8,
                 "use_vae": True},
    },
    "diffusion": {
        # no torchvision download of the ImageNet ResNet; no crop (HVD feeds whole frames)
        "default": {"pretrained_backbone_weights": None, "crop_shape": None},
        # the smallest U-Net LeRobot's DiffusionConfig accepts (as policies/dp's tiny preset)
        "tiny": {"pretrained_backbone_weights": None, "crop_shape": None, "n_obs_steps": 2,
                 "horizon": 8, "n_action_steps": 4, "down_dims": (16, 32),
                 "diffusion_step_embed_dim": 16, "n_groups": 4, "num_train_timesteps": 10,
                 "spatial_softmax_num_keypoints": 4, "use_group_norm": True},
    },
    "pi0": {
        # a ~0.13 M-parameter pi0 (policies/pi0/model.py's sized config, PRESET_TYPES)
        "tiny": {"chunk_size": 8, "n_action_steps": 4, "num_inference_steps": 3,
                 "image_resolution": (16, 16), "tokenizer_max_length": 16},
    },
    "smolvla": {
        "default": {"load_vlm_weights": False},
        # vlm_model_name is filled in with policies/lerobot_generic/tiny_vlm.py's folder
        "tiny": {"load_vlm_weights": False, "num_vlm_layers": 2, "chunk_size": 8,
                 "n_action_steps": 8, "resize_imgs_with_padding": (32, 32),
                 "tokenizer_max_length": 16, "pad_language_to": "max_length", "num_steps": 2,
                 "max_state_dim": 32, "max_action_dim": 32},
    },
}

# (type, preset) -> the LeRobot type that preset builds: LeRobot's PI0Config fixes the released
# sizes, so the tiny pi0 is policies/pi0/model.py's `SizedPI0Policy` (a PI0Policy whose sizes
# are config fields; every method LeRobot's)
PRESET_TYPES: dict[tuple[str, str], str] = {("pi0", "tiny"): "hvd_pi0_sized"}

# types whose state-only policy gets a zero-width environment state (checkpoint.py's docstring):
# the U-Net is conditioned on the state alone. ACT turns an environment state into an encoder
# token of its own, so a state-only ACT keeps the state itself as that token, as it always had.
ZERO_WIDTH_ENV_STATE = ("diffusion",)

# the `lerobot:<type>` names the contract suite runs (ACT and SmolVLA are registered adapters)
CONTRACT_TYPES = ("diffusion", "pi0")

# what the contract suite builds each proven policy for (None: the suite's state-only robot)
CONTRACT_FEATURES: dict[str, DatasetFeatures] = {
    "pi0": DatasetFeatures(action_dim=21, state_dim=24,
                           image_shapes={"observation.images.head": (3, 16, 16)},
                           tasks=["insert the pen into the holder"]),
    "smolvla": DatasetFeatures(action_dim=21, state_dim=24,
                               image_shapes={"observation.images.head": (3, 16, 16)},
                               tasks=["insert the pen into the holder"]),
}
