
import pytest
import torch
from torch import nn

from hvd_adapters.adapter import DatasetFeatures
from hvd_adapters.critics.networks import (
    CriticConfig,
    HierarchicalQNetwork,
    LevelHeads,
    ValueNetwork,
    _mlp,
    critic_config,
    hierarchical_mask,
)
from hvd_adapters.hierarchy import PRESETS, ActionHierarchy

FEATURES = DatasetFeatures(
    action_dim=21, state_dim=10, tasks=["wipe the board", "carry the basket"]
)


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
        p(a[:, :, d].reshape(3, -1))
        for p, d in zip(q.action_tokens, q.level_dims, strict=True)], 1)
        + q.level_embedding], 1), q.allowed)[:, q.encoder.num_tokens:]
    assert torch.allclose(q(obs, a), q.heads(x).cumsum(-1), atol=1e-6)


def _per_level_heads(num_levels: int, cfg: CriticConfig) -> nn.ModuleList:
    """The Q heads as they were before they were stacked: one nn.Sequential MLP per level."""
    return nn.ModuleList(_mlp([cfg.width, cfg.q_head_hidden, 1]) for _ in range(num_levels))


def _per_level_q(q: HierarchicalQNetwork, heads: nn.ModuleList, obs: dict,
                 chunk_actions: torch.Tensor) -> torch.Tensor:
    """Q computed the straightforward way, one level at a time: a Linear per level's action
    token, the decoder, then one MLP per level token (Eq. 3-5; Table 16 when residual)."""
    b = chunk_actions.shape[0]
    tokens = torch.stack([
        proj(chunk_actions[:, :, dims].reshape(b, -1))
        for proj, dims in zip(q.action_tokens, q.level_dims, strict=True)], 1) + q.level_embedding
    x = q.decoder(torch.cat([q.encoder(obs), tokens], 1), q.allowed)[:, q.encoder.num_tokens:]
    values = torch.cat([head(x[:, i]) for i, head in enumerate(heads)], -1)
    return values.cumsum(-1) if q.config.residual else values


def _with_per_level_heads(q: HierarchicalQNetwork, heads: nn.ModuleList) -> dict:
    """q's state dict with its heads in the per-level layout older checkpoints store."""
    state = {k: v for k, v in q.state_dict().items() if not k.startswith("heads.")}
    return {**state, **{f"heads.{k}": v for k, v in heads.state_dict().items()}}


@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("hierarchy", [PRESETS["r1_21dof"], ActionHierarchy.flat(21)],
                         ids=["3_levels", "flat"])
def test_batched_heads_match_per_level_heads_and_load_their_checkpoints(hierarchy, residual):
    torch.manual_seed(0)
    cfg = critic_config("tiny", residual=residual)
    q = HierarchicalQNetwork(FEATURES, hierarchy, 4, cfg)
    heads = _per_level_heads(hierarchy.num_levels, cfg)
    q.load_state_dict(_with_per_level_heads(q, heads))  # strict: every old key is consumed
    obs, a = _obs(), torch.randn(3, 4, 21)
    out, reference = q(obs, a), _per_level_q(q, heads, obs, a)
    assert torch.allclose(out, reference, atol=1e-6)
    # the same gradients too, so training follows the same path
    cotangent = torch.randn_like(out)
    out.backward(cotangent)
    batched = {name: p.grad.clone() for name, p in q.named_parameters()}
    q.zero_grad()
    reference.backward(cotangent)
    for name, p in q.named_parameters():
        if not name.startswith("heads."):
            assert torch.allclose(p.grad, batched[name], atol=1e-6), name
    for i, head in enumerate(heads):
        for stacked, per_level in (("hidden_weight", head[0].weight), ("hidden_bias", head[0].bias),
                                   ("out_weight", head[2].weight), ("out_bias", head[2].bias)):
            assert torch.allclose(batched[f"heads.{stacked}"][i], per_level.grad, atol=1e-6)


def test_batched_heads_start_from_the_per_level_heads_initialisation():
    cfg = critic_config("tiny")
    torch.manual_seed(3)
    stacked = LevelHeads(3, cfg.width, cfg.q_head_hidden)
    next_draw = torch.rand(1)
    torch.manual_seed(3)
    heads = _per_level_heads(3, cfg)
    assert torch.equal(torch.rand(1), next_draw)  # the RNG is left where the old heads left it
    for i, head in enumerate(heads):
        assert torch.equal(stacked.hidden_weight[i], head[0].weight)
        assert torch.equal(stacked.hidden_bias[i], head[0].bias)
        assert torch.equal(stacked.out_weight[i], head[2].weight)
        assert torch.equal(stacked.out_bias[i], head[2].bias)


def test_per_level_heads_of_another_level_count_are_refused():
    cfg = critic_config("tiny")
    q = HierarchicalQNetwork(FEATURES, ActionHierarchy.flat(21), 4, cfg)
    with pytest.raises(RuntimeError, match="size mismatch for heads.hidden_weight"):
        q.load_state_dict(_with_per_level_heads(q, _per_level_heads(3, cfg)))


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
    tower = q.encoder.images["observation__images__head"].tower
    assert tower.vision_model.embeddings.patch_embedding.weight.grad is not None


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
    assert torch.equal(loaded.vision_model.embeddings.patch_embedding.weight,
                       tower.vision_model.embeddings.patch_embedding.weight)
    assert not any(p.requires_grad for p in loaded.parameters())  # a pretrained tower is frozen


def test_flat_critic_is_one_level():
    q = HierarchicalQNetwork(FEATURES, ActionHierarchy.flat(21), 4, critic_config("tiny"))
    assert q(_obs(), torch.randn(3, 4, 21)).shape == (3, 1)


def test_unknown_critic_setting_is_refused():
    with pytest.raises(ValueError, match="unknown critic settings \\['widht'\\]"):
        CriticConfig.from_dict({"widht": 3})
