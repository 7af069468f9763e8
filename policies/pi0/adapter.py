"""pi0 adapter: LeRobot 0.6's `PI0Policy` (PaliGemma + flow-matching action expert) with LoRA.

The loss is LeRobot's own: `PI0Policy.forward` samples the noise and the flow time, and its inner
`PI0Pytorch.forward` returns the velocity MSE unreduced, [B, chunk, max_action_dim], before
`PI0Policy.forward` drops the padding dims and averages. `per_element_loss` runs that path as it is
through the pi0 recorder of policies/lerobot_generic/recorders.py (the one `lerobot:pi0` uses),
which records the inner tensor, cut to the real action dims; `native_loss` is
`PI0Policy.forward`'s mean. Sampling is `PI0Policy.predict_action_chunk` (Euler integration with
the config's `num_inference_steps`).

Language: the batch's "task" strings are tokenised like LeRobot's pi0 pre-processor (a newline
appended, padded right to `tokenizer_max_length`) with the tokenizer from a local directory
(option "tokenizer"); a batch may instead carry "observation.language.tokens" and
"observation.language.attention_mask" already. The tiny preset builds a character-level tokenizer
in-process when none is given.

Conditioning (advantage-conditioned extraction, `features.condition_dim` = C > 0): the batch's
"condition" [B, C] (+1 / -1 / 0, hvd_adapters/adapter.py) occupies C state dims after the real
state (the config's `observation.state` has state_dim + C dims; pi0 pads the rest to
`max_state_dim` with zeros, so a dropped entry, 0, reads as padding). The state enters pi0 in the
suffix only (`embed_suffix`'s `state_proj`), so the prefix (images, language) does not depend on
it: `guided_sample_actions` runs LeRobot's `predict_action_chunk` with its `denoise_step`
evaluated twice per Euler step on the one prefix KV cache, v = (1 - w) v(condition 0) + w
v(condition). LeRobot's saved processors pass the C dims as they come (identity statistics), so
a LeRobot user feeds `observation.state` = [the robot's raw state, the C indicators].

Persistence: the adapter's folder is a LeRobot checkpoint, laid out as LeRobot's own trainer
writes one (`lerobot/common/train_utils.py`'s `save_checkpoint`). With a base from a
"checkpoint": LeRobot's PEFT layout, peft's adapter_model.safetensors + adapter_config.json (whose
`base_model_name_or_path` is that checkpoint) and LeRobot's config.json with `use_peft`, which
`make_policy` / `lerobot-eval --policy.path` load as LeRobot loads a PEFT run. A random-initialised
base (no checkpoint holds it; LeRobot never trains PEFT without one): config.json +
model.safetensors with the LoRA merged, a plain LeRobot checkpoint, and the frozen base in `base/`
beside the peft files, from which the adapter itself reloads. Either way LeRobot's processors
carry HVD's statistics (`lerobot_processors`), hvd_adapter.json holds hvd-adapters' metadata, and
`tokenizer/` the tokenizer when one is configured. `merge_lora()` folds LoRA into the weights and
hands back a plain LeRobot policy (`hvd-wrap export`).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.modeling_pi0 import PI0Policy
from lerobot.processor import TokenizerProcessorStep
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from peft import LoraConfig, PeftModel, get_peft_model, set_peft_model_state_dict
from safetensors.torch import load_file, save_file

from hvd_adapters.adapter import (
    CONFIG_NAME,
    AdapterError,
    AdapterSpec,
    BackboneAdapter,
    DatasetFeatures,
    read_adapter_config,
)
from hvd_policies.lerobot_generic.adapter import append_condition, condition_stats
from hvd_policies.lerobot_generic.checkpoint import save_lerobot_checkpoint
from hvd_policies.lerobot_generic.recorders import ELEMENT_LOSSES
from hvd_policies.pi0.config import (
    CAMERA_ORDER,
    LORA_DEFAULTS,
    MAX_CAMERAS,
    OPTIMIZER,
    PRESETS,
    SIZED_PRESETS,
)
from hvd_policies.pi0.model import (
    SizedPI0Config,
    char_tokenizer,
    check_lerobot_version,
    pi0_processors,
    policy_class_for,
)

STATE = "observation.state"
IMAGE_PREFIX = "observation.images."
LEROBOT_WEIGHTS = "model.safetensors"
PEFT_WEIGHTS = "adapter_model.safetensors"
BASE_DIR = "base"  # a random-initialised base saved with the adapter, as a LeRobot checkpoint
TOKENIZER_DIR = "tokenizer"
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"  # what LeRobot's pi0 processors name
# pi0 never calls its language-model heads; LeRobot checkpoints may omit them
UNUSED_KEYS = ("model.paligemma_with_expert.paligemma.lm_head.weight",
               "model.paligemma_with_expert.gemma_expert.lm_head.weight")
OPTION_KEYS = ("preset", "checkpoint", "tokenizer", "pi0", "image_keys", "lora", "bf16_autocast",
               "gradient_checkpointing", "mask_padding")

PI0_LOSS = ELEMENT_LOSSES["pi0"]  # the registry's recorder of LeRobot's pi0 loss

log = logging.getLogger(__name__)


class _ConfigOnly:
    """A policy stand-in holding a config, for a checkpoint whose weights peft writes."""

    def __init__(self, config: PI0Config):
        self.config = config


class Pi0Adapter(BackboneAdapter):
    name = "pi0"
    accepts_condition = True
    condition_deploy = ("append {dim} ones (every indicator positive) to observation.state, after "
                        "the robot's state; the saved pre-processor passes them through")
    supports_condition_guidance = True  # over features.condition_dim > 0 (module docstring)

    def __init__(self, net: PeftModel, tokenizer: Any, spec: AdapterSpec,
                 features: DatasetFeatures, options: dict[str, Any], owns_base: bool):
        super().__init__(spec, features, options)
        self.net: PeftModel | PI0Policy = net  # the PeftModel; the plain policy once merged
        self.tokenizer = tokenizer
        self.owns_base = owns_base  # base weights saved with the adapter (not a user checkpoint)

    @classmethod
    def contract_features(cls) -> DatasetFeatures:
        """Two cameras of different sizes (pi0 resizes with padding) and a prompt."""
        return DatasetFeatures(
            action_dim=21, state_dim=24,
            image_shapes={"observation.images.head": (3, 16, 16),
                          "observation.images.left_wrist": (3, 12, 20)},
            tasks=["insert the pen into the holder"],
        )

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def build(cls, features: DatasetFeatures, options: dict[str, Any] | None = None) -> Pi0Adapter:
        """options: preset ("full" | "tiny"), checkpoint (a LeRobot pi0 directory: config.json +
        model.safetensors), tokenizer (a local tokenizer directory), pi0 (PI0Config field
        overrides), image_keys (at most three, in pi0's view order), lora (r, alpha, dropout,
        target_modules, modules_to_save), bf16_autocast, gradient_checkpointing, mask_padding."""
        check_lerobot_version()
        options = dict(options or {})
        unknown = sorted(set(options) - set(OPTION_KEYS))
        if unknown:
            raise AdapterError(f"unknown pi0 options {unknown}; allowed: {list(OPTION_KEYS)}")
        preset = options.get("preset", "full")
        if preset not in PRESETS:
            raise AdapterError(f"unknown pi0 preset {preset!r}; known: {sorted(PRESETS)}")
        checkpoint = _existing_dir(options.get("checkpoint"), "checkpoint")
        tokenizer_dir = _existing_dir(options.get("tokenizer"), "tokenizer")
        overrides = dict(options.get("pi0") or {})
        lora = {**LORA_DEFAULTS, **(options.get("lora") or {})}
        bad_lora = sorted(set(lora) - set(LORA_DEFAULTS))
        if bad_lora:
            raise AdapterError(
                f"unknown pi0 lora options {bad_lora}; allowed: {sorted(LORA_DEFAULTS)}"
            )
        image_keys = _camera_keys(features, options.get("image_keys"))

        tokenizer = load_tokenizer(tokenizer_dir) if tokenizer_dir else None
        if tokenizer is not None and preset in SIZED_PRESETS and checkpoint is None:
            # a tiny model's embedding table grows to the tokenizer it is given
            vocab = max(SizedPI0Config.vocab_size, len(tokenizer))
            overrides["vocab_size"] = max(overrides.get("vocab_size", vocab), vocab)

        # the condition's indicators join the state (the module docstring)
        state_width = features.state_dim + features.condition_dim
        input_features = {STATE: PolicyFeature(FeatureType.STATE, (state_width,))}
        for key in image_keys:
            input_features[key] = PolicyFeature(FeatureType.VISUAL,
                                                tuple(features.image_shapes[key]))
        action = PolicyFeature(FeatureType.ACTION, (features.action_dim,))
        fields = {
            "input_features": input_features,
            "output_features": {"action": action},
            "device": "cpu",
            "gradient_checkpointing": bool(options.get("gradient_checkpointing", False)),
            **{k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()},
        }
        if checkpoint is None:
            if preset not in SIZED_PRESETS:
                log.warning("pi0 preset %r without a checkpoint: LoRA on a random-init model; "
                            "pass checkpoint=<a LeRobot pi0 directory> to fine-tune one", preset)
            config_cls = SizedPI0Config if preset in SIZED_PRESETS else PI0Config
            config = _make_config(config_cls, {**PRESETS[preset], **fields})
        else:
            config = _make_config(read_pi0_config(checkpoint), {**fields,
                                                                 "pretrained_path": checkpoint})
        _check_fits(config, features)
        if tokenizer is None and isinstance(config, SizedPI0Config):
            tokenizer = char_tokenizer()  # a sized test model without a tokenizer of its own
        if tokenizer is not None and len(tokenizer) > _vocab_size(config):
            raise AdapterError(
                f"the tokenizer in {tokenizer_dir} has {len(tokenizer)} tokens but the pi0 "
                f"model embeds only {_vocab_size(config)}; give the checkpoint's own tokenizer"
            )

        policy = policy_class_for(config)(config)
        if checkpoint is not None:
            load_lerobot_weights(policy, checkpoint)
            policy.name_or_path = str(checkpoint)  # peft's base_model_name_or_path, as LeRobot's
        net = get_peft_model(policy, _lora_config(lora))

        spec = AdapterSpec(
            action_dim=features.action_dim,
            state_dim=features.state_dim,
            horizon=config.chunk_size,
            n_action_steps=config.n_action_steps,
            n_obs_steps=1,
            image_keys=image_keys,
            use_language=True,
            normalization={STATE: config.normalization_mapping["STATE"].value.lower(),
                           "action": config.normalization_mapping["ACTION"].value.lower()},
        )
        saved = {
            "preset": preset,
            "checkpoint": str(checkpoint) if checkpoint else None,
            "tokenizer": str(tokenizer_dir) if tokenizer_dir else None,
            "pi0": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
            "image_keys": list(image_keys),
            "lora": {k: list(v) if isinstance(v, tuple) else v for k, v in lora.items()},
            "bf16_autocast": bool(options.get("bf16_autocast", False)),
            "gradient_checkpointing": fields["gradient_checkpointing"],
            "mask_padding": bool(options.get("mask_padding", False)),
        }
        return cls(net, tokenizer, spec, features, saved, owns_base=checkpoint is None)

    @property
    def policy(self) -> PI0Policy:
        """LeRobot's policy (with LoRA layers injected until `merge_lora`)."""
        return self.net.get_base_model() if isinstance(self.net, PeftModel) else self.net

    # ---- batches ------------------------------------------------------------------------
    def _language(self, batch: dict[str, Any], device: torch.device):
        if OBS_LANGUAGE_TOKENS in batch:
            return (batch[OBS_LANGUAGE_TOKENS].to(device),
                    batch[OBS_LANGUAGE_ATTENTION_MASK].to(device).bool())
        if self.tokenizer is None:
            raise AdapterError(
                "pi0 needs the task prompt as tokens: pass the option tokenizer=<a local "
                "directory holding the checkpoint's tokenizer (as AutoTokenizer.save_pretrained "
                "writes it)>"
                f", or put {OBS_LANGUAGE_TOKENS!r} and {OBS_LANGUAGE_ATTENTION_MASK!r} in the batch"
            )
        # as LeRobot's pi0 pre-processor: Pi0NewLineProcessor, then TokenizerProcessorStep
        texts = [t if t.endswith("\n") else f"{t}\n" for t in batch["task"]]
        encoded = self.tokenizer(texts, max_length=self.policy.config.tokenizer_max_length,
                                 truncation=True, padding="max_length", padding_side="right",
                                 return_tensors="pt")
        return encoded["input_ids"].to(device), encoded["attention_mask"].to(device).bool()

    def _lerobot_batch(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Our convention ([B, n_obs, ...] observations) -> PI0Policy's ([B, ...], tokens)."""
        device = next(self.policy.parameters()).device
        state = _last_step(batch[STATE], 3).to(device)
        out: dict[str, Any] = {STATE: append_condition(state, batch, self.features.condition_dim)}
        for key in self.spec.image_keys:
            if key in batch:  # pi0 pads a missing camera with a masked -1 image
                out[key] = _last_step(batch[key], 5).to(device)
        out[OBS_LANGUAGE_TOKENS], out[OBS_LANGUAGE_ATTENTION_MASK] = self._language(batch, device)
        if "action" in batch:
            out["action"] = batch["action"].to(device)
        return out

    def _autocast(self):
        device_type = next(self.policy.parameters()).device.type
        return torch.autocast(device_type, dtype=torch.bfloat16,
                              enabled=self.options["bf16_autocast"])

    # ---- the contract -------------------------------------------------------------------
    def per_element_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        """LeRobot's velocity MSE per element, read by the pi0 recorder of
        policies/lerobot_generic/recorders.py."""
        with self._autocast():
            return PI0_LOSS.compute(self.policy, self._lerobot_batch(batch)).float()

    def loss_mask(self, batch: dict[str, Any]) -> torch.Tensor | None:
        """None (LeRobot's pi0 averages padded steps too) unless the option mask_padding is set."""
        if not self.options["mask_padding"]:
            return None
        return (~batch["action_is_pad"]).unsqueeze(-1).expand(-1, -1, self.spec.action_dim).float()

    def native_loss(self, batch: dict[str, Any]) -> torch.Tensor:
        mask = self.loss_mask(batch)
        if mask is None:
            with self._autocast():
                loss, _ = self.policy.forward(self._lerobot_batch(batch))
            return loss.float()
        # LeRobot's pi0 has no padding mask: its element loss, averaged over the unpadded steps
        elements = self.per_element_loss(batch)
        mask = mask.to(elements.device)
        return (elements * mask).sum() / mask.sum().clamp(min=1)

    @torch.no_grad()
    def sample_actions(self, obs: dict[str, Any]) -> torch.Tensor:
        policy = self.policy
        was_training = policy.training
        policy.reset()
        try:
            with self._autocast():
                actions = policy.predict_action_chunk(self._lerobot_batch(obs))
        finally:
            policy.train(was_training)  # predict_action_chunk switches to eval mode
        return actions[:, : self.spec.n_action_steps].float()

    @torch.no_grad()
    def guided_sample_actions(self, obs: dict[str, Any], weight: float) -> torch.Tensor:
        """`sample_actions` with classifier-free guidance over obs["condition"] (the module
        docstring): LeRobot's `predict_action_chunk` as it is, its model's `denoise_step`
        returning (1 - weight) v(condition 0) + weight v(condition) at every Euler step, both
        from the same prefix KV cache (`denoise_step` clones it per call). The noise is drawn as
        in `sample_actions`; weight 1 is `sample_actions` itself."""
        weight = float(weight)
        if weight == 1.0:
            return self.sample_actions(obs)
        width = self.features.condition_dim
        if not width:
            raise AdapterError(
                f"this pi0 was built without a condition (condition_dim 0): no classifier-free "
                f"guidance (condition_guidance {weight}); set condition_guidance=1")
        model = self.policy.model
        conditioned = model.denoise_step  # the bound method (LeRobot's, or a subclass's)
        first = self.features.state_dim  # the condition's dims of the padded state

        def guided(state, prefix_pad_masks, past_key_values, x_t, timestep):
            unconditioned = state.clone()
            unconditioned[:, first: first + width] = 0
            v_cond = conditioned(state, prefix_pad_masks, past_key_values, x_t, timestep)
            v_uncond = conditioned(unconditioned, prefix_pad_masks, past_key_values, x_t, timestep)
            return (1.0 - weight) * v_uncond + weight * v_cond

        model.denoise_step = guided  # the instance's, for this call (sample_actions' lambda)
        try:
            return self.sample_actions(obs)
        finally:
            del model.denoise_step  # back to the class's method

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        """The LoRA matrices and the modules named in lora.modules_to_save, nothing else."""
        self._require_unmerged("train")
        return [p for p in self.net.parameters() if p.requires_grad]

    def default_optimizer(self) -> dict[str, Any]:
        return dict(OPTIMIZER)

    def reset(self) -> None:
        self.policy.reset()

    # ---- deployment ---------------------------------------------------------------------
    def merge_lora(self) -> PI0Policy:
        """Fold the LoRA weights into the base (in place) and return the plain LeRobot policy,
        ready for its own `save_pretrained` / `select_action`. The adapter keeps sampling with
        the merged weights, but can no longer be trained or saved in peft format."""
        if isinstance(self.net, PeftModel):
            self.net = self.net.merge_and_unload()
        return self.net

    def _require_unmerged(self, what: str) -> None:
        if not isinstance(self.net, PeftModel):
            raise AdapterError(
                f"cannot {what} a pi0 adapter after merge_lora(); save the merged policy with "
                "its own save_pretrained, or reload the adapter with Pi0Adapter.from_pretrained"
            )

    # ---- persistence: a LeRobot checkpoint (module docstring) ---------------------------
    def save_pretrained(self, directory: str | Path) -> None:
        """peft's adapter_model.safetensors + adapter_config.json, tokenizer/ (when one is
        configured), LeRobot's config.json (+ model.safetensors and base/ for a base that no
        checkpoint holds) and hvd_adapter.json (the module docstring)."""
        self._require_unmerged("save")
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        options = dict(self.options)
        if self.owns_base:
            self._save_base(directory / BASE_DIR)
            options["checkpoint"] = BASE_DIR
            self.net.peft_config["default"].base_model_name_or_path = str(
                (directory / BASE_DIR).resolve()
            )
        if options["tokenizer"] is not None:
            self.tokenizer.save_pretrained(directory / TOKENIZER_DIR)
            options["tokenizer"] = TOKENIZER_DIR
        self.net.save_pretrained(str(directory))
        if self.owns_base:  # a plain LeRobot checkpoint: the LoRA merged into a copy
            merged = copy.deepcopy(self.net).merge_and_unload()
            save_lerobot_checkpoint(self, merged, directory, options)
        else:  # LeRobot's PEFT layout over the base checkpoint
            config = copy.copy(self.policy.config)
            config.use_peft = True
            save_lerobot_checkpoint(self, _ConfigOnly(config), directory, options, weights=False)

    def lerobot_processors(self, dataset_stats):
        """LeRobot's pi0 processors with this adapter's tokenizer: the sized model's by object
        (a LeRobot user passes it back), the released one's by the name LeRobot's pi0 gives."""
        stats = condition_stats(dataset_stats, self.features.condition_dim)
        processors = pi0_processors(self.policy.config, stats, self.tokenizer)
        if not isinstance(self.policy.config, SizedPI0Config):
            for step in processors[0].steps:
                if isinstance(step, TokenizerProcessorStep):
                    step.tokenizer, step.tokenizer_name = None, PALIGEMMA_TOKENIZER
        return processors

    def _save_base(self, directory: Path) -> None:
        """The frozen base weights, without LoRA, as LeRobot's `PI0Policy.save_pretrained` would."""
        directory.mkdir(parents=True, exist_ok=True)
        self.policy.config._save_pretrained(directory)
        state = {}
        for key, value in self.policy.state_dict().items():
            if "lora_" in key or ".modules_to_save." in key:
                continue
            key = key.replace(".base_layer.", ".").replace(".original_module.", ".")
            state[key] = value.detach().contiguous()
        save_file(state, str(directory / LEROBOT_WEIGHTS))

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> Pi0Adapter:
        directory = Path(directory)
        config = read_adapter_config(directory)
        if config["adapter"] != cls.name:
            raise AdapterError(
                f"{directory} holds a {config['adapter']!r} checkpoint, not 'pi0'; "
                f"load it with --policy {config['adapter']}"
            )
        options = dict(config["options"])
        owns_base = options.get("checkpoint") == BASE_DIR
        for key in ("checkpoint", "tokenizer"):
            if options.get(key) is not None and not Path(options[key]).is_absolute():
                options[key] = str(directory / options[key])
        adapter = cls.build(DatasetFeatures.from_dict(config["features"]), options)
        if owns_base:
            adapter.owns_base = True
            adapter.options["checkpoint"] = None
        weights = directory / PEFT_WEIGHTS
        if not weights.is_file():
            raise AdapterError(f"{directory} lacks {PEFT_WEIGHTS}: not a pi0 adapter checkpoint")
        expected = {k for k in adapter.net.state_dict() if _is_adapter_key(k)}
        result = set_peft_model_state_dict(adapter.net, load_file(str(weights)))
        missing = sorted(k for k in result.missing_keys if k in expected)
        if missing or result.unexpected_keys:
            raise AdapterError(
                f"{weights} does not fit the LoRA its config describes (missing {missing[:5]}, "
                f"unexpected {sorted(result.unexpected_keys)[:5]}); was it written by another "
                "version?"
            )
        return adapter


# ---- helpers of build -----------------------------------------------------------------------
def _existing_dir(path: str | None, what: str) -> Path | None:
    if path is None:
        return None
    resolved = Path(path).expanduser().resolve()
    if not resolved.is_dir():
        raise AdapterError(f"pi0 option {what}={path!r}: no such local directory")
    return resolved


def _camera_keys(features: DatasetFeatures, chosen: list[str] | None) -> tuple[str, ...]:
    """At most three views, in the paper's order: head, left wrist, right wrist, then the rest."""
    available = features.image_shapes
    if chosen is not None:
        missing = [k for k in chosen if k not in available]
        if missing:
            raise AdapterError(
                f"pi0: images {missing} are not in the dataset ({sorted(available)})"
            )
        keys = list(chosen)
    else:
        rank = {f"{IMAGE_PREFIX}{name}": i for i, name in enumerate(CAMERA_ORDER)}
        keys = sorted(available, key=lambda k: (rank.get(k, len(rank)), k))
    if not keys:
        raise AdapterError(
            "pi0 needs at least one camera (observation.images.*); the dataset has none"
        )
    if len(keys) > MAX_CAMERAS:
        raise AdapterError(
            f"pi0 takes at most {MAX_CAMERAS} views, the dataset has {keys}; choose them with the "
            "option image_keys"
        )
    return tuple(keys)


def _make_config(base: type[PI0Config] | PI0Config, fields: dict[str, Any]) -> PI0Config:
    try:
        if isinstance(base, type):
            return base(**fields)
        return dataclasses.replace(base, **fields)
    except (TypeError, ValueError) as err:
        raise AdapterError(f"pi0: invalid PI0Config fields ({err}); see the option 'pi0'") from err


def _check_fits(config: PI0Config, features: DatasetFeatures) -> None:
    """The state (with the condition's dims after it, the module docstring) and the action fit
    pi0's padded widths."""
    state = features.state_dim + features.condition_dim
    for what, dim, cap in (("state", state, config.max_state_dim),
                           ("action", features.action_dim, config.max_action_dim)):
        if dim > cap:
            has = f"{dim} dims" if what == "action" or not features.condition_dim else \
                f"{features.state_dim} dims + {features.condition_dim} condition dims = {dim}"
            raise AdapterError(
                f"pi0 pads the {what} to max_{what}_dim={cap}, but the dataset's {what} has {has}; "
                f"a checkpoint fixes this size (its {what} projection), a fresh model takes "
                f"pi0={{'max_{what}_dim': {dim}}}"
            )


def _vocab_size(config: PI0Config) -> int:
    return config.vocab_size if isinstance(config, SizedPI0Config) else 257152


def _lora_config(lora: dict[str, Any]) -> LoraConfig:
    return LoraConfig(
        r=lora["r"],
        lora_alpha=lora["alpha"],
        lora_dropout=lora["dropout"],
        target_modules=lora["target_modules"],
        modules_to_save=list(lora["modules_to_save"]) or None,
        bias="none",
    )


def _is_adapter_key(key: str) -> bool:
    return "lora_" in key or ".modules_to_save." in key


def _last_step(x: torch.Tensor, ndim: int) -> torch.Tensor:
    """The newest observation of a [B, n_obs, ...] history (pi0 sees one step)."""
    return x[:, -1] if x.ndim == ndim else x


def read_pi0_config(directory: Path) -> PI0Config:
    """A LeRobot pi0 checkpoint's config.json, as its own PI0Config (or SizedPI0Config)."""
    if not (directory / CONFIG_NAME).is_file():
        raise AdapterError(f"{directory} is not a LeRobot checkpoint: {CONFIG_NAME} is missing")
    config = PreTrainedConfig.from_pretrained(directory)
    if not isinstance(config, PI0Config):
        raise AdapterError(f"{directory} holds a LeRobot {config.type!r} policy, not pi0")
    return config


def load_lerobot_weights(policy: PI0Policy, directory: Path) -> None:
    """Load model.safetensors the way `PI0Policy.from_pretrained` does (its key fixes and the
    "model." prefix), but fail loudly where LeRobot only prints a warning."""
    weights = directory / LEROBOT_WEIGHTS
    if not weights.is_file():
        raise AdapterError(f"{directory} is not a LeRobot checkpoint: {LEROBOT_WEIGHTS} is missing")
    state = policy._fix_pytorch_state_dict_keys(load_file(str(weights)), policy.config)
    state = {k if k.startswith("model.") else f"model.{k}": v for k, v in state.items()}
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatches
        raise AdapterError(f"{weights} does not fit its config.json: {err}") from err
    missing = [k for k in missing if k not in UNUSED_KEYS]
    if missing or unexpected:
        raise AdapterError(
            f"{weights} does not fit the pi0 its config.json describes (missing "
            f"{sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]})"
        )


# ---- language -------------------------------------------------------------------------------
def load_tokenizer(directory: Path):
    """The checkpoint's tokenizer from a local directory; never the hub."""
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(str(directory), local_files_only=True)
    except (OSError, ValueError) as err:
        raise AdapterError(
            f"cannot load a tokenizer from {directory} ({err}); it must hold tokenizer.json or the "
            "files AutoTokenizer.save_pretrained writes"
        ) from err
