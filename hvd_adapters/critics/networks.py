"""The hierarchical Q network and the value network (paper Sec. 3.2, App. C.3, Table 10).

Q: observation tokens, then one token per hierarchy level's action chunk, through one decoder
whose mask lets level i's token see the observation and levels <= i only, so all L values
Q_i(s, a_{<=i}) come from ONE forward pass (Eq. 3-5). A residual variant (Table 16) reads
Q_i = Q_{i-1} + delta_i. V(s): its own tokenisers and decoder over the observation tokens,
mean-pooled into an MLP (Table 10: MLP [128 x 256 x 64]).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from hvd_adapters.adapter import DatasetFeatures
from hvd_adapters.critics.tokenizers import ImageTokenizer, LanguageTokenizer, StateTokenizer
from hvd_adapters.critics.transformer import Decoder
from hvd_adapters.hierarchy import ActionHierarchy


@dataclass
class CriticConfig:
    width: int = 256  # decoder width (Table 10)
    depth: int = 4  # decoder blocks (Table 10)
    mlp_dim: int = 1024  # GeGLU hidden size (Table 10)
    num_heads: int = 4  # attention heads (Table 10)
    num_kv_heads: int = 1  # key/value heads: grouped-query attention (Table 10)
    dropout: float = 0.0
    q_head_hidden: int = 256  # the MLP that reads Q_i off level token i
    value_mlp: tuple[int, ...] = (128, 256, 64)  # Table 10 "Value Network MLP[128x256x64]"
    residual: bool = False  # Table 16: Q_i = Q_{i-1} + delta_i
    use_language: bool = True  # a task-prompt token (multi-task critics, Table 3)
    image_keys: tuple[str, ...] | None = None  # None: every camera the dataset has
    image_tokens: int = 4  # tokens per camera after pooling the vision tower's patches
    image_tower: dict = field(default_factory=dict)  # SiglipVisionConfig overrides
    image_tower_path: str | None = None  # local SiglipVisionModel directory
    point_cloud_tokens: int = 1
    use_point_cloud: bool = True  # False: ignore the dataset's point cloud (a state-only critic)

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["value_mlp"] = list(self.value_mlp)
        if self.image_keys is not None:
            data["image_keys"] = list(self.image_keys)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> CriticConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown critic settings {sorted(unknown)}; allowed: {sorted(known)}")
        data = dict(data)
        if "value_mlp" in data:
            data["value_mlp"] = tuple(data["value_mlp"])
        if data.get("image_keys") is not None:
            data["image_keys"] = tuple(data["image_keys"])
        return cls(**data)


CRITIC_PRESETS: dict[str, dict] = {
    "paper": {},  # Table 10
    "cpu": {"width": 128, "depth": 2, "mlp_dim": 512, "num_heads": 4, "num_kv_heads": 1,
            "q_head_hidden": 128, "value_mlp": (128, 128, 64)},
    "tiny": {"width": 32, "depth": 1, "mlp_dim": 64, "num_heads": 2, "num_kv_heads": 1,
             "q_head_hidden": 32, "value_mlp": (32, 32)},
}


def critic_config(preset: str = "paper", **overrides) -> CriticConfig:
    if preset not in CRITIC_PRESETS:
        raise ValueError(f"unknown critic preset {preset!r}; known: {sorted(CRITIC_PRESETS)}")
    return CriticConfig.from_dict({**CRITIC_PRESETS[preset], **overrides})


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.GELU()]
    return nn.Sequential(*layers[:-1])


class ObservationEncoder(nn.Module):
    """All observation tokens of one frame: [B, n_obs_tokens, width], type-embedded."""

    def __init__(self, features: DatasetFeatures, config: CriticConfig):
        super().__init__()
        width = config.width
        self.state = StateTokenizer(features.state_dim, width)
        self.language = LanguageTokenizer(features.tasks, width) if config.use_language else None
        keys = sorted(features.image_shapes) if config.image_keys is None else config.image_keys
        self.image_keys = list(keys)
        self.images = nn.ModuleDict({
            key.replace(".", "__"): ImageTokenizer(
                features.image_shapes[key], width, config.image_tokens, config.image_tower,
                config.image_tower_path)
            for key in self.image_keys
        })
        self.point_cloud = None
        if features.point_cloud_shape is not None and config.use_point_cloud:
            from hvd_adapters.critics.point_cloud import PointCloudTokenizer

            self.point_cloud = PointCloudTokenizer(width, num_tokens=config.point_cloud_tokens)
        self.num_tokens = (1 + int(self.language is not None)
                           + config.image_tokens * len(self.image_keys)
                           + (config.point_cloud_tokens if self.point_cloud is not None else 0))
        self.type_embedding = nn.Parameter(torch.zeros(self.num_tokens, width))
        nn.init.normal_(self.type_embedding, std=0.02)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens = [self.state(obs["observation.state"])]
        if self.language is not None:
            tokens.append(self.language(obs["task_index"]))
        for key in self.image_keys:
            tokens.append(self.images[key.replace(".", "__")](obs[key]))
        if self.point_cloud is not None:
            tokens.append(self.point_cloud(obs["observation.point_cloud"]))
        return torch.cat(tokens, dim=1) + self.type_embedding


def hierarchical_mask(num_obs_tokens: int, num_levels: int) -> torch.Tensor:
    """[N, N] bool, True = may attend. Observation tokens see each other; level token i sees the
    observation and level tokens j <= i (Eq. 3): Q_i depends on a_{<=i} only."""
    n = num_obs_tokens + num_levels
    allowed = torch.zeros(n, n, dtype=torch.bool)
    allowed[:, :num_obs_tokens] = True
    allowed[num_obs_tokens:, num_obs_tokens:] = torch.tril(
        torch.ones(num_levels, num_levels, dtype=torch.bool)
    )
    return allowed


class LevelHeads(nn.Module):
    """One MLP [width -> hidden -> 1] per level, reading Q_i (or delta_i) off level token i
    (Eq. 3-5): level tokens [B, L, width] -> [B, L].

    The L MLPs' weights are stacked ([L, out, in], nn.Linear's layout) so all levels run as two
    batched matmuls instead of a Python loop over L modules; the math is that of L separate
    nn.Linear -> GELU -> nn.Linear heads. A state dict with the per-level keys of those separate
    heads (`0.0.weight`, ..., written before the heads were stacked) still loads.
    """

    def __init__(self, num_levels: int, width: int, hidden: int):
        super().__init__()
        # built as L separate MLPs and stacked, so a seed gives the same initial weights (and
        # leaves the RNG in the same state) as the per-level heads did
        per_level = [_mlp([width, hidden, 1]) for _ in range(num_levels)]
        self.hidden_weight = nn.Parameter(torch.stack([h[0].weight.detach() for h in per_level]))
        self.hidden_bias = nn.Parameter(torch.stack([h[0].bias.detach() for h in per_level]))
        self.out_weight = nn.Parameter(torch.stack([h[2].weight.detach() for h in per_level]))
        self.out_bias = nn.Parameter(torch.stack([h[2].bias.detach() for h in per_level]))

    def forward(self, level_tokens: torch.Tensor) -> torch.Tensor:
        x = level_tokens.transpose(0, 1)  # [L, B, width]
        hidden = F.gelu(torch.baddbmm(self.hidden_bias.unsqueeze(1), x,
                                      self.hidden_weight.transpose(1, 2)))  # [L, B, hidden]
        q = torch.baddbmm(self.out_bias.unsqueeze(1), hidden, self.out_weight.transpose(1, 2))
        return q.squeeze(-1).T  # [B, L]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        per_level = {"hidden_weight": "0.weight", "hidden_bias": "0.bias",
                     "out_weight": "2.weight", "out_bias": "2.bias"}
        levels = 0
        while f"{prefix}{levels}.0.weight" in state_dict:
            levels += 1
        if levels:  # the per-level layout: stack it (a level count that differs fails below)
            for name, key in per_level.items():
                state_dict[prefix + name] = torch.stack(
                    [state_dict.pop(f"{prefix}{i}.{key}") for i in range(levels)])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class HierarchicalQNetwork(nn.Module):
    def __init__(self, features: DatasetFeatures, hierarchy: ActionHierarchy, chunk_size: int,
                 config: CriticConfig):
        super().__init__()
        self.config = config
        self.hierarchy = hierarchy
        self.chunk_size = chunk_size
        self.encoder = ObservationEncoder(features, config)
        self.level_dims = [list(level.dims) for level in hierarchy.levels]
        # one Linear per level: each does exactly its level's FLOPs, which measured faster than
        # one zero-padded or block-diagonal projection of all levels at once
        self.action_tokens = nn.ModuleList(
            nn.Linear(chunk_size * len(dims), config.width) for dims in self.level_dims
        )
        self.level_embedding = nn.Parameter(torch.zeros(len(self.level_dims), config.width))
        nn.init.normal_(self.level_embedding, std=0.02)
        self.decoder = Decoder(config.width, config.depth, config.mlp_dim, config.num_heads,
                               config.num_kv_heads, config.dropout)
        self.heads = LevelHeads(len(self.level_dims), config.width, config.q_head_hidden)
        self.register_buffer(
            "allowed", hierarchical_mask(self.encoder.num_tokens, len(self.level_dims)),
            persistent=False,
        )

    def forward(self, obs: dict[str, torch.Tensor], chunk_actions: torch.Tensor) -> torch.Tensor:
        """chunk_actions [B, k, D] -> Q [B, L], one value per level."""
        return self.q_from_tokens(self.encoder(obs), chunk_actions)

    def q_from_tokens(self, obs_tokens: torch.Tensor, chunk_actions: torch.Tensor) -> torch.Tensor:
        """`forward` with the observation already encoded (`self.encoder(obs)`, [B or 1,
        n_obs_tokens, width]); a batch of 1 is shared by all B chunks, so scoring B candidate
        chunks of one observation encodes it once (guided inference, hvd_adapters/guided.py)."""
        b = chunk_actions.shape[0]
        level_tokens = torch.stack([
            proj(chunk_actions[:, :, dims].reshape(b, -1))
            for proj, dims in zip(self.action_tokens, self.level_dims, strict=True)
        ], dim=1) + self.level_embedding  # [B, L, width]
        if obs_tokens.shape[0] != b:
            obs_tokens = obs_tokens.expand(b, -1, -1)
        x = torch.cat([obs_tokens, level_tokens], dim=1)
        x = self.decoder(x, self.allowed)[:, self.encoder.num_tokens:]  # [B, L, width]
        q = self.heads(x)  # [B, L]
        return q.cumsum(dim=-1) if self.config.residual else q


class ValueNetwork(nn.Module):
    def __init__(self, features: DatasetFeatures, config: CriticConfig):
        super().__init__()
        self.encoder = ObservationEncoder(features, config)
        self.decoder = Decoder(config.width, config.depth, config.mlp_dim, config.num_heads,
                               config.num_kv_heads, config.dropout)
        self.head = _mlp([config.width, *config.value_mlp, 1])
        n = self.encoder.num_tokens
        self.register_buffer("allowed", torch.ones(n, n, dtype=torch.bool), persistent=False)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """-> V [B]."""
        x = self.decoder(self.encoder(obs), self.allowed)
        return self.head(x.mean(dim=1)).squeeze(-1)
