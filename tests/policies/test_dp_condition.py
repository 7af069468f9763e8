"""DP's advantage conditioning (features.condition_dim > 0): the condition fed as LeRobot's
environment state, classifier-free guidance over it, and its checkpoint (policies/dp/adapter.py
module docstring)."""

from __future__ import annotations

import json

import pytest
import torch
from lerobot.configs import NormalizationMode
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from hvd_adapters.adapter import HVD_ADAPTER_NAME, AdapterError, DatasetFeatures, example_batch
from hvd_policies.dp.adapter import ENV_STATE, STATE, DiffusionPolicyAdapter

C = 3
FEATURES = DatasetFeatures(action_dim=21, state_dim=24, tasks=["t"], condition_dim=C)
TINY = {"preset": "tiny"}
DDIM_5 = {"noise_scheduler_type": "DDIM", "num_inference_steps": 5}


def built(features=FEATURES, options=TINY, seed=0) -> DiffusionPolicyAdapter:
    torch.manual_seed(seed)
    adapter = DiffusionPolicyAdapter.build(features, dict(options))
    adapter.eval()
    return adapter


def with_condition(batch, value: float):
    return {**batch, "condition": torch.full_like(batch["condition"], value)}


def draw(fn, *args, seed=1):
    torch.manual_seed(seed)
    return fn(*args)


def test_the_condition_is_the_environment_state_and_is_not_normalised():
    adapter = built()
    config = adapter.policy.config
    assert tuple(config.input_features[ENV_STATE].shape) == (C,)
    assert config.normalization_mapping["ENV"] is NormalizationMode.IDENTITY
    assert config.normalization_mapping["STATE"] is NormalizationMode.MEAN_STD
    assert adapter.spec.normalization[ENV_STATE] == "identity"
    assert type(adapter).supports_condition_guidance and not adapter.factorises_by_part
    stats = {STATE: {"mean": torch.full((24,), 5.0), "std": torch.full((24,), 2.0),
                     "min": torch.zeros(24), "max": torch.ones(24)},
             "action": {"mean": torch.zeros(21), "std": torch.ones(21),
                        "min": -torch.ones(21), "max": torch.ones(21)}}
    pre, _ = adapter.lerobot_processors(stats)
    condition = torch.tensor([1.0, -1.0, 0.0])
    out = pre({STATE: torch.zeros(24), ENV_STATE: condition})
    assert torch.equal(out[ENV_STATE].reshape(-1), condition)  # fed as it is
    assert torch.allclose(out[STATE], torch.full((1, 24), -2.5), atol=1e-5)


def test_the_condition_of_the_states_width_is_not_derived_from_the_state():
    features = DatasetFeatures(action_dim=4, state_dim=C, condition_dim=C)
    pre, _ = built(features).lerobot_processors({})
    condition = torch.tensor([1.0, 1.0, -1.0])
    out = pre({STATE: torch.tensor([7.0, 8.0, 9.0]), ENV_STATE: condition})
    assert torch.equal(out[ENV_STATE].reshape(-1), condition)


def test_per_element_loss_reads_the_condition():
    adapter = built()
    batch = example_batch(adapter.spec, FEATURES, 4)
    loss = draw(adapter.per_element_loss, batch)
    assert loss.shape == (4, adapter.spec.horizon, 21) and torch.isfinite(loss).all()
    assert torch.equal(draw(adapter.per_element_loss, batch), loss)  # same draws, same loss
    other = draw(adapter.per_element_loss, with_condition(batch, 1.0))
    assert not torch.equal(other, draw(adapter.per_element_loss, with_condition(batch, -1.0)))
    # unit weights: the masked mean is LeRobot's own loss
    mask = adapter.loss_mask(batch)
    mean = loss.mean() if mask is None else (loss * mask).sum() / mask.sum()
    assert torch.allclose(mean, draw(adapter.native_loss, batch), rtol=1e-6, atol=1e-7)


def test_a_missing_or_misshapen_condition_is_named():
    adapter = built()
    batch = example_batch(adapter.spec, FEATURES, 2)
    with pytest.raises(AdapterError, match="condition_dim 3"):
        adapter.per_element_loss({k: v for k, v in batch.items() if k != "condition"})
    with pytest.raises(AdapterError, match=r"\[2, 3\]"):
        adapter.per_element_loss({**batch, "condition": torch.ones(2, 4)})


