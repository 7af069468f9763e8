"""The pi0 adapter beyond the contract suite: LeRobot checkpoints, LoRA, peft format, language."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing here may reach the hub

import json
from pathlib import Path

import lerobot
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from peft import PeftModel
from safetensors.torch import load_file

from hvd_adapters.adapter import AdapterError, example_batch
from hvd_policies.pi0.adapter import Pi0Adapter
from hvd_policies.pi0.config import PRESETS
from hvd_policies.pi0.model import SizedPI0Config, SizedPI0Policy, UnsupportedLeRobotVersion

FEATURES = Pi0Adapter.contract_features()
EXPERT_ATTENTION = r".*\.gemma_expert\..*\.self_attn\.(q|k|v|o)_proj"
WORDS = ["insert", "the", "pen", "into", "holder", "wipe", "board", "carry", "basket"]


@pytest.fixture(scope="module")
def tokenizer_dir(tmp_path_factory) -> Path:
    """A tiny word-level tokenizer saved the way a checkpoint's tokenizer is."""
    from tokenizers import Tokenizer, pre_tokenizers, processors
    from tokenizers.models import WordLevel
    from transformers import PreTrainedTokenizerFast

    vocab = {tok: i for i, tok in enumerate(["<pad>", "<unk>", "<bos>", *WORDS])}
    model = Tokenizer(WordLevel(vocab, unk_token="<unk>"))
    model.pre_tokenizer = pre_tokenizers.WhitespaceSplit()  # drops pi0's trailing newline
    model.post_processor = processors.TemplateProcessing(single="<bos> $A",
                                                         special_tokens=[("<bos>", 2)])
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=model, pad_token="<pad>",
                                        unk_token="<unk>", bos_token="<bos>")
    directory = tmp_path_factory.mktemp("tokenizer")
    tokenizer.save_pretrained(directory)
    return directory


@pytest.fixture(scope="module")
def lerobot_checkpoint(tmp_path_factory) -> tuple[Path, SizedPI0Policy]:
    """A tiny random-init pi0 written by LeRobot's own `save_pretrained`."""
    torch.manual_seed(1)
    config = SizedPI0Config(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (FEATURES.state_dim,)),
            **{k: PolicyFeature(FeatureType.VISUAL, v) for k, v in FEATURES.image_shapes.items()},
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (FEATURES.action_dim,))},
        device="cpu",
        **PRESETS["tiny"],
    )
    policy = SizedPI0Policy(config)
    directory = tmp_path_factory.mktemp("lerobot_pi0")
    policy.save_pretrained(directory)
    return directory, policy


def _train_a_step(adapter: Pi0Adapter, seed: int = 0) -> None:
    """One optimiser step, so that LoRA's B matrices (zero at init) are no longer zero."""
    optimiser = torch.optim.SGD(adapter.trainable_parameters(), lr=0.5)
    adapter.per_element_loss(example_batch(adapter.spec, FEATURES, 4, seed=seed)).mean().backward()
    optimiser.step()
    adapter.zero_grad(set_to_none=True)


def _actions(adapter: Pi0Adapter, seed: int = 5) -> torch.Tensor:
    torch.manual_seed(seed)
    return adapter.sample_actions(example_batch(adapter.spec, FEATURES, 2, seed=3,
                                                with_actions=False))


def test_lerobot_checkpoint_loads_with_the_same_loss_and_actions(lerobot_checkpoint, tokenizer_dir):
    directory, policy = lerobot_checkpoint
    adapter = Pi0Adapter.build(FEATURES, {"checkpoint": str(directory),
                                          "tokenizer": str(tokenizer_dir)})
    assert isinstance(adapter.policy.config, SizedPI0Config)
    batch = example_batch(adapter.spec, FEATURES, 4, seed=2)
    lerobot_batch = {k: (v[:, -1] if k.startswith("observation.") else v)
                     for k, v in batch.items() if k not in ("task", "task_index", "action_is_pad")}
    tokens = adapter.tokenizer([t + "\n" for t in batch["task"]], max_length=16,
                               padding="max_length", truncation=True, return_tensors="pt")
    lerobot_batch[OBS_LANGUAGE_TOKENS] = tokens["input_ids"]
    lerobot_batch[OBS_LANGUAGE_ATTENTION_MASK] = tokens["attention_mask"].bool()

    torch.manual_seed(11)
    ours = adapter.per_element_loss(batch).mean()
    torch.manual_seed(11)
    theirs, _ = policy.forward(lerobot_batch)
    assert ours.item() == pytest.approx(theirs.item(), abs=1e-6)

    obs = {k: v for k, v in lerobot_batch.items() if k != "action"}
    torch.manual_seed(5)
    ours = adapter.sample_actions({k: v for k, v in batch.items() if k != "action"})
    torch.manual_seed(5)
    theirs = policy.predict_action_chunk(obs)[:, : adapter.spec.n_action_steps]
    assert torch.allclose(ours, theirs, atol=1e-6)


