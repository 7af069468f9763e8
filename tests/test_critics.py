
import pytest
import torch

from hvd_adapters.adapter import DatasetFeatures
from hvd_adapters.critics.networks import (
    CriticConfig,
    HierarchicalQNetwork,
    ValueNetwork,
    critic_config,
    hierarchical_mask,
)
from hvd_adapters.hierarchy import PRESETS, ActionHierarchy

FEATURES = DatasetFeatures(action_dim=21, state_dim=10, tasks=["wipe the board", "carry the basket"])


def _obs(b=3, features=FEATURES):
    obs = {"observation.state": torch.randn(b, features.state_dim),
           "task_index": torch.arange(b) % len(features.tasks)}
    for key, shape in features.image_shapes.items():
        obs[key] = torch.rand(b, *shape)
    if features.point_cloud_shape:
        obs["observation.point_cloud"] = torch.randn(b, *features.point_cloud_shape)
    return obs


def test_paper_preset_is_table_10():
    c = critic_config("paper")
    assert (c.width, c.depth, c.mlp_dim, c.num_heads, c.num_kv_heads) == (256, 4, 1024, 4, 1)
    assert c.value_mlp == (128, 256, 64)


def test_mask_levels_see_observation_and_earlier_levels():
    m = hierarchical_mask(2, 3)
    assert m[:2, :2].all() and not m[:2, 2:].any()
    assert m[2:, :2].all()
    assert m[2:, 2:].tolist() == [[True, False, False], [True, True, False], [True, True, True]]


def test_q_level_i_ignores_actions_of_later_levels():
    torch.manual_seed(0)
    q = HierarchicalQNetwork(FEATURES, PRESETS["r1_21dof"], 4, critic_config("tiny")).eval()
    obs, a = _obs(), torch.randn(3, 4, 21)
    a2 = a.clone()
    a2[:, :, 7:] += 1.0  # change only the arms
    out, out2 = q(obs, a), q(obs, a2)
    assert out.shape == (3, 3)
    assert torch.allclose(out[:, :2], out2[:, :2], atol=1e-6)  # base, torso unchanged
    assert not torch.allclose(out[:, 2], out2[:, 2])
    a3 = a.clone()
    a3[:, :, :3] += 1.0  # the base changes every level
    assert not torch.isclose(q(obs, a3), out).any()


def test_residual_decomposition_accumulates():
    torch.manual_seed(0)
    cfg = critic_config("tiny", residual=True)
    q = HierarchicalQNetwork(FEATURES, PRESETS["r1_21dof"], 4, cfg).eval()
    obs, a = _obs(), torch.randn(3, 4, 21)
    x = q.decoder(torch.cat([q.encoder(obs), torch.stack([
        p(a[:, :, d].reshape(3, -1)) for p, d in zip(q.action_tokens, q.level_dims, strict=True)], 1)
        + q.level_embedding], 1), q.allowed)[:, q.encoder.num_tokens:]
    deltas = torch.cat([h(x[:, i]) for i, h in enumerate(q.heads)], -1)
    assert torch.allclose(q(obs, a), deltas.cumsum(-1), atol=1e-6)


def test_language_token_tells_tasks_apart():
    torch.manual_seed(0)
    v = ValueNetwork(FEATURES, critic_config("tiny")).eval()
    obs = _obs(2)
    obs["observation.state"] = obs["observation.state"][:1].expand(2, -1)
    obs["task_index"] = torch.tensor([0, 1])
    out = v(obs)
    assert out.shape == (2,) and out[0] != out[1]


def test_image_and_point_cloud_tokens():
    f = DatasetFeatures(action_dim=21, state_dim=10, tasks=["t"],
                        image_shapes={"observation.images.head": (3, 32, 32)},
                        point_cloud_shape=(64, 6))
    cfg = critic_config("tiny", image_tokens=2)
    q = HierarchicalQNetwork(f, PRESETS["r1_21dof"], 4, cfg)
    assert q.encoder.num_tokens == 1 + 1 + 2 + 1
    out = q(_obs(2, f), torch.randn(2, 4, 21))
    assert out.shape == (2, 3) and torch.isfinite(out).all()
    out.sum().backward()
    assert q.encoder.images["observation__images__head"].tower.vision_model.embeddings.patch_embedding.weight.grad is not None


def test_image_tower_loads_from_a_local_directory(tmp_path):
    from transformers import SiglipVisionConfig, SiglipVisionModel

    tower = SiglipVisionModel(SiglipVisionConfig(hidden_size=32, intermediate_size=64,
                                                 num_hidden_layers=1, num_attention_heads=2,
                                                 image_size=32, patch_size=8))
    tower.save_pretrained(tmp_path / "siglip")
    f = DatasetFeatures(action_dim=21, state_dim=10, tasks=["t"],
                        image_shapes={"observation.images.head": (3, 32, 32)})
    cfg = critic_config("tiny", image_tower_path=str(tmp_path / "siglip"))
    v = ValueNetwork(f, cfg)
    loaded = v.encoder.images["observation__images__head"].tower
    assert torch.equal(loaded.vision_model.embeddings.patch_embedding.weight, tower.vision_model.embeddings.patch_embedding.weight)
    assert not any(p.requires_grad for p in loaded.parameters())  # a pretrained tower is frozen


def test_flat_critic_is_one_level():
    q = HierarchicalQNetwork(FEATURES, ActionHierarchy.flat(21), 4, critic_config("tiny"))
    assert q(_obs(), torch.randn(3, 4, 21)).shape == (3, 1)


def test_unknown_critic_setting_is_refused():
    with pytest.raises(ValueError, match="unknown critic settings \\['widht'\\]"):
        CriticConfig.from_dict({"widht": 3})
