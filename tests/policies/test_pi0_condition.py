"""Advantage conditioning of the pi0 adapter: the condition as state dims, classifier-free
guidance over the flow integration, save/load, and LeRobot's own loading of the checkpoint."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing here may reach the hub

import dataclasses

import pytest
import torch

from hvd_adapters.adapter import AdapterError, example_batch
from hvd_adapters.objectives import policy_loss
from hvd_policies.pi0.adapter import Pi0Adapter
from hvd_policies.pi0.model import SizedPI0Policy

BASE = Pi0Adapter.contract_features()
C = 2
FEATURES = dataclasses.replace(BASE, condition_dim=C)
TINY = {"preset": "tiny"}


def _train_a_step(adapter: Pi0Adapter) -> None:
    """One optimiser step, so that LoRA's B matrices (zero at init) are no longer zero."""
    optimiser = torch.optim.SGD(adapter.trainable_parameters(), lr=0.5)
    adapter.per_element_loss(example_batch(adapter.spec, FEATURES, 4, seed=0)).mean().backward()
    optimiser.step()
    adapter.zero_grad(set_to_none=True)


@pytest.fixture(scope="module")
def adapter() -> Pi0Adapter:
    torch.manual_seed(0)
    built = Pi0Adapter.build(FEATURES, TINY)
    _train_a_step(built)
    built.eval()
    return built


def _obs(adapter: Pi0Adapter, value: float | None = 1.0, batch_size: int = 2) -> dict:
    obs = example_batch(adapter.spec, FEATURES, batch_size, seed=3, with_actions=False)
    del obs["condition"]  # example_batch's random indicators
    if value is not None:
        obs["condition"] = torch.full((batch_size, C), value)
    return obs


def _sample(adapter: Pi0Adapter, obs: dict, weight: float | None = None, seed: int = 5):
    torch.manual_seed(seed)
    if weight is None:
        return adapter.sample_actions(obs)
    return adapter.guided_sample_actions(obs, weight)


def test_the_condition_occupies_state_dims_after_the_state(adapter):
    config = adapter.policy.config
    assert tuple(config.input_features["observation.state"].shape) == (BASE.state_dim + C,)
    assert adapter.spec.state_dim == BASE.state_dim  # the core still feeds the real state
    assert adapter.supports_condition_guidance and not adapter.factorises_by_part
    obs = _obs(adapter, -1.0)
    state = adapter._lerobot_batch(obs)["observation.state"]
    assert state.shape == (2, BASE.state_dim + C)
    assert torch.equal(state[:, : BASE.state_dim], obs["observation.state"][:, -1])
    assert torch.equal(state[:, BASE.state_dim:], torch.full((2, C), -1.0))


def test_per_element_loss_with_a_condition_and_unit_weights_reproduce_native_loss(adapter):
    adapter.train()
    batch = example_batch(adapter.spec, FEATURES, 4, seed=1)
    assert batch["condition"].shape == (4, C)
    torch.manual_seed(123)
    elements = adapter.per_element_loss(batch)
    assert elements.shape == (4, adapter.spec.horizon, BASE.action_dim)
    assert torch.isfinite(elements).all()
    reduced, _, _ = policy_loss(elements, torch.ones_like(elements),
                                torch.zeros(4, dtype=torch.bool), beta=0.0,
                                element_mask=adapter.loss_mask(batch))
    torch.manual_seed(123)
    native = adapter.native_loss(batch)
    adapter.eval()
    assert reduced.item() == pytest.approx(native.item(), rel=1e-6, abs=1e-6)


def test_the_condition_changes_the_samples(adapter):
    positive, negative = _sample(adapter, _obs(adapter, 1.0)), _sample(adapter, _obs(adapter, -1.0))
    assert positive.shape == (2, adapter.spec.n_action_steps, BASE.action_dim)
    assert not torch.allclose(positive, negative)


def test_guidance_weight_one_is_sample_actions_exactly_and_two_differs(adapter):
    obs = _obs(adapter, 1.0)
    plain = _sample(adapter, obs)
    assert torch.equal(_sample(adapter, obs, weight=1.0), plain)
    guided = _sample(adapter, obs, weight=2.0)
    assert torch.isfinite(guided).all() and not torch.allclose(guided, plain)
    # weight 0 is the unconditional sample: the condition's dims zeroed, as padding
    assert torch.allclose(_sample(adapter, obs, weight=0.0), _sample(adapter, _obs(adapter, 0.0)),
                          atol=1e-6)
    # the guided path leaves the model as it found it
    assert "denoise_step" not in vars(adapter.policy.model)
    assert torch.equal(_sample(adapter, obs), plain)


