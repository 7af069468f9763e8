"""DP's sampler option (`inference`): DDIM with fewer reverse steps on a DDPM-trained U-Net,
training unchanged, recorded in the checkpoint and read back."""

from __future__ import annotations

import json
import re

import pytest
import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler

from hvd_adapters.adapter import AdapterError, DatasetFeatures, example_batch
from hvd_policies.dp.adapter import DiffusionPolicyAdapter

FEATURES = DatasetFeatures(action_dim=4, state_dim=5)
DDIM_5 = {"noise_scheduler_type": "DDIM", "num_inference_steps": 5}


def test_ddim_trains_as_the_ddpm_it_replaces():
    torch.manual_seed(0)
    ddpm = DiffusionPolicyAdapter.build(FEATURES, {"preset": "tiny"})
    ddim = DiffusionPolicyAdapter.build(FEATURES, {"preset": "tiny", "inference": DDIM_5})
    ddim.policy.load_state_dict(ddpm.policy.state_dict())
    batch = example_batch(ddpm.spec, FEATURES, 4)
    losses = []
    for adapter in (ddpm, ddim):
        torch.manual_seed(1)  # the same noise and timesteps
        losses.append(adapter.per_element_loss(batch))
    assert torch.equal(losses[0], losses[1])


def test_ddim_takes_the_steps_it_is_given(monkeypatch):
    adapter = DiffusionPolicyAdapter.build(FEATURES, {"preset": "tiny", "inference": DDIM_5})
    diffusion = adapter.policy.diffusion
    assert isinstance(diffusion.noise_scheduler, DDIMScheduler)
    calls = []
    unet = diffusion.unet.forward
    monkeypatch.setattr(diffusion.unet, "forward",
                        lambda *a, **k: calls.append(1) or unet(*a, **k))
    adapter.eval()
    chunk = adapter.sample_actions(example_batch(adapter.spec, FEATURES, 2, with_actions=False))
    assert chunk.shape == (2, adapter.spec.n_action_steps, 4) and torch.isfinite(chunk).all()
    assert len(calls) == 5
    calls.clear()
    default = DiffusionPolicyAdapter.build(FEATURES, {"preset": "tiny"})
    monkeypatch.setattr(default.policy.diffusion.unet, "forward",
                        lambda *a, **k: calls.append(1) or unet(*a, **k))
    default.eval()
    default.sample_actions(example_batch(default.spec, FEATURES, 2, with_actions=False))
    assert len(calls) == default.policy.config.num_train_timesteps  # DDPM: every timestep


def test_the_sampler_is_saved_for_hvd_and_lerobot_alike(tmp_path):
    adapter = DiffusionPolicyAdapter.build(FEATURES, {"preset": "tiny", "inference": DDIM_5})
    adapter.save_pretrained(tmp_path / "run")
    loaded = DiffusionPolicyAdapter.from_pretrained(tmp_path / "run")
    assert loaded.options["inference"] == DDIM_5
    assert isinstance(loaded.policy.diffusion.noise_scheduler, DDIMScheduler)
    assert loaded.policy.diffusion.num_inference_steps == 5
    lerobot_config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert (lerobot_config["noise_scheduler_type"], lerobot_config["num_inference_steps"]) \
        == ("DDIM", 5)


@pytest.mark.parametrize("inference, named", [
    ({"num_inference_steps": 0}, "num_inference_steps"),
    ({"num_inference_steps": 11}, "num_train_timesteps (10)"),
    ({"noise_scheduler_type": "Euler"}, "noise_scheduler_type"),
    ({"steps": 5}, "unknown fields ['steps']"),
])
def test_a_bad_sampler_is_named(inference, named):
    with pytest.raises(AdapterError, match=re.escape(named)):
        DiffusionPolicyAdapter.build(FEATURES, {"preset": "tiny", "inference": inference})
