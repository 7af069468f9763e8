"""WB-VIMA configuration: one dataclass, every field commented, and three presets.

"full" is the paper's Table 6 (PointNet, proprioception MLP and transformer sizes) with the
diffusion heads and noise schedule of the official brs-algo WB-VIMA config; "cpu" trains in
fractions of a second per step on two CPU cores; "tiny" is the contract suite's size.
Recipe options override any field by name (`{"preset": "cpu", "n_layer": 4}`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass
class WBVIMAConfig:
    # ---- windows -----------------------------------------------------------------------
    n_obs_steps: int = 2  # observation history the transformer reads (WB-VIMA: 2)
    horizon: int = 8  # action chunk each head denoises, steps h .. h + horizon - 1
    n_action_steps: int = 8  # actions `sample_actions` returns (<= horizon)

    # ---- point cloud (Table 6, "PointNet") -----------------------------------------------
    use_point_cloud: bool = True  # read observation.point_cloud when the dataset has one
    num_points: int = 4096  # N_pcd: clouds with more points are down-sampled to this many
    downsample: str = "random"  # how: "random" (fresh subset every call) or "fps"
    pointnet_hidden_dim: int = 256  # width of the per-point MLP
    pointnet_hidden_depth: int = 2  # hidden layers of the per-point MLP
    pointnet_output_dim: int = 256  # per-point feature size before the max-pool

    # ---- proprioception (Table 6, "Prop. MLP") -------------------------------------------
    prop_hidden_dim: int = 256  # width of the state MLP
    prop_hidden_depth: int = 3  # hidden layers of the state MLP
    prop_output_dim: int = 256  # state feature size (then projected to n_embd)

    # ---- transformer (Table 6, "Transformer") --------------------------------------------
    n_embd: int = 512  # token width
    n_layer: int = 8  # transformer blocks
    n_head: int = 8  # attention heads (n_embd must divide by it)
    mlp_ratio: int = 4  # GEGLU hidden width = mlp_ratio * n_embd
    dropout: float = 0.1  # embedding, attention and residual dropout

    # ---- per-part diffusion heads (brs-algo arch/wbvima.yaml) ------------------------------
    diffusion_step_embed_dim: int = 128  # sinusoidal + MLP embedding of the diffusion step
    head_channels: tuple[int, ...] = (64, 128)  # channels of the FiLM residual conv blocks
    head_kernel_size: int = 5  # temporal kernel of those blocks
    head_n_groups: int = 8  # GroupNorm groups (every head channel count must divide by it)

    # ---- noise schedule (DDPM for training, DDIM for sampling) ------------------------------
    num_train_timesteps: int = 100  # diffusion steps of the training (DDPM) schedule
    beta_schedule: str = "squaredcos_cap_v2"  # diffusers beta schedule
    beta_start: float = 1e-4  # first beta (linear schedules only)
    beta_end: float = 0.02  # last beta (linear schedules only)
    clip_sample: bool = True  # clip denoised actions to [-1, 1] (min-max normalised actions)
    num_inference_steps: int = 16  # DDIM steps per part at inference

    # ---- loss --------------------------------------------------------------------------------
    mask_loss_for_padding: bool = False  # drop steps past the episode end from the loss

    def __post_init__(self) -> None:
        self.head_channels = tuple(self.head_channels)
        problems = []
        if not 1 <= self.n_action_steps <= self.horizon:
            problems.append(
                f"n_action_steps={self.n_action_steps} must be in 1..horizon={self.horizon}"
            )
        if self.n_embd % self.n_head:
            problems.append(f"n_embd={self.n_embd} does not divide by n_head={self.n_head}")
        if self.diffusion_step_embed_dim % 2:
            problems.append(
                f"diffusion_step_embed_dim={self.diffusion_step_embed_dim} must be even (sin + cos)"
            )
        if self.downsample not in ("random", "fps"):
            problems.append(f"downsample={self.downsample!r}; use 'random' or 'fps'")
        bad = [c for c in self.head_channels if c % self.head_n_groups]
        if not self.head_channels or bad:
            problems.append(
                f"head_channels={list(self.head_channels)} must be non-empty and divide by "
                f"head_n_groups={self.head_n_groups}"
            )
        if self.num_inference_steps > self.num_train_timesteps:
            problems.append(
                f"num_inference_steps={self.num_inference_steps} exceeds "
                f"num_train_timesteps={self.num_train_timesteps}"
            )
        if problems:
            raise ValueError("invalid WB-VIMA config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["head_channels"] = list(self.head_channels)
        return data

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]


PRESETS: dict[str, dict[str, Any]] = {
    # Paper Table 6 for the encoders and the transformer; heads and schedule as brs-algo.
    "full": {},
    # ~0.9 M parameters: 512 points, a 2-layer 128-wide transformer; ~0.13 s a batch-32 step.
    "cpu": {
        "num_points": 512,
        "pointnet_hidden_dim": 64,
        "pointnet_output_dim": 128,
        "prop_hidden_dim": 128,
        "prop_hidden_depth": 2,
        "prop_output_dim": 128,
        "n_embd": 128,
        "n_layer": 2,
        "n_head": 4,
        "diffusion_step_embed_dim": 32,
        "head_channels": (32, 64),
        "num_inference_steps": 8,
    },
    # The contract suite's size: every code path, a few thousand parameters.
    "tiny": {
        "horizon": 4,
        "n_action_steps": 2,
        "num_points": 32,
        "pointnet_hidden_dim": 8,
        "pointnet_hidden_depth": 1,
        "pointnet_output_dim": 8,
        "prop_hidden_dim": 8,
        "prop_hidden_depth": 1,
        "prop_output_dim": 8,
        "n_embd": 8,
        "n_layer": 1,
        "n_head": 2,
        "mlp_ratio": 2,
        "diffusion_step_embed_dim": 8,
        "head_channels": (4,),
        "head_kernel_size": 3,
        "head_n_groups": 2,
        "num_train_timesteps": 10,
        "num_inference_steps": 3,
    },
}

# Paper Table 7: AdamW lr 1e-4, weight decay 0.1, 1000 warm-up steps, cosine decay (over 300k
# steps in the paper) to 5e-6. Table 7 gives no betas or epsilon: AdamW's defaults.
OPTIMIZER: dict[str, Any] = {
    "lr": 1e-4,
    "betas": (0.9, 0.999),
    "eps": 1e-8,
    "weight_decay": 0.1,
    "warmup_steps": 1000,
    "min_lr": 5e-6,
}
