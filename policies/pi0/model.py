"""The one extension point into LeRobot 0.6's pi0: sizes as config fields.

LeRobot's pi0 is written for the released model only. These are the lines that fix its size
(lerobot 0.6.1, `lerobot/policies/pi0/`):
- `PI0Config.__post_init__` accepts `paligemma_variant` / `action_expert_variant` in
  {"gemma_2b", "gemma_300m"} only, and `get_gemma_config(variant)` maps those names to widths;
- `PaliGemmaWithExpertModel.__init__` hard-wires the vocabulary (257152) and SigLIP's MLP width
  (4304) and projection width (2048), and takes SigLIP's depth, width and patch size from the
  transformers defaults (27 x 1152, patch 14: a 400 M-parameter tower);
- `compute_layer_complete` reshapes the joint attention output with `1 * 8 * head_dim`, so both
  towers must have exactly 8 query heads of the same `head_dim` (that one we respect rather than
  patch: a small model can have 8 narrow heads).

`SizedPI0Config` is a `PI0Config` whose sizes are fields; `SizedPI0Policy` is a `PI0Policy` built
from it. Their constructors repeat LeRobot's with the sizes read from the config instead of the
constants; every method (embedding, the joint forward, the loss, flow sampling, save/load) is
LeRobot's own, inherited unchanged. The config registers under its own LeRobot policy type, so a
checkpoint written by `SizedPI0Policy.save_pretrained` (LeRobot's method) reloads through
`PreTrainedConfig.from_pretrained`. Nothing in LeRobot is patched.

The constructors mirror lerobot 0.6's; `check_lerobot_version` refuses any other series.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import lerobot
from torch import nn

SUPPORTED_LEROBOT_SERIES = "0.6"


class UnsupportedLeRobotVersion(RuntimeError):
    """The installed LeRobot is not the series this extension point was written against."""


def check_lerobot_version(version: str | None = None) -> None:
    """Raise unless LeRobot is a 0.6.x release (the series whose pi0 constructors we mirror)."""
    version = lerobot.__version__ if version is None else version
    if not str(version).startswith(SUPPORTED_LEROBOT_SERIES + "."):
        raise UnsupportedLeRobotVersion(
            f"the pi0 adapter (policies/pi0/model.py) mirrors the constructors of LeRobot "
            f"{SUPPORTED_LEROBOT_SERIES}.x's pi0, but lerobot {version} is installed; install "
            f"'lerobot[pi]>={SUPPORTED_LEROBOT_SERIES}.1,<0.7' or port policies/pi0/model.py to "
            "the new release"
        )


check_lerobot_version()

# ruff: noqa: E402  (the imports below are only meaningful once the version is known)
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.modeling_pi0 import (
    GemmaConfig,
    PaliGemmaWithExpertModel,
    PI0Policy,
    PI0Pytorch,
)
from lerobot.policies.pi_gemma import (
    PaliGemmaForConditionalGenerationWithPiGemma,
    PiGemmaForCausalLM,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from transformers.models.auto import CONFIG_MAPPING

SIZED_PI0_TYPE = "hvd_pi0_sized"
ATTENTION_HEADS = 8  # fixed by lerobot's compute_layer_complete (`1 * 8 * head_dim`)


@PreTrainedConfig.register_subclass(SIZED_PI0_TYPE)
@dataclass
class SizedPI0Config(PI0Config):
    """`PI0Config` with the network's sizes as fields instead of variant names (CPU tests, research
    ablations). The defaults are the tiny CPU model; the released pi0 is plain `PI0Config`."""

    paligemma_variant: str = "sized"  # informational: the sizes below are what is built
    action_expert_variant: str = "sized"
    # PaliGemma's language model (the VLM) -- gemma_2b: 2048 / 18 / 16384 / 1 / 256
    vlm_width: int = 64
    vlm_depth: int = 2
    vlm_mlp_dim: int = 128
    # the action expert -- gemma_300m: 1024 / 18 / 4096 / 1 / 256; depth must equal vlm_depth
    expert_width: int = 32
    expert_mlp_dim: int = 64
    # both towers: 8 query heads (hard-wired by LeRobot), shared KV heads and head width
    num_kv_heads: int = 1
    head_dim: int = 8
    # token vocabulary (PaliGemma: 257152); must cover the tokenizer's ids
    vocab_size: int = 128
    # SigLIP vision tower -- PaliGemma: 1152 / 4304 / 27 / 16 / patch 14
    vision_width: int = 32
    vision_mlp_dim: int = 64
    vision_depth: int = 1
    vision_heads: int = 2
    vision_patch_size: int = 4

    def __post_init__(self):
        # PI0Config.__post_init__ would reject the "sized" variant names; run its base class's
        # and repeat its remaining checks, then ours.
        PreTrainedConfig.__post_init__(self)
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) cannot be greater than chunk_size "
                f"({self.chunk_size})"
            )
        if self.dtype not in ("bfloat16", "float32"):
            raise ValueError(f"Invalid dtype: {self.dtype}")
        if self.image_resolution[0] % self.vision_patch_size:
            raise ValueError(
                f"image_resolution {tuple(self.image_resolution)} is not a multiple of "
                f"vision_patch_size {self.vision_patch_size}"
            )

    def gemma_configs(self) -> tuple[GemmaConfig, GemmaConfig]:
        """(VLM, action expert) in the shape `get_gemma_config` returns for a variant name."""
        vlm = GemmaConfig(self.vlm_width, self.vlm_depth, self.vlm_mlp_dim, ATTENTION_HEADS,
                          self.num_kv_heads, self.head_dim)
        expert = GemmaConfig(self.expert_width, self.vlm_depth, self.expert_mlp_dim,
                             ATTENTION_HEADS, self.num_kv_heads, self.head_dim)
        return vlm, expert


class SizedPaliGemmaWithExpertModel(PaliGemmaWithExpertModel):
    """`PaliGemmaWithExpertModel` whose vocabulary and SigLIP tower come from `SizedPI0Config`.
    Mirrors lerobot 0.6.1's `PaliGemmaWithExpertModel.__init__` line for line otherwise."""

    def __init__(self, config: SizedPI0Config):
        nn.Module.__init__(self)
        self.freeze_vision_encoder = config.freeze_vision_encoder
        self.train_expert_only = config.train_expert_only
        vlm, expert = config.gemma_configs()

        vlm_hf = CONFIG_MAPPING["paligemma"]()
        vlm_hf._vocab_size = config.vocab_size  # noqa: SLF001
        vlm_hf.image_token_index = config.vocab_size
        text = vlm_hf.text_config
        text.hidden_size = vlm.width
        text.intermediate_size = vlm.mlp_dim
        text.num_attention_heads = vlm.num_heads
        text.head_dim = vlm.head_dim
        text.num_hidden_layers = vlm.depth
        text.num_key_value_heads = vlm.num_kv_heads
        text.hidden_activation = "gelu_pytorch_tanh"
        text.dtype = "float32"
        text.vocab_size = config.vocab_size
        text.use_adarms = False
        text.adarms_cond_dim = None
        vision = vlm_hf.vision_config
        vision.image_size = config.image_resolution[0]
        vision.patch_size = config.vision_patch_size
        vision.hidden_size = config.vision_width
        vision.intermediate_size = config.vision_mlp_dim
        vision.num_hidden_layers = config.vision_depth
        vision.num_attention_heads = config.vision_heads
        vision.projection_dim = vlm.width  # image tokens join the language tokens
        vision.projector_hidden_act = "gelu_fast"
        vision.dtype = "float32"

        expert_hf = CONFIG_MAPPING["gemma"](
            head_dim=expert.head_dim,
            hidden_size=expert.width,
            intermediate_size=expert.mlp_dim,
            num_attention_heads=expert.num_heads,
            num_hidden_layers=expert.depth,
            num_key_value_heads=expert.num_kv_heads,
            vocab_size=config.vocab_size,
            hidden_activation="gelu_pytorch_tanh",
            dtype="float32",
            use_adarms=False,
            adarms_cond_dim=None,
        )
        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm_hf)
        self.gemma_expert = PiGemmaForCausalLM(config=expert_hf)
        self.gemma_expert.model.embed_tokens = None
        self.to_bfloat16_for_selected_params(config.dtype)
        self._set_requires_grad()


