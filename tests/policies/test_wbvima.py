"""WB-VIMA beyond the shared contract: the hierarchy drives the decode, the heads stay apart,
PointNet ignores point order, and the point-cloud utilities do what they say."""

from __future__ import annotations

import json

import pytest
import torch

from hvd_adapters.adapter import AdapterError, DatasetFeatures, example_batch
from hvd_adapters.critics.point_cloud import PointCloudTokenizer
from hvd_adapters.hierarchy import PRESETS, ActionHierarchy
from hvd_adapters.objectives import policy_loss
from hvd_policies.wbvima.adapter import WBVIMAAdapter
from hvd_policies.wbvima.point_cloud import (
    crop_to_workspace,
    farthest_point_indices,
    farthest_point_sample,
    random_sample,
    workspace_mask,
)

BASE, TORSO = list(range(0, 3)), list(range(3, 7))


def features(num_points: int = 64) -> DatasetFeatures:
    return DatasetFeatures(action_dim=21, state_dim=24, point_cloud_shape=(num_points, 6))


def build(**options) -> WBVIMAAdapter:
    torch.manual_seed(0)
    return WBVIMAAdapter.build(features(), {"preset": "tiny", **options})


def part_errors(adapter: WBVIMAAdapter, batch: dict, seed: int = 11) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    feature = adapter.model.encode(batch["observation.state"], batch["observation.point_cloud"])
    return adapter.model.part_errors(feature, batch["action"])


# ---- the decode follows the hierarchy --------------------------------------------------------


@pytest.mark.parametrize(
    ("order", "torso_sees_base"),
    [(("base", "torso", "arms"), True), (("torso", "base", "arms"), False)],
)
def test_decode_order_decides_whether_torso_head_conditions_on_base(order, torso_sees_base):
    hierarchy = PRESETS["r1_21dof"].reordered(order)
    adapter = build(hierarchy=hierarchy.to_dict()).eval()
    assert [name for name, _ in adapter.model.parts] == list(order)
    batch = example_batch(adapter.spec, features(), 4)
    moved = dict(batch, action=batch["action"].clone())
    moved["action"][..., BASE] += 0.5
    torso = part_errors(adapter, batch)["torso"]
    torso_moved = part_errors(adapter, moved)["torso"]
    assert (not torch.equal(torso, torso_moved)) == torso_sees_base


def test_earlier_part_loss_ignores_later_parts_actions():
    adapter = build().eval()
    batch = example_batch(adapter.spec, features(), 4)
    moved = dict(batch, action=batch["action"].clone())
    moved["action"][..., TORSO] += 0.5
    assert torch.equal(part_errors(adapter, batch)["base"], part_errors(adapter, moved)["base"])


def test_part_loss_has_no_gradient_path_into_earlier_heads():
    adapter = build()
    batch = example_batch(adapter.spec, features(), 4)
    torso_loss = part_errors(adapter, batch)["torso"].sum()
    heads = adapter.model.heads
    names = ["base", "torso", "arms"]
    params = [list(heads[n].parameters()) for n in names]
    grads = torch.autograd.grad(torso_loss, [p for ps in params for p in ps], allow_unused=True)
    by_head, i = {}, 0
    for name, ps in zip(names, params, strict=True):
        by_head[name] = grads[i : i + len(ps)]
        i += len(ps)
    assert all(g is None or torch.count_nonzero(g) == 0 for g in by_head["base"])
    assert all(g is None for g in by_head["arms"])
    assert any(g is not None and torch.count_nonzero(g) > 0 for g in by_head["torso"])
    shared = torch.autograd.grad(
        part_errors(adapter, batch)["torso"].sum(),
        list(adapter.model.transformer.parameters()),
        allow_unused=True,
    )
    assert any(g is not None and torch.count_nonzero(g) > 0 for g in shared)


def test_inference_conditions_each_part_on_the_earlier_parts_own_samples():
    adapter = build().eval()
    seen: dict[str, torch.Tensor] = {}
    adapter.model.heads["arms"].register_forward_pre_hook(
        lambda _m, args: seen.__setitem__("cond", args[2])
    )
    obs = example_batch(adapter.spec, features(), 3, with_actions=False)
    torch.manual_seed(2)
    full = adapter.model.sample(adapter._encode(obs))  # [B, horizon, 21]
    expected = torch.cat([full[..., BASE].flatten(1), full[..., TORSO].flatten(1)], dim=-1)
    assert torch.equal(seen["cond"][:, adapter.model.config.n_embd :], expected)


