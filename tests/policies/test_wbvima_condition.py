"""WB-VIMA's advantage conditioning (features.condition_dim > 0): the condition embedded into
the observation feature every part's head reads, classifier-free guidance at every DDIM step of
every part, its checkpoint, and an unconditioned build left exactly as it was
(policies/wbvima/adapter.py and model.py module docstrings)."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import pytest
import torch

from hvd_adapters.adapter import CONFIG_NAME, AdapterError, example_batch
from hvd_adapters.objectives import policy_loss
from hvd_policies.wbvima.adapter import WBVIMAAdapter

C = 3
PLAIN = WBVIMAAdapter.contract_features()
FEATURES = dataclasses.replace(PLAIN, condition_dim=C)
BASE, TORSO = list(range(0, 3)), list(range(3, 7))
# sha256 of the tiny unconditioned build's state_dict (torch.manual_seed(0), contract features),
# recorded before the condition input existed (stable across runs); see state_dict_digest
UNCONDITIONED_TINY_DIGEST = "c198c703fac01ec5aeecde1948599373c4bd55e57856b6ee50561ef7b628f889"


def built(features=FEATURES, seed=0, **options) -> WBVIMAAdapter:
    torch.manual_seed(seed)
    return WBVIMAAdapter.build(features, {"preset": "tiny", **options}).eval()


def with_condition(batch, value: float):
    return {**batch, "condition": torch.full_like(batch["condition"], value)}


def draw(fn, *args, seed=1):
    torch.manual_seed(seed)
    return fn(*args)


def state_dict_digest(adapter) -> str:
    digest = hashlib.sha256()
    for key, value in adapter.state_dict().items():
        digest.update(key.encode())
        digest.update(str(tuple(value.shape)).encode())
        digest.update(value.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


def test_wbvima_declares_guidance_and_per_part_factors():
    assert WBVIMAAdapter.supports_condition_guidance and WBVIMAAdapter.factorises_by_part
    adapter = built()
    assert adapter.model.condition_embed.weight.shape == (adapter.model.config.n_embd, C)
    assert adapter.model.condition_embed.bias is None


def test_per_element_loss_reads_the_condition_and_unit_weights_give_the_native_loss():
    adapter = built()
    batch = example_batch(adapter.spec, FEATURES, 4)
    assert batch["condition"].shape == (4, C)
    loss = draw(adapter.per_element_loss, batch)
    assert loss.shape == (4, adapter.spec.horizon, 21) and torch.isfinite(loss).all()
    assert torch.equal(draw(adapter.per_element_loss, batch), loss)  # same draws, same loss
    positive = draw(adapter.per_element_loss, with_condition(batch, 1.0))
    assert not torch.equal(positive, draw(adapter.per_element_loss, with_condition(batch, -1.0)))
    for options in ({}, {"mask_loss_for_padding": True}):
        adapter = built(**options)
        elements = draw(adapter.per_element_loss, batch)
        reduced, _, _ = policy_loss(elements, torch.ones_like(elements),
                                    torch.zeros(4, dtype=torch.bool), beta=0.0,
                                    element_mask=adapter.loss_mask(batch))
        native = draw(adapter.native_loss, batch)
        assert native.item() == pytest.approx(reduced.item(), rel=1e-6)


def test_the_condition_trains_its_embedding():
    adapter = built()
    loss = adapter.native_loss(example_batch(adapter.spec, FEATURES, 4))
    (grad,) = torch.autograd.grad(loss, [adapter.model.condition_embed.weight])
    assert torch.count_nonzero(grad) > 0


def test_a_missing_or_misshapen_condition_is_named():
    adapter = built()
    batch = example_batch(adapter.spec, FEATURES, 2)
    with pytest.raises(AdapterError, match="condition_dim 3"):
        adapter.per_element_loss({k: v for k, v in batch.items() if k != "condition"})
    with pytest.raises(AdapterError, match=r"\[2, 3\]"):
        adapter.sample_actions({**batch, "condition": torch.ones(2, 4)})


def test_condition_zero_is_the_unconditional_feature():
    adapter = built()
    obs = example_batch(adapter.spec, FEATURES, 2, with_actions=False)
    feature = adapter._encode(obs)
    zero = adapter.model.condition_feature(feature, torch.zeros(2, C))
    assert torch.equal(zero, feature)
    assert not torch.equal(adapter.model.condition_feature(feature, obs["condition"] + 1), feature)


def test_the_condition_steers_samples_and_guidance_one_is_the_sample():
    adapter = built()
    obs = example_batch(adapter.spec, FEATURES, 3, with_actions=False)
    positive, negative = with_condition(obs, 1.0), with_condition(obs, -1.0)
    chunk = draw(adapter.sample_actions, positive)
    assert chunk.shape == (3, adapter.spec.n_action_steps, 21) and torch.isfinite(chunk).all()
    assert not torch.equal(chunk, draw(adapter.sample_actions, negative))
    for given in (positive, obs):
        assert torch.equal(draw(adapter.guided_sample_actions, given, 1.0),
                           draw(adapter.sample_actions, given))
    guided = draw(adapter.guided_sample_actions, positive, 2.0)
    assert guided.shape == chunk.shape and torch.isfinite(guided).all()
    assert not torch.equal(guided, chunk)
    # weight 0: the unconditional sample, i.e. condition 0 everywhere
    assert torch.allclose(draw(adapter.guided_sample_actions, positive, 0.0),
                          draw(adapter.sample_actions, with_condition(obs, 0.0)), atol=1e-5)


def test_guided_later_parts_are_conditioned_on_the_guided_earlier_parts_in_both_branches():
    adapter = built()
    seen: dict[str, torch.Tensor] = {}
    adapter.model.heads["arms"].register_forward_pre_hook(
        lambda _m, args: seen.__setitem__("cond", args[2])
    )
    obs = with_condition(example_batch(adapter.spec, FEATURES, 2, with_actions=False), 1.0)
    feature = adapter._encode(obs)
    torch.manual_seed(2)
    full = adapter.model.sample(feature, obs["condition"], 3.0)  # [B, horizon, 21]
    earlier = torch.cat([full[..., BASE].flatten(1), full[..., TORSO].flatten(1)], dim=-1)
    e = adapter.model.config.n_embd
    unconditional, conditional = seen["cond"].chunk(2)
    assert torch.equal(unconditional[:, e:], earlier) and torch.equal(conditional[:, e:], earlier)
    assert torch.equal(unconditional[:, :e], feature)
    assert torch.equal(conditional[:, :e],
                       adapter.model.condition_feature(feature, obs["condition"]))


def test_guidance_in_training_mode_draws_as_sample_actions():
    adapter = built().train()  # dropout and a fresh random point subset each call
    obs = example_batch(adapter.spec, FEATURES, 2, with_actions=False)
    assert torch.equal(draw(adapter.guided_sample_actions, obs, 1.0),
                       draw(adapter.sample_actions, obs))
    assert torch.isfinite(draw(adapter.guided_sample_actions, obs, 3.0)).all()


def test_condition_dim_round_trips_through_the_checkpoint(tmp_path):
    adapter = built()
    adapter.save_pretrained(tmp_path / "run")
    config = json.loads((tmp_path / "run" / CONFIG_NAME).read_text())
    assert config["features"]["condition_dim"] == C
    loaded = WBVIMAAdapter.from_pretrained(tmp_path / "run").eval()
    assert loaded.features.condition_dim == C
    obs = with_condition(example_batch(adapter.spec, FEATURES, 2, with_actions=False), 1.0)
    assert torch.equal(draw(loaded.sample_actions, obs), draw(adapter.sample_actions, obs))
    assert torch.equal(draw(loaded.guided_sample_actions, obs, 2.0),
                       draw(adapter.guided_sample_actions, obs, 2.0))


def test_an_unconditioned_wbvima_is_unchanged():
    adapter = built(PLAIN)
    assert adapter.model.condition_embed is None
    assert state_dict_digest(adapter) == UNCONDITIONED_TINY_DIGEST
    # a conditioned build draws the same weights first, then its embedding
    conditioned = built().state_dict()
    assert list(conditioned) == [*adapter.state_dict(), "model.condition_embed.weight"]
    assert all(torch.equal(v, conditioned[k]) for k, v in adapter.state_dict().items())
    obs = example_batch(adapter.spec, PLAIN, 2, with_actions=False)
    assert "condition" not in obs
    native = draw(lambda: adapter.model.sample(adapter._encode(obs))[:, :2])
    assert torch.equal(draw(adapter.sample_actions, obs), native)
    assert torch.equal(draw(adapter.guided_sample_actions, obs, 1.0), native)
    with pytest.raises(AdapterError, match="condition_dim 0"):
        adapter.guided_sample_actions(obs, 2.0)
    with pytest.raises(ValueError, match="without a condition"):
        adapter.model.part_errors(adapter._encode(obs), torch.zeros(2, 4, 21), torch.ones(2, C))
