"""Diffusion Policy presets: the paper's Table 8 (full) and a small CPU preset (tests, benchmarks).

Each preset is a dict of LeRobot `DiffusionConfig` fields; recipe options override any of them.
"""

from __future__ import annotations

PRESETS: dict[str, dict] = {
    # Paper Table 8: chunk 20, history 2, DDPM with 20 diffusion steps, U-Net [256, 1024, 4096],
    # ResNet-18 image encoder, AdamW lr 1e-4, betas (0.9, 0.95), weight decay 1e-4, cosine.
    "full": {
        "n_obs_steps": 2,
        "horizon": 20,
        "n_action_steps": 8,
        "down_dims": (256, 1024, 4096),
        "num_train_timesteps": 20,
        "noise_scheduler_type": "DDPM",
        "vision_backbone": "resnet18",
    },
    # A 1-2 M-parameter U-Net that trains in seconds on two CPU cores.
    "cpu": {
        "n_obs_steps": 2,
        "horizon": 16,
        "n_action_steps": 8,
        "down_dims": (64, 128, 256),
        "diffusion_step_embed_dim": 64,
        "num_train_timesteps": 20,
        "noise_scheduler_type": "DDPM",
        "spatial_softmax_num_keypoints": 16,
        "use_group_norm": True,  # random-init ResNet: GroupNorm, as LeRobot advises
    },
    # The cpu preset at a quarter of its U-Net's convolution FLOPs (half the channels), sampled
    # by DDIM in 10 of its 20 steps (adapter.py INFERENCE_SCHEDULERS: it trains as the DDPM);
    # one thread trains it at 1.8-2.0x cpu's steps per second, but it learns too little: at
    # 8,000 steps its loss stays at 0.25 (cpu: 0.05 by step 1,000), and IL on plentiful Cup
    # Upright succeeds 0.00 (benchmarks/tables.py preset evidence_small_8k).
    "cpu_small": {
        "n_obs_steps": 2,
        "horizon": 16,
        "n_action_steps": 8,
        "down_dims": (32, 64, 128),
        "diffusion_step_embed_dim": 64,
        "num_train_timesteps": 20,
        "noise_scheduler_type": "DDIM",
        "num_inference_steps": 10,
        "spatial_softmax_num_keypoints": 16,
        "use_group_norm": True,
    },
    # The contract suite's size: the smallest network LeRobot accepts.
    "tiny": {
        "n_obs_steps": 2,
        "horizon": 8,
        "n_action_steps": 4,
        "down_dims": (16, 32),
        "diffusion_step_embed_dim": 16,
        "n_groups": 4,
        "num_train_timesteps": 10,
        "noise_scheduler_type": "DDPM",
        "spatial_softmax_num_keypoints": 4,
        "use_group_norm": True,
    },
}

# LeRobot's image augmentation for DP: a random crop in training, the centre crop in evaluation
# (DiffusionRgbEncoder; `crop_is_random` keeps LeRobot's default, True). LeRobot 0.6 derives
# `crop_shape` from `resize_shape` x `crop_ratio`; its crop-only configs and the DP paper crop
# 96x96 images to 84x84. An image DP whose options set neither crop_shape nor resize_shape crops
# each side to this share; `diffusion: {crop_shape: null}` turns the crop off.
IMAGE_CROP_RATIO = 84 / 96


def default_crop_shape(image_shape: tuple[int, int, int]) -> tuple[int, int]:
    """(H', W') crop of a (3, H, W) camera image: IMAGE_CROP_RATIO of each side."""
    return int(image_shape[1] * IMAGE_CROP_RATIO), int(image_shape[2] * IMAGE_CROP_RATIO)


# Paper Table 8's optimiser; warm-up as LeRobot's diffusion default.
OPTIMIZER = {"lr": 1e-4, "betas": (0.9, 0.95), "eps": 1e-8, "weight_decay": 1e-4,
             "warmup_steps": 500, "min_lr": 0.0}