def test_per_element_loss_places_each_head_at_its_own_dims():
    hierarchy = ActionHierarchy.from_groups({"arms": "7:21", "base": "0:3", "torso": "3:7"})
    adapter = build(hierarchy=hierarchy.to_dict()).eval()
    batch = example_batch(adapter.spec, features(), 2)
    errors = part_errors(adapter, batch)
    torch.manual_seed(11)
    elements = adapter.per_element_loss(batch)
    for level in hierarchy.levels:
        assert torch.equal(elements[..., list(level.dims)], errors[level.name])


def test_ignored_dims_get_a_last_head_of_their_own():
    hierarchy = {
        "levels": [
            {"name": "base", "dims": [0, 1, 2]},
            {"name": "rest", "dims": list(range(3, 19))},
        ],
        "ignored": [19, 20],
    }
    adapter = build(hierarchy=hierarchy)
    assert [name for name, _ in adapter.model.parts] == ["base", "rest", "unassigned"]
    loss = adapter.per_element_loss(example_batch(adapter.spec, features(), 2))
    assert torch.all(loss[..., 19:].sum(dim=(0, 1)) > 0)


# ---- the adapter's options ---------------------------------------------------------------------


def test_options_are_json_and_rebuild_the_same_network():
    adapter = build(
        hierarchy=PRESETS["r1_21dof"].reordered(["torso", "base", "arms"]).to_dict(), n_layer=2
    )
    options = json.loads(json.dumps(adapter.options))
    rebuilt = WBVIMAAdapter.build(features(), options)
    assert rebuilt.options == adapter.options
    assert [n for n, _ in rebuilt.model.parts] == ["torso", "base", "arms"]
    shapes = {k: v.shape for k, v in adapter.state_dict().items()}
    assert shapes == {k: v.shape for k, v in rebuilt.state_dict().items()}


def test_unknown_option_and_bad_hierarchy_are_refused():
    with pytest.raises(AdapterError, match="unknown wbvima options"):
        build(n_layers=3)
    with pytest.raises(AdapterError, match="wbvima"):
        build(hierarchy={"base": "0:3"})
    with pytest.raises(AdapterError, match="n_head"):
        build(n_embd=10, n_head=4)


def test_flat_hierarchy_by_default_for_other_action_sizes():
    adapter = WBVIMAAdapter.build(DatasetFeatures(action_dim=5, state_dim=3), {"preset": "tiny"})
    assert [n for n, _ in adapter.model.parts] == ["all"]
    assert not adapter.spec.use_point_cloud
    batch = example_batch(adapter.spec, adapter.features, 2)
    assert adapter.per_element_loss(batch).shape == (2, 4, 5)


def test_masked_native_loss_is_the_masked_element_mean():
    adapter = build(mask_loss_for_padding=True)
    batch = example_batch(adapter.spec, features(), 4)
    torch.manual_seed(3)
    elements = adapter.per_element_loss(batch)
    mask = adapter.loss_mask(batch)
    assert mask[0, -2:].sum() == 0 and mask.sum() == (4 * 4 - 2) * 21
    reduced, _, _ = policy_loss(
        elements,
        torch.ones_like(elements),
        torch.zeros(4, dtype=torch.bool),
        beta=0.0,
        element_mask=mask,
    )
    torch.manual_seed(3)
    assert adapter.native_loss(batch).item() == pytest.approx(reduced.item(), rel=1e-6)


def test_default_optimizer_is_table_7():
    opt = build().default_optimizer()
    assert opt["lr"] == 1e-4 and opt["weight_decay"] == 0.1
    assert opt["warmup_steps"] == 1000 and opt["min_lr"] == 5e-6


def test_fps_down_sampling_inside_the_encoder_runs():
    adapter = build(downsample="fps").eval()
    obs = example_batch(adapter.spec, features(), 2, with_actions=False)
    assert adapter.sample_actions(obs).shape == (2, 2, 21)


# ---- point order does not matter ---------------------------------------------------------------


