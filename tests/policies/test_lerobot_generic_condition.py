"""Advantage conditioning of the generic LeRobot adapter: the condition as extra state dims,
the contract's losses with it, save/load, LeRobot's own loading of the checkpoint, and no
classifier-free guidance."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hvd_adapters.adapter import AdapterError, DatasetFeatures, example_batch, get_adapter_class
from hvd_adapters.objectives import policy_loss

STATE = "observation.state"
ENV_STATE = "observation.environment_state"
BASE = DatasetFeatures(action_dim=21, state_dim=24, tasks=["reach"])
C = 2
FEATURES = dataclasses.replace(BASE, condition_dim=C)
TINY = {"preset": "tiny"}
TYPES = ("diffusion", "act")  # state-only: a zero-width environment state / the state itself


def _build(policy_type: str, features: DatasetFeatures = FEATURES, seed: int = 0):
    torch.manual_seed(seed)
    return get_adapter_class(f"lerobot:{policy_type}").build(features, TINY)


@pytest.fixture(scope="module", params=TYPES)
def adapter(request):
    built = _build(request.param)
    built.eval()
    return built


def _obs(adapter, value: float | None = 1.0, batch_size: int = 2) -> dict:
    obs = example_batch(adapter.spec, adapter.features, batch_size, seed=3, with_actions=False)
    obs.pop("condition", None)  # example_batch's random indicators
    if value is not None:
        obs["condition"] = torch.full((batch_size, C), value)
    return obs


def _sample(adapter, obs: dict, weight: float | None = None, seed: int = 5) -> torch.Tensor:
    torch.manual_seed(seed)
    if weight is None:
        return adapter.sample_actions(obs)
    return adapter.guided_sample_actions(obs, weight)


def test_the_condition_is_appended_to_the_state_at_every_observation_step(adapter):
    config = adapter.policy.config
    assert tuple(config.robot_state_feature.shape) == (BASE.state_dim + C,)
    assert adapter.spec.state_dim == BASE.state_dim  # the core still feeds the real state
    assert not adapter.factorises_by_part and not adapter.supports_condition_guidance
    obs = _obs(adapter, -1.0)
    batch = adapter._lerobot_batch(obs)
    state = batch[STATE]
    assert state.shape[-1] == BASE.state_dim + C
    given = obs[STATE] if config.n_obs_steps > 1 else obs[STATE][:, -1]
    assert torch.equal(state[..., : BASE.state_dim], given)
    assert (state[..., BASE.state_dim:] == -1).all()
    if config.type == "act":  # its environment state is the state itself, indicators included
        assert torch.equal(batch[ENV_STATE], state)
    else:
        assert batch[ENV_STATE].shape[-1] == 0


def test_per_element_loss_with_a_condition_and_unit_weights_reproduce_native_loss(adapter):
    adapter.train()
    batch = example_batch(adapter.spec, FEATURES, 4, seed=1)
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


def test_no_guidance_beyond_weight_one(adapter):
    obs = _obs(adapter, 1.0)
    assert torch.equal(_sample(adapter, obs, weight=1.0), _sample(adapter, obs))
    with pytest.raises(AdapterError, match="no classifier-free guidance"):
        adapter.guided_sample_actions(obs, 2.0)


def test_a_missing_condition_is_refused(adapter):
    with pytest.raises(AdapterError, match="must carry 'condition'"):
        adapter.sample_actions(_obs(adapter, None))


@pytest.mark.parametrize("policy_type", TYPES)
def test_unconditioned_policies_keep_their_state_width(policy_type):
    plain = _build(policy_type, BASE)
    assert tuple(plain.policy.config.robot_state_feature.shape) == (BASE.state_dim,)
    obs = example_batch(plain.spec, BASE, 2, seed=3, with_actions=False)
    assert torch.equal(plain._lerobot_batch(obs)[STATE], plain._lerobot_batch(
        {**obs, "condition": torch.ones(2, C)})[STATE])  # a stray condition is not read


def test_save_load_keeps_condition_dim_and_the_conditioned_samples(adapter, tmp_path):
    adapter.save_pretrained(tmp_path / "ckpt")
    restored = type(adapter).from_pretrained(tmp_path / "ckpt")
    restored.eval()
    assert restored.features.condition_dim == C
    for value in (1.0, -1.0):
        obs = _obs(adapter, value)
        assert torch.equal(_sample(adapter, obs), _sample(restored, obs))


def test_lerobot_loads_the_checkpoint_and_reads_raw_state_plus_indicators(adapter, tmp_path):
    """LeRobot's from_pretrained + the saved processors, fed [raw state, indicators], act as the
    adapter does on the core's normalised state and the condition."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from hvd_adapters import checkpoint as ckpt
    from hvd_adapters.data.normalize import Normalizer

    gen = torch.Generator().manual_seed(0)
    raw = {STATE: torch.randn(200, BASE.state_dim, generator=gen) * 3 + 1,
           "action": torch.randn(200, BASE.action_dim, generator=gen)}
    normalizer = Normalizer.fit(raw, adapter.spec.normalization)
    directory = tmp_path / "ckpt"
    adapter.save_pretrained(directory)
    assert ckpt.save_lerobot_processors(adapter, normalizer, directory)

    policy = get_policy_class(adapter.policy.config.type).from_pretrained(directory)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(directory))
    obs = _obs(adapter, 1.0)
    obs[STATE] = obs[STATE] * 3 + 1  # raw states
    condition = obs["condition"]
    n_obs = obs[STATE].shape[1]
    lerobot_state = torch.cat([obs[STATE], condition[:, None].expand(-1, n_obs, -1)], dim=-1)
    if policy.config.n_obs_steps == 1:
        lerobot_state = lerobot_state[:, -1]
    batch = pre({STATE: lerobot_state, "task": obs["task"]})
    assert torch.equal(batch[STATE][..., BASE.state_dim:], lerobot_state[..., BASE.state_dim:])

    ours = {**obs, STATE: normalizer.normalize(STATE, obs[STATE])}
    policy.eval()
    policy.reset()
    torch.manual_seed(5)
    theirs = policy.predict_action_chunk(batch)[:, : adapter.spec.n_action_steps]
    assert torch.allclose(_sample(adapter, ours), theirs, atol=1e-5)


def test_a_checkpoint_without_room_for_the_indicators_is_refused(tmp_path):
    plain = _build("act", BASE)
    plain.policy.save_pretrained(tmp_path / "act")
    cls = get_adapter_class(f"lerobot:{tmp_path / 'act'}")
    with pytest.raises(AdapterError, match="trained from scratch"):
        cls.build(FEATURES, {})
    cls.build(BASE, {})  # unconditioned, it still loads
    # a checkpoint whose state already holds the indicators (a conditioned run's) loads
    conditioned = _build("act", FEATURES)
    conditioned.policy.save_pretrained(tmp_path / "conditioned")
    loaded = get_adapter_class(f"lerobot:{tmp_path / 'conditioned'}").build(FEATURES, {})
    assert loaded.features.condition_dim == C