def test_lerobot_checkpoint_with_wrong_weights_fails_loudly(lerobot_checkpoint, tmp_path):
    directory, _ = lerobot_checkpoint
    (tmp_path / "config.json").write_text((directory / "config.json").read_text())
    with pytest.raises(AdapterError, match="model.safetensors is missing"):
        Pi0Adapter.build(FEATURES, {"checkpoint": str(tmp_path)})


def test_default_lora_trains_only_the_expert_attention_and_projections():
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny"})
    names = [n for n, p in adapter.named_parameters() if p.requires_grad]
    assert names and all(".lora_" in n for n in names)
    assert all("gemma_expert" in n or ".model.paligemma_with_expert." not in n for n in names)
    # rank 32 on: 2 expert layers x (q 32->64, k 32->8, v 32->8, o 64->32) and the projections
    # state 32->32, action_in 32->32, action_out 32->32, time_mlp_in 64->32, time_mlp_out 32->32
    expected = 32 * (2 * (96 + 40 + 40 + 96) + 64 + 64 + 64 + 96 + 64)
    assert sum(p.numel() for p in adapter.trainable_parameters()) == expected
    assert {id(p) for p in adapter.trainable_parameters()} == {
        id(p) for p in adapter.parameters() if p.requires_grad}


def test_configured_lora_trains_lora_and_the_named_modules_only():
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny", "lora": {
        "r": 4, "alpha": 8, "target_modules": EXPERT_ATTENTION,
        "modules_to_save": ["action_out_proj"]}})
    names = [n for n, p in adapter.named_parameters() if p.requires_grad]
    assert all(".lora_" in n or ".action_out_proj.modules_to_save." in n for n in names)
    lora = 4 * 2 * (96 + 40 + 40 + 96)
    full = 32 * 32 + 32  # action_out_proj, trained in full
    assert sum(p.numel() for p in adapter.trainable_parameters()) == lora + full


def test_padding_dims_are_excluded_from_the_loss():
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny", "lora": {
        "target_modules": EXPERT_ATTENTION, "modules_to_save": ["action_out_proj"]}})
    assert adapter.policy.config.max_action_dim == 32 > FEATURES.action_dim
    loss = adapter.per_element_loss(example_batch(adapter.spec, FEATURES, 4))
    assert loss.shape[-1] == FEATURES.action_dim
    loss.mean().backward()
    out_proj = adapter.policy.model.action_out_proj.modules_to_save["default"]
    assert torch.count_nonzero(out_proj.weight.grad[FEATURES.action_dim:]) == 0
    assert torch.count_nonzero(out_proj.bias.grad[FEATURES.action_dim:]) == 0
    assert torch.count_nonzero(out_proj.weight.grad[: FEATURES.action_dim]) > 0


def test_mask_padding_drops_padded_steps_from_both_losses():
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny", "mask_padding": True})
    batch = example_batch(adapter.spec, FEATURES, 4)
    mask = adapter.loss_mask(batch)
    assert mask[0, -2:].sum() == 0 and mask[1:].all()
    torch.manual_seed(3)
    elements = adapter.per_element_loss(batch)
    torch.manual_seed(3)
    native = adapter.native_loss(batch)
    assert native.item() == pytest.approx(((elements * mask).sum() / mask.sum()).item(), abs=1e-6)


def test_peft_format_round_trip_after_training(tmp_path):
    torch.manual_seed(0)
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny", "lora": {
        "modules_to_save": ["action_out_proj"], "target_modules": EXPERT_ATTENTION}})
    _train_a_step(adapter)
    adapter.eval()
    adapter.save_pretrained(tmp_path / "ckpt")
    files = {p.name for p in (tmp_path / "ckpt").iterdir()}
    assert {"adapter_model.safetensors", "adapter_config.json", "config.json", "base"} <= files
    # a base no checkpoint holds: the folder is also a plain LeRobot checkpoint, LoRA merged
    merged = SizedPI0Policy.from_pretrained(tmp_path / "ckpt")
    assert not any("lora" in k for k in merged.state_dict())
    saved = load_file(str(tmp_path / "ckpt" / "adapter_model.safetensors"))
    assert saved and all("lora_" in k or ".action_out_proj." in k for k in saved)
    assert json.loads((tmp_path / "ckpt" / "adapter_config.json").read_text())["r"] == 32

    restored = Pi0Adapter.from_pretrained(tmp_path / "ckpt")
    restored.eval()
    assert torch.equal(_actions(adapter), _actions(restored))

    # peft itself reads the same files onto LeRobot's own loading of the saved base
    base = SizedPI0Policy.from_pretrained(tmp_path / "ckpt" / "base")
    peft_policy = PeftModel.from_pretrained(base, tmp_path / "ckpt")
    batch = example_batch(adapter.spec, FEATURES, 2, seed=3, with_actions=False)
    torch.manual_seed(5)
    theirs = peft_policy.get_base_model().predict_action_chunk(restored._lerobot_batch(batch))
    assert torch.allclose(_actions(adapter), theirs[:, : adapter.spec.n_action_steps], atol=1e-6)
    torch.manual_seed(5)
    plain = merged.predict_action_chunk(restored._lerobot_batch(batch))
    assert torch.allclose(_actions(adapter), plain[:, : adapter.spec.n_action_steps], atol=1e-5)


