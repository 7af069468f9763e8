"""Observation tokenisers of the HVD critic (paper App. C.3): each modality becomes a few tokens
of the decoder's width. Proprio via an MLP, language via word-token embeddings, RGB via a
SigLIP-style vision tower (transformers), point clouds via PointNet (critics/point_cloud.py).
"""

from __future__ import annotations

import re
import zlib

import torch
from torch import nn

LANGUAGE_VOCAB = 4096
MAX_WORDS = 16


def word_token_ids(text: str, vocab: int = LANGUAGE_VOCAB, max_words: int = MAX_WORDS) -> list[int]:
    """Hash each lower-cased word to one of `vocab` ids (0 is padding): a fixed tokenizer that
    needs no files and gives the same ids on every machine (crc32, not Python's salted hash)."""
    words = re.findall(r"[a-z0-9]+", text.lower())[:max_words]
    return [1 + zlib.crc32(w.encode()) % (vocab - 1) for w in words]


class StateTokenizer(nn.Module):
    """Proprioception [B, S] -> one token [B, 1, width]."""

    def __init__(self, state_dim: int, width: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(state_dim, width), nn.GELU(), nn.Linear(width, width))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(state).unsqueeze(1)


class LanguageTokenizer(nn.Module):
    """The task prompt -> one token: mean of its word-token embeddings.

    The prompts of the dataset's task table are tokenised once into a buffer, so a batch only
    carries task indices. Two prompts that share words share embeddings (multi-task, Table 3).
    """

    def __init__(self, tasks: list[str], width: int):
        super().__init__()
        ids = torch.zeros(max(len(tasks), 1), MAX_WORDS, dtype=torch.long)
        for i, task in enumerate(tasks):
            tokens = word_token_ids(task)
            ids[i, : len(tokens)] = torch.tensor(tokens, dtype=torch.long)
        self.register_buffer("task_token_ids", ids, persistent=False)
        self.embed = nn.Embedding(LANGUAGE_VOCAB, width, padding_idx=0)

    def forward(self, task_index: torch.Tensor) -> torch.Tensor:
        ids = self.task_token_ids[task_index]  # [B, MAX_WORDS]
        mask = (ids > 0).unsqueeze(-1).float()
        pooled = (self.embed(ids) * mask).sum(1) / mask.sum(1).clamp(min=1.0)
        return pooled.unsqueeze(1)


class ImageTokenizer(nn.Module):
    """One RGB view [B, 3, H, W] in [0, 1] -> `num_tokens` tokens via a SigLIP vision tower.

    `pretrained` is a local directory holding a SiglipVisionModel (never the hub); without it a
    random-init tower of the given size is built (tests, CPU runs).
    """

    def __init__(self, image_shape: tuple[int, int, int], width: int, num_tokens: int = 4,
                 tower: dict | None = None, pretrained: str | None = None, freeze: bool = True):
        super().__init__()
        from transformers import SiglipVisionConfig, SiglipVisionModel

        if pretrained:
            self.tower = SiglipVisionModel.from_pretrained(pretrained, local_files_only=True)
        else:
            _, h, _ = image_shape
            settings = {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
                        "num_attention_heads": 2, "patch_size": 8, "image_size": h,
                        **(tower or {})}
            self.tower = SiglipVisionModel(SiglipVisionConfig(**settings))
        if pretrained and freeze:
            self.tower.requires_grad_(False)
        size = self.tower.config.image_size
        self.resize = tuple(image_shape[1:]) != (size, size)
        self.image_size = size
        self.pool = nn.AdaptiveAvgPool1d(num_tokens)
        self.proj = nn.Linear(self.tower.config.hidden_size, width)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if self.resize:
            image = nn.functional.interpolate(image, size=(self.image_size,) * 2, mode="bilinear",
                                              align_corners=False)
        patches = self.tower(pixel_values=image * 2.0 - 1.0).last_hidden_state  # [B, P, hidden]
        pooled = self.pool(patches.transpose(1, 2)).transpose(1, 2)  # [B, num_tokens, hidden]
        return self.proj(pooled)