def test_pointnet_encoder_is_permutation_invariant():
    torch.manual_seed(0)
    adapter = WBVIMAAdapter.build(features(32), {"preset": "tiny"}).eval()  # 32: no down-sampling
    obs = example_batch(adapter.spec, features(32), 3, with_actions=False)
    perm = torch.randperm(32)
    shuffled = dict(obs, **{"observation.point_cloud": obs["observation.point_cloud"][:, :, perm]})
    pointnet = adapter.model.pointnet
    cloud = obs["observation.point_cloud"]
    assert torch.allclose(pointnet(cloud), pointnet(cloud[:, :, perm]), atol=1e-6)
    assert torch.allclose(adapter._encode(obs), adapter._encode(shuffled), atol=1e-6)


def test_point_cloud_tokenizer_is_permutation_invariant_and_shaped():
    torch.manual_seed(0)
    tokenizer = PointCloudTokenizer(width=16, num_tokens=3, hidden=32)
    points = torch.randn(2, 50, 6)
    tokens = tokenizer(points)
    assert tokens.shape == (2, 3, 16)
    assert torch.allclose(tokens, tokenizer(points[:, torch.randperm(50)]), atol=1e-6)
    with pytest.raises(ValueError, match=r"\[B, N, 6\]"):
        tokenizer(torch.randn(2, 1, 50, 6))


# ---- down-sampling and cropping -------------------------------------------------------------


def test_fps_spreads_points_over_the_cloud():
    line = torch.zeros(10, 6)
    line[:, 0] = torch.arange(10.0)
    assert farthest_point_indices(line[:, :3], 3).tolist() == [0, 9, 4]
    clusters = torch.cat([torch.randn(20, 6) * 0.01, torch.randn(20, 6) * 0.01 + 5.0])
    picked = farthest_point_sample(clusters, 2)
    assert (picked[:, 0] > 2.5).sum() == 1  # one point from each cluster


def test_fps_keeps_batch_axes_and_picks_distinct_points():
    cloud = torch.randn(2, 3, 40, 6)
    index = farthest_point_indices(cloud[..., :3], 16)
    assert index.shape == (2, 3, 16)
    assert all(len(set(row.tolist())) == 16 for row in index.view(-1, 16))
    sampled = farthest_point_sample(cloud, 16)
    assert torch.equal(sampled[1, 2], cloud[1, 2, index[1, 2]])


def test_random_sample_draws_without_replacement_and_pads_short_clouds():
    cloud = torch.arange(30.0).view(1, 5, 6).expand(2, 5, 6).contiguous()
    cloud = torch.cat([cloud, cloud + 100], dim=1)  # [2, 10, 6], rows distinct
    gen = torch.Generator().manual_seed(0)
    picked = random_sample(cloud, 7, generator=gen)
    assert picked.shape == (2, 7, 6)
    for b in range(2):
        rows = {tuple(r.tolist()) for r in picked[b]}
        assert len(rows) == 7 and rows <= {tuple(r.tolist()) for r in cloud[b]}
    padded = random_sample(cloud, 13, generator=torch.Generator().manual_seed(0))
    assert {tuple(r.tolist()) for r in padded[0]} == {tuple(r.tolist()) for r in cloud[0]}
    again = random_sample(cloud, 7, generator=torch.Generator().manual_seed(0))
    assert torch.equal(picked, again)


def test_crop_keeps_exactly_the_points_inside_the_workspace():
    cloud = torch.tensor(
        [
            [0.0, 0.0, 0.0, 1, 1, 1],
            [2.0, 0.0, 0.0, 0, 0, 0],
            [0.5, -0.5, 1.0, 0, 1, 0],
            [0.5, 0.5, -0.1, 0, 0, 1],
        ]
    )
    kept = crop_to_workspace(cloud, low=(-1, -1, 0), high=(1, 1, 1))
    assert torch.equal(kept, cloud[[0, 2]])
    assert workspace_mask(cloud.expand(3, 4, 6), (-1, -1, 0), (1, 1, 1)).shape == (3, 4)
    with pytest.raises(ValueError, match="low <= high"):
        workspace_mask(cloud, (1, 1, 1), (0, 0, 0))
    with pytest.raises(ValueError, match="one cloud"):
        crop_to_workspace(cloud.unsqueeze(0), (-1, -1, 0), (1, 1, 1))