def test_env_state_state_refuses_a_condition():
    with pytest.raises(AdapterError, match="env_state='state'"):
        DiffusionPolicyAdapter.build(FEATURES, {"preset": "tiny", "env_state": "state"})


@pytest.mark.parametrize("inference", [{}, DDIM_5], ids=["ddpm", "ddim"])
def test_the_condition_steers_samples_and_guidance_one_is_the_sample(inference):
    adapter = built(options={**TINY, "inference": inference})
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


def test_guidance_in_training_mode_draws_as_sample_actions():
    cams = {"observation.images.head": (3, 24, 24)}
    features = DatasetFeatures(action_dim=4, state_dim=5, image_shapes=cams, condition_dim=C)
    adapter = built(features)
    adapter.train()  # a random crop per call: the guided sampler must encode the images once
    obs = example_batch(adapter.spec, features, 2, with_actions=False)
    assert torch.equal(draw(adapter.guided_sample_actions, obs, 1.0),
                       draw(adapter.sample_actions, obs))
    assert torch.isfinite(draw(adapter.guided_sample_actions, obs, 3.0)).all()


def test_the_unconditional_global_conditioning_is_lerobots_with_condition_zero():
    adapter = built()
    model = adapter.policy.diffusion
    obs = example_batch(adapter.spec, FEATURES, 2, with_actions=False)
    cond = model._prepare_global_conditioning(adapter._lerobot_batch(obs))
    zero = model._prepare_global_conditioning(adapter._lerobot_batch(with_condition(obs, 0.0)))
    per_step = cond.view(2, adapter.spec.n_obs_steps, -1).clone()
    per_step[..., -C:] = 0  # the guided sampler's unconditional input
    assert torch.equal(per_step.flatten(1), zero)


def test_condition_dim_round_trips_for_hvd_and_lerobot(tmp_path):
    adapter = built(options={**TINY, "inference": DDIM_5})
    adapter.save_pretrained(tmp_path / "run")
    meta = json.loads((tmp_path / "run" / HVD_ADAPTER_NAME).read_text())
    assert meta["features"]["condition_dim"] == C
    loaded = DiffusionPolicyAdapter.from_pretrained(tmp_path / "run").eval()
    assert loaded.features.condition_dim == C
    obs = with_condition(example_batch(adapter.spec, FEATURES, 2, with_actions=False), 1.0)
    assert torch.equal(draw(loaded.sample_actions, obs), draw(adapter.sample_actions, obs))
    assert torch.equal(draw(loaded.guided_sample_actions, obs, 2.0),
                       draw(adapter.guided_sample_actions, obs, 2.0))
    # LeRobot's own loader: the condition is its environment state (a user feeds ones(C))
    policy = DiffusionPolicy.from_pretrained(tmp_path / "run").eval()
    assert policy.config.normalization_mapping["ENV"] is NormalizationMode.IDENTITY
    lerobot_batch = {STATE: obs[STATE], ENV_STATE: torch.ones(2, adapter.spec.n_obs_steps, C)}
    policy.reset()
    assert torch.equal(draw(policy.predict_action_chunk, lerobot_batch),
                       draw(adapter.sample_actions, obs))


def test_an_unconditioned_dp_is_unchanged():
    features = DatasetFeatures(action_dim=21, state_dim=24, tasks=["t"])
    adapter = built(features)
    assert tuple(adapter.policy.config.input_features[ENV_STATE].shape) == (0,)
    assert ENV_STATE not in adapter.spec.normalization
    assert adapter.policy.config.normalization_mapping["ENV"] is NormalizationMode.MEAN_STD
    obs = example_batch(adapter.spec, features, 2, with_actions=False)
    assert "condition" not in obs
    # LeRobot's own path, fed as before the condition existed: a zero-width environment state
    lerobot_obs = {STATE: obs[STATE], ENV_STATE: obs[STATE][..., :0]}
    adapter.policy.reset()
    native = draw(adapter.policy.predict_action_chunk, lerobot_obs)
    assert torch.equal(draw(adapter.sample_actions, obs), native)
    assert torch.equal(draw(adapter.guided_sample_actions, obs, 1.0), native)
    with pytest.raises(AdapterError, match="condition_dim 0"):
        adapter.guided_sample_actions(obs, 2.0)
    # the same weights as an adapter built before (the same init draws)
    twin = built(features)
    assert all(torch.equal(a, b) for a, b in zip(adapter.policy.state_dict().values(),
                                                  twin.policy.state_dict().values(), strict=True))
