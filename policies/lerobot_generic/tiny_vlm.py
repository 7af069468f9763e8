"""A tiny SmolVLM (config + processor files, no weights) for SmolVLA's CPU test preset.

LeRobot's SmolVLA builds its VLM with `AutoConfig.from_pretrained(vlm_model_name)` and reads the
image special tokens from `AutoProcessor.from_pretrained(vlm_model_name)`; its pre-processor
tokenises the task with the same directory. A local directory holding a small config and a
character-level processor therefore gives a SmolVLA of ~0.2 M parameters with no hub access. The
files are deterministic, written once into a cache folder and reused.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

VERSION = "v1"  # bump when the files below change
SPECIAL_TOKENS = ["<pad>", "<unk>", "<|im_start|>", "<end_of_utterance>",
                  "<fake_token_around_image>", "<global-img>", "<image>"]


def cache_root() -> Path:
    return Path(os.environ.get("HVD_CACHE", Path.home() / ".cache" / "hvd_adapters"))


def tiny_smolvlm_dir() -> Path:
    """The folder (created on first use) that SmolVLA's `vlm_model_name` points at."""
    final = cache_root() / f"tiny_smolvlm-{VERSION}"
    if (final / "config.json").is_file() and (final / "processor_config.json").is_file():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tiny_smolvlm.", dir=final.parent))
    try:
        _write(tmp)
        if not final.exists():
            os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def _write(directory: Path) -> None:
    from tokenizers import Regex, Tokenizer, pre_tokenizers
    from tokenizers.models import WordLevel
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    chars = [chr(i) for i in range(32, 127)] + ["\n"]
    vocab = {tok: i for i, tok in enumerate(SPECIAL_TOKENS + chars)}
    model = Tokenizer(WordLevel(vocab, unk_token="<unk>"))
    model.pre_tokenizer = pre_tokenizers.Split(Regex(r"[\s\S]"), behavior="isolated")
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=model, pad_token="<pad>", unk_token="<unk>", bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        extra_special_tokens={"fake_image_token": "<fake_token_around_image>",
                              "image_token": "<image>", "global_image_token": "<global-img>",
                              "end_of_utterance_token": "<end_of_utterance>"},
    )
    image_processor = SmolVLMImageProcessor(size={"longest_edge": 32},
                                            max_image_size={"longest_edge": 32},
                                            do_image_splitting=False)
    SmolVLMProcessor(image_processor=image_processor, tokenizer=tokenizer,
                     video_processor=SmolVLMVideoProcessor(), image_seq_len=4
                     ).save_pretrained(directory)
    SmolVLMConfig(
        text_config={"model_type": "llama", "vocab_size": len(vocab), "hidden_size": 64,
                     "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
                     "num_key_value_heads": 2, "head_dim": 16, "max_position_embeddings": 512},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
                       "num_attention_heads": 2, "image_size": 32, "patch_size": 8},
        scale_factor=2, image_token_id=vocab["<image>"],
    ).save_pretrained(directory)
