import pytest
import torch

from hvd_adapters.hierarchy import PRESETS, ActionHierarchy, HierarchyError, resolve_hierarchy


def test_r1_preset_layout():
    h = PRESETS["r1_21dof"].validate(21)
    assert h.names == ("base", "torso", "arms")
    assert h.levels[0].dims == (0, 1, 2)
    assert h.levels[1].dims == (3, 4, 5, 6)
    assert h.levels[2].dims == tuple(range(7, 21))


def test_behavior_preset_is_inclusive_ranges():
    h = PRESETS["behavior_r1_23"].validate(23)
    assert [len(lvl.dims) for lvl in h.levels] == [3, 4, 16]


def test_flat_is_one_level():
    h = resolve_hierarchy("flat", 5)
    assert h.num_levels == 1 and h.levels[0].dims == tuple(range(5))


def test_reordering_keeps_groups():
    h = PRESETS["r1_21dof"].reordered(["torso", "arms", "base"])
    assert h.names == ("torso", "arms", "base")
    assert h.levels[2].dims == (0, 1, 2)
    with pytest.raises(HierarchyError, match="must name each level once"):
        PRESETS["r1_21dof"].reordered(["torso", "arms"])


def test_missing_dim_is_refused():
    with pytest.raises(HierarchyError, match=r"action dims \[20\] belong to no level"):
        resolve_hierarchy({"a": "0:10", "b": "10:20"}, 21)


def test_repeated_dim_is_refused():
    with pytest.raises(HierarchyError, match="action dim 5 is in both level 'a' and level 'b'"):
        ActionHierarchy.from_groups({"a": "0:6", "b": "5:21"})


def test_overrun_is_refused():
    with pytest.raises(HierarchyError, match=r"uses action dims \[21, 22\]"):
        PRESETS["behavior_r1_23"].validate(21)


def test_ignored_dims_cover_padding():
    h = ActionHierarchy.from_groups({"a": [0, 1], "b": [3]}, ignored=[2]).validate(4)
    assert h.level_of_dim(4).tolist() == [0, 0, -1, 1]


def test_dict_round_trip():
    h = PRESETS["r1_21dof"]
    assert ActionHierarchy.from_dict(h.to_dict()) == h


def test_unknown_preset_names_known_ones():
    with pytest.raises(HierarchyError, match="known: "):
        resolve_hierarchy("r2d2", 21)


def test_level_of_dim():
    lod = PRESETS["r1_21dof"].level_of_dim(21)
    assert torch.equal(lod[:7], torch.tensor([0, 0, 0, 1, 1, 1, 1]))
    assert (lod[7:] == 2).all()