class SizedPI0Pytorch(PI0Pytorch):
    """`PI0Pytorch` on `SizedPaliGemmaWithExpertModel`; mirrors lerobot 0.6.1's constructor."""

    def __init__(self, config: SizedPI0Config, rtc_processor=None):
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        if config.image_resolution[0] != config.image_resolution[1]:
            raise ValueError(
                f"PaliGemma expects square image resolution, invalid resolution: "
                f"{config.image_resolution}"
            )
        width = config.expert_width
        self.paligemma_with_expert = SizedPaliGemmaWithExpertModel(config)
        self.action_in_proj = nn.Linear(config.max_action_dim, width)
        self.action_out_proj = nn.Linear(width, config.max_action_dim)
        self.state_proj = nn.Linear(config.max_state_dim, width)
        self.action_time_mlp_in = nn.Linear(2 * width, width)
        self.action_time_mlp_out = nn.Linear(width, width)
        self.gradient_checkpointing_enabled = False
        if config.compile_model:
            raise ValueError("compile_model is not supported by the sized pi0 (a test model)")


class SizedPI0Policy(PI0Policy):
    """`PI0Policy` built from a `SizedPI0Config`; every method is LeRobot's own."""

    config_class = SizedPI0Config
    name = SIZED_PI0_TYPE

    def __init__(self, config: SizedPI0Config, **kwargs):
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = SizedPI0Pytorch(config, rtc_processor=self.rtc_processor)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.reset()


