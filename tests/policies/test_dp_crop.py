"""DP's image augmentation: LeRobot's random crop in training, centre crop in evaluation, on by
default for an image DP (policies/dp/config.py IMAGE_CROP_RATIO)."""

from __future__ import annotations

import json

import torch

from hvd_adapters.adapter import HVD_ADAPTER_NAME, DatasetFeatures, example_batch
from hvd_policies.dp.adapter import DiffusionPolicyAdapter

CAMERAS = ("observation.images.head", "observation.images.left_wrist")


def image_features(size=(96, 96)) -> DatasetFeatures:
    return DatasetFeatures(action_dim=4, state_dim=5,
                           image_shapes={key: (3, *size) for key in CAMERAS})


def test_an_image_dp_crops_96_to_84_at_random_in_training_and_centre_in_eval():
    adapter = DiffusionPolicyAdapter.build(image_features(), {"preset": "tiny"})
    config = adapter.policy.config
    assert config.crop_shape == (84, 84) and config.crop_is_random
    encoder = adapter.policy.diffusion.rgb_encoder[0]
    images = torch.rand(2, 3, 96, 96)
    encoder.eval()
    centre = encoder(images)
    assert torch.equal(encoder(images), centre)  # the centre crop, every time
    cropped = images[:, :, 6:90, 6:90]
    encoder.do_crop = False
    assert torch.allclose(encoder(cropped), centre)
    encoder.do_crop = True
    encoder.train()
    torch.manual_seed(0)
    trained = [encoder(images) for _ in range(4)]
    assert any(not torch.allclose(out, centre) for out in trained)  # a random crop


def test_crop_follows_the_image_size_and_can_be_turned_off():
    assert DiffusionPolicyAdapter.build(image_features((96, 128)), {"preset": "tiny"}) \
        .policy.config.crop_shape == (84, 112)
    off = DiffusionPolicyAdapter.build(image_features(),
                                       {"preset": "tiny", "diffusion": {"crop_shape": None}})
    assert off.policy.config.crop_shape is None
    own = DiffusionPolicyAdapter.build(image_features(),
                                       {"preset": "tiny", "diffusion": {"crop_shape": [80, 72]}})
    assert own.policy.config.crop_shape == (80, 72)
    state_only = DiffusionPolicyAdapter.build(DatasetFeatures(action_dim=4, state_dim=5),
                                              {"preset": "tiny"})
    assert state_only.policy.config.crop_shape is None


def test_the_crop_survives_a_save_and_a_dp_saved_without_one_loads_without(tmp_path):
    adapter = DiffusionPolicyAdapter.build(image_features(), {"preset": "tiny"})
    adapter.save_pretrained(tmp_path / "cropped")
    loaded = DiffusionPolicyAdapter.from_pretrained(tmp_path / "cropped")
    assert loaded.policy.config.crop_shape == (84, 84)
    batch = example_batch(adapter.spec, adapter.features, 2, with_actions=False)
    adapter.eval(), loaded.eval()
    first = adapter.policy.diffusion._prepare_global_conditioning(
        {k: v for k, v in adapter._lerobot_batch(batch).items()} | {
            "observation.images": torch.stack([batch[k] for k in CAMERAS], dim=2)})
    again = loaded.policy.diffusion._prepare_global_conditioning(
        {k: v for k, v in loaded._lerobot_batch(batch).items()} | {
            "observation.images": torch.stack([batch[k] for k in CAMERAS], dim=2)})
    assert torch.allclose(first, again)

    # a DP saved before the crop default: its options name no crop_shape
    old = DiffusionPolicyAdapter.build(image_features(),
                                       {"preset": "tiny", "diffusion": {"crop_shape": None}})
    old.save_pretrained(tmp_path / "old")
    meta_path = tmp_path / "old" / HVD_ADAPTER_NAME
    meta = json.loads(meta_path.read_text())
    del meta["options"]["diffusion"]["crop_shape"]
    meta_path.write_text(json.dumps(meta))
    assert DiffusionPolicyAdapter.from_pretrained(tmp_path / "old").policy.config.crop_shape \
        is None
