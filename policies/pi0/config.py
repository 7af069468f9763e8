"""pi0 presets, LoRA defaults and the paper's Table 9 optimiser.

A preset is a dict of LeRobot `PI0Config` fields ("full": the released PaliGemma 3B + Gemma 300M
sizes) or `SizedPI0Config` fields ("tiny": a CPU test model, see policies/pi0/model.py); the
adapter option "pi0" overrides any of them. With a "checkpoint", the checkpoint's own config.json
is the base instead of the preset.
"""

from __future__ import annotations

PRESETS: dict[str, dict] = {
    # The released pi0 (PaliGemma gemma_2b + gemma_300m action expert, SigLIP 224), paper
    # Table 9's chunk of 20 actions, all executed before the next call (LeRobot's pi0 convention).
    "full": {
        "paligemma_variant": "gemma_2b",
        "action_expert_variant": "gemma_300m",
        "chunk_size": 20,
        "n_action_steps": 20,
        "num_inference_steps": 10,
        "image_resolution": (224, 224),
        "tokenizer_max_length": 48,
    },
    # A ~0.13 M-parameter pi0 with the same code path (8 heads of width 8, two layers per tower,
    # a one-layer SigLIP on 16x16 images): a forward + backward takes ~20 ms on one CPU core.
    "tiny": {
        "chunk_size": 8,
        "n_action_steps": 4,
        "num_inference_steps": 3,
        "image_resolution": (16, 16),
        "tokenizer_max_length": 16,
    },
}
SIZED_PRESETS = {"tiny"}  # presets built with SizedPI0Config / SizedPI0Policy

# The paper's camera order (head, left wrist, right wrist); pi0 reads its views as a list.
CAMERA_ORDER = ("head", "left_wrist", "right_wrist")
MAX_CAMERAS = 3

# LoRA (peft). LeRobot's own `PI0Policy._get_default_peft_targets` targets the action expert's
# q/v projections and the five action/state/time projections; we take all four attention
# projections of the expert (q, k, v, o) and the same five projections. Rank and alpha follow
# openpi's `gemma_300m_lora` (32 / 32). Names are relative to LeRobot's `PI0Policy`.
LORA_DEFAULTS: dict = {
    "r": 32,
    "alpha": 32,
    "dropout": 0.0,
    "target_modules": (
        r"(.*\.gemma_expert\..*\.self_attn\.(q|k|v|o)_proj"
        r"|model\.(state_proj|action_in_proj|action_out_proj|action_time_mlp_in|action_time_mlp_out))"
    ),
    "modules_to_save": [],  # modules trained in full, e.g. ["action_out_proj"]
}

# Paper Table 9: AdamW, lr 1e-4, betas (0.9, 0.95), eps 1e-8, weight decay 1e-10, cosine decay
# over 50k steps; warm-up and floor as LeRobot's pi0 scheduler (1000 steps, peak / 10).
OPTIMIZER = {"lr": 1e-4, "betas": (0.9, 0.95), "eps": 1e-8, "weight_decay": 1e-10,
             "warmup_steps": 1000, "min_lr": 1e-5}