def test_a_missing_or_misshapen_condition_is_refused(adapter):
    with pytest.raises(AdapterError, match="must carry 'condition'"):
        adapter.sample_actions(_obs(adapter, None))
    obs = _obs(adapter)
    obs["condition"] = torch.ones(2, C + 1)
    with pytest.raises(AdapterError, match="has shape"):
        adapter.sample_actions(obs)


def test_unconditioned_pi0_has_no_condition_dims_and_refuses_guidance():
    torch.manual_seed(0)
    plain = Pi0Adapter.build(BASE, TINY)
    torch.manual_seed(0)
    conditioned = Pi0Adapter.build(FEATURES, TINY)
    assert tuple(plain.policy.config.input_features["observation.state"].shape) == \
        (BASE.state_dim,)
    # the same network (the state is padded to max_state_dim either way): same parameters
    for (name, a), (other, b) in zip(plain.state_dict().items(),
                                     conditioned.state_dict().items(), strict=True):
        assert name == other and torch.equal(a, b)
    obs = example_batch(plain.spec, BASE, 2, seed=3, with_actions=False)
    assert "condition" not in obs
    assert torch.equal(_sample(plain, obs, weight=1.0), _sample(plain, obs))
    with pytest.raises(AdapterError, match="condition_dim 0"):
        plain.guided_sample_actions(obs, 2.0)


def test_state_and_condition_must_fit_max_state_dim():
    wide = dataclasses.replace(FEATURES, state_dim=31)
    with pytest.raises(AdapterError, match="31 dims \\+ 2 condition dims = 33"):
        Pi0Adapter.build(wide, TINY)
    Pi0Adapter.build(dataclasses.replace(FEATURES, state_dim=30), TINY)  # 30 + 2 = 32 fits


def test_save_load_keeps_condition_dim_and_the_conditioned_samples(adapter, tmp_path):
    adapter.save_pretrained(tmp_path / "ckpt")
    restored = Pi0Adapter.from_pretrained(tmp_path / "ckpt")
    restored.eval()
    assert restored.features.condition_dim == C
    for value in (1.0, -1.0):
        obs = _obs(adapter, value)
        assert torch.equal(_sample(adapter, obs), _sample(restored, obs))
    obs = _obs(adapter, 1.0)
    assert torch.equal(_sample(adapter, obs, weight=2.0), _sample(restored, obs, weight=2.0))
    # LeRobot's own loading of the folder (the LoRA merged) acts on [state, indicators]
    merged = SizedPI0Policy.from_pretrained(tmp_path / "ckpt")
    torch.manual_seed(5)
    theirs = merged.predict_action_chunk(restored._lerobot_batch(obs))
    assert torch.allclose(_sample(adapter, obs), theirs[:, : adapter.spec.n_action_steps],
                          atol=1e-5)


def test_lerobot_processors_pass_the_condition_dims_as_they_come(adapter):
    from lerobot.processor import NormalizerProcessorStep

    d = BASE.state_dim
    stats = {"observation.state": {"mean": torch.full((d,), 0.5), "std": torch.full((d,), 2.0),
                                   "min": -torch.ones(d), "max": torch.ones(d)},
             "action": {"mean": torch.zeros(21), "std": torch.ones(21),
                        "min": -torch.ones(21), "max": torch.ones(21)}}
    pre, _ = adapter.lerobot_processors(stats)
    norm = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    norm.eps = 1e-6  # as hvd_adapters/checkpoint.py saves it
    state = torch.cat([torch.full((3, d), 2.5), torch.tensor([[1.0, -1.0], [0.0, 1.0],
                                                              [-1.0, 0.0]])], dim=1)
    out = norm._normalize_observation({"observation.state": state}, inverse=False)
    out = out["observation.state"]
    assert torch.equal(out[:, d:], state[:, d:])  # the indicators, exactly
    assert torch.allclose(out[:, :d], torch.full((3, d), 1.0), atol=1e-5)  # (2.5-0.5)/2