def pi0_processors(config: PI0Config, dataset_stats: dict | None, tokenizer):
    """LeRobot 0.6.1's `make_pi0_pre_post_processors` (lerobot/policies/pi0/processor_pi0.py):
    the same steps in the same order, with `tokenizer` (a tokenizer object, or a local folder
    AutoTokenizer reads) where LeRobot's names the hub's PaliGemma tokenizer. A step built from
    an object saves no tokenizer name: a LeRobot user loading the processors passes it back,
    `preprocessor_overrides={"tokenizer_processor": {"tokenizer": ...}}`."""
    from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
    from lerobot.processor import (
        AbsoluteActionsProcessorStep,
        RelativeActionsProcessorStep,
        TokenizerProcessorStep,
        make_default_policy_processor_steps,
        make_policy_processor_pipelines,
    )

    relative_step = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )
    steps = make_default_policy_processor_steps(config, dataset_stats)
    source = {"tokenizer_name": str(tokenizer)} if isinstance(tokenizer, (str, Path)) else \
        {"tokenizer": tokenizer}
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        Pi0NewLineProcessor(),
        TokenizerProcessorStep(max_length=config.tokenizer_max_length, padding_side="right",
                               padding="max_length", **source),
        steps.to_device,
        relative_step,
        steps.normalize,
    ]
    output_steps = [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions,
                                     relative_step=relative_step),
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)


def make_hvd_pi0_sized_pre_post_processors(config: SizedPI0Config,
                                           dataset_stats: dict | None = None):
    """The processors LeRobot's `make_pre_post_processors` finds for the sized type (by its
    naming convention, in the config's module): pi0's, with the character tokenizer the sized
    models are built for (`char_tokenizer`)."""
    return pi0_processors(config, dataset_stats, char_tokenizer())


def char_tokenizer():
    """A deterministic character-level tokenizer (printable ASCII + newline, 99 ids) for the
    sized test models, built in-process so tests need no files."""
    from tokenizers import Regex, Tokenizer, pre_tokenizers, processors
    from tokenizers.models import WordLevel
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<unk>", "<bos>"]
    chars = [chr(i) for i in range(32, 127)] + ["\n"]
    vocab = {tok: i for i, tok in enumerate(specials + chars)}
    model = Tokenizer(WordLevel(vocab, unk_token="<unk>"))
    model.pre_tokenizer = pre_tokenizers.Split(Regex(r"[\s\S]"), behavior="isolated")
    model.post_processor = processors.TemplateProcessing(
        single="<bos> $A", special_tokens=[("<bos>", vocab["<bos>"])]
    )
    return PreTrainedTokenizerFast(tokenizer_object=model, pad_token="<pad>", unk_token="<unk>",
                                   bos_token="<bos>")


def policy_class_for(config: PI0Config) -> type[PI0Policy]:
    """LeRobot's `PI0Policy` for the released sizes, `SizedPI0Policy` for a sized config."""
    return SizedPI0Policy if isinstance(config, SizedPI0Config) else PI0Policy