def test_adapter_on_a_checkpoint_references_it_instead_of_copying(lerobot_checkpoint,
                                                                  tokenizer_dir, tmp_path):
    directory, _ = lerobot_checkpoint
    adapter = Pi0Adapter.build(FEATURES, {"checkpoint": str(directory),
                                          "tokenizer": str(tokenizer_dir)})
    _train_a_step(adapter)
    adapter.save_pretrained(tmp_path / "ckpt")
    assert not (tmp_path / "ckpt" / "base").exists()
    assert (tmp_path / "ckpt" / "tokenizer" / "tokenizer.json").is_file()
    peft_config = json.loads((tmp_path / "ckpt" / "adapter_config.json").read_text())
    assert peft_config["base_model_name_or_path"] == str(directory.resolve())
    restored = Pi0Adapter.from_pretrained(tmp_path / "ckpt")
    adapter.eval()
    restored.eval()
    assert torch.equal(_actions(adapter), _actions(restored))


def test_merge_lora_gives_the_same_actions():
    torch.manual_seed(0)
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny"})
    _train_a_step(adapter)
    adapter.eval()
    before = _actions(adapter)
    merged = adapter.merge_lora()
    assert isinstance(merged, SizedPI0Policy)
    assert not any("lora_" in n for n, _ in merged.named_parameters())
    assert torch.allclose(_actions(adapter), before, atol=1e-5)
    with pytest.raises(AdapterError, match="merge_lora"):
        adapter.trainable_parameters()


def test_tokenizer_loads_from_a_local_directory_offline(tokenizer_dir):
    assert os.environ["HF_HUB_OFFLINE"] == "1"
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny", "tokenizer": str(tokenizer_dir)})
    assert len(adapter.tokenizer) == 3 + len(WORDS)
    tokens, mask = adapter._language({"task": ["wipe the board"]}, torch.device("cpu"))
    ids = [2] + [3 + WORDS.index(w) for w in ("wipe", "the", "board")]  # <bos> first
    assert tokens[0].tolist() == ids + [0] * 12  # padded right to tokenizer_max_length
    assert mask[0].tolist() == [True] * 4 + [False] * 12
    adapter.eval()
    obs = example_batch(adapter.spec, FEATURES, 2, with_actions=False)
    torch.manual_seed(0)
    a = adapter.sample_actions({**obs, "task": ["wipe the board"] * 2})
    torch.manual_seed(0)
    b = adapter.sample_actions({**obs, "task": ["carry the basket"] * 2})
    assert not torch.allclose(a, b)  # the prompt conditions the actions


def test_pre_tokenised_language_is_accepted_and_missing_language_explained():
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny"})
    obs = example_batch(adapter.spec, FEATURES, 2, with_actions=False)
    del obs["task"]
    obs[OBS_LANGUAGE_TOKENS] = torch.randint(0, 99, (2, 16))
    obs[OBS_LANGUAGE_ATTENTION_MASK] = torch.ones(2, 16, dtype=torch.bool)
    assert adapter.sample_actions(obs).shape == (2, 4, FEATURES.action_dim)
    adapter.tokenizer = None  # what a full-size model without a tokenizer option has
    with pytest.raises(AdapterError, match="tokenizer="):
        adapter.sample_actions(example_batch(adapter.spec, FEATURES, 2, with_actions=False))


def test_gpu_switches_keep_the_loss_identity():
    adapter = Pi0Adapter.build(FEATURES, {"preset": "tiny", "bf16_autocast": True,
                                          "gradient_checkpointing": True})
    assert adapter.policy.model.gradient_checkpointing_enabled
    batch = example_batch(adapter.spec, FEATURES, 4)
    torch.manual_seed(1)
    elements = adapter.per_element_loss(batch)
    torch.manual_seed(1)
    native = adapter.native_loss(batch)
    assert elements.dtype == torch.float32
    assert native.item() == pytest.approx(elements.mean().item(), abs=1e-6)
    elements.mean().backward()
    assert any(p.grad is not None for p in adapter.trainable_parameters())


def test_unsupported_lerobot_version_is_refused(monkeypatch):
    monkeypatch.setattr(lerobot, "__version__", "0.7.0")
    with pytest.raises(UnsupportedLeRobotVersion, match="lerobot 0.7.0 is installed"):
        Pi0Adapter.build(FEATURES, {"preset": "tiny"})


def test_unknown_options_and_oversized_state_are_refused():
    with pytest.raises(AdapterError, match="unknown pi0 options"):
        Pi0Adapter.build(FEATURES, {"preset": "tiny", "rank": 8})
    with pytest.raises(AdapterError, match="max_state_dim"):
        Pi0Adapter.build(type(FEATURES)(action_dim=21, state_dim=40,
                                        image_shapes=FEATURES.image_shapes), {"preset": "tiny"})
