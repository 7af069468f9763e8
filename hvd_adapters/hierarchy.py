"""ActionHierarchy: the one place that knows which action dim belongs to which body part.

A hierarchy is an ordered list of named, disjoint groups of action indices (levels). HVD's critic
predicts one Q value per level (Q_i sees levels 1..i; docs/ARCHITECTURE.md "The method, precisely",
item 2) and the policy loss weights every action dim by the weight of its level (Eq. 8). The order
of the levels is the decomposition order (paper Table 15), so a re-ordering is just another
hierarchy.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import torch


class HierarchyError(ValueError):
    """A hierarchy that does not fit the action space it is used with."""


def _parse_indices(spec: object, name: str) -> tuple[int, ...]:
    """Accept [start, stop) as "0:3", a (start, stop) pair written as {"start":..,"stop":..},
    an explicit list of ints, or "0-2" (inclusive, as the paper writes the BEHAVIOR groups)."""
    if isinstance(spec, str):
        text = spec.strip()
        try:
            if ":" in text:
                lo, hi = text.split(":", 1)
                return tuple(range(int(lo), int(hi)))
            if "-" in text.lstrip("-"):
                lo, hi = text.split("-", 1)
                return tuple(range(int(lo), int(hi) + 1))
        except ValueError:
            pass
        raise HierarchyError(
            f"level {name!r}: cannot read indices {spec!r}; write 'start:stop' (stop excluded), "
            "'first-last' (both included) or a list of ints"
        )
    if isinstance(spec, range):
        return tuple(spec)
    if isinstance(spec, Mapping):
        try:
            return tuple(range(int(spec["start"]), int(spec["stop"])))
        except (KeyError, TypeError, ValueError) as err:
            raise HierarchyError(f"level {name!r}: {spec!r} needs int 'start' and 'stop'") from err
    if isinstance(spec, Iterable):
        out = []
        for item in spec:
            if isinstance(item, bool) or not isinstance(item, int):
                raise HierarchyError(f"level {name!r}: index {item!r} is not an int")
            out.append(item)
        return tuple(out)
    raise HierarchyError(f"level {name!r}: cannot read indices {spec!r}")


@dataclass(frozen=True)
class Level:
    name: str
    dims: tuple[int, ...]


@dataclass(frozen=True)
class ActionHierarchy:
    """Ordered, named, disjoint groups of action dims.

    `ignored` lists dims that belong to no level (e.g. padding); they get weight 1 in the
    policy loss (they are still imitated) but no critic token.
    """

    levels: tuple[Level, ...]
    ignored: tuple[int, ...] = field(default=())

    @classmethod
    def from_groups(
        cls, groups: Mapping[str, object] | Sequence[tuple[str, object]], ignored: object = ()
    ) -> ActionHierarchy:
        if isinstance(groups, Mapping) and "ignored" in groups:
            # the plain {name: dims} form: 'ignored' lists dims of no level, it is not a level
            if ignored:
                raise HierarchyError("'ignored' is given twice (as a key and as the argument)")
            groups = dict(groups)
            ignored = groups.pop("ignored")
            if ignored is None:
                ignored = ()
        items = groups.items() if isinstance(groups, Mapping) else groups
        levels = tuple(Level(str(name), _parse_indices(spec, str(name))) for name, spec in items)
        ignored_dims = _parse_indices(ignored, "ignored") if ignored else ()
        if not levels:
            raise HierarchyError("a hierarchy needs at least one level")
        names = [lvl.name for lvl in levels]
        if len(set(names)) != len(names):
            raise HierarchyError(f"level names repeat: {names}")
        for lvl in levels:
            if not lvl.dims:
                raise HierarchyError(f"level {lvl.name!r} holds no action dims")
        seen: dict[int, str] = {}
        for lvl in levels:
            for d in lvl.dims:
                if d in seen:
                    raise HierarchyError(
                        f"action dim {d} is in both level {seen[d]!r} and level {lvl.name!r}; "
                        "each dim must belong to exactly one level"
                    )
                seen[d] = lvl.name
        for d in ignored_dims:
            if d in seen:
                raise HierarchyError(f"action dim {d} is both ignored and in level {seen[d]!r}")
        return cls(levels=levels, ignored=tuple(ignored_dims))

    @classmethod
    def flat(cls, action_dim: int, name: str = "all") -> ActionHierarchy:
        """One level holding every dim: the paper's "HVD w/o hierarchy" (Table 2)."""
        return cls.from_groups({name: range(action_dim)})

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(lvl.name for lvl in self.levels)

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    @property
    def action_dim(self) -> int:
        dims = [d for lvl in self.levels for d in lvl.dims] + list(self.ignored)
        return max(dims) + 1

    def validate(self, action_dim: int) -> ActionHierarchy:
        """Every index in [0, action_dim) covered exactly once (by a level or `ignored`)."""
        covered = [d for lvl in self.levels for d in lvl.dims] + list(self.ignored)
        over = sorted(d for d in covered if d < 0 or d >= action_dim)
        if over:
            raise HierarchyError(
                f"hierarchy uses action dims {over} but the action has {action_dim} dims "
                f"(valid: 0..{action_dim - 1}); fix the level ranges or pick another preset. "
                + how_to_give_a_hierarchy(action_dim)
            )
        missing = sorted(set(range(action_dim)) - set(covered))
        if missing:
            raise HierarchyError(
                f"action dims {missing} belong to no level; add them to a level or list them "
                "under 'ignored'. " + how_to_give_a_hierarchy(action_dim)
            )
        return self

    def layout(self) -> str:
        """'base 0:3, torso 3:7, arms 7:21' (`hvd-wrap list`, error messages)."""
        parts = [f"{lvl.name} {_dims_text(lvl.dims)}" for lvl in self.levels]
        if self.ignored:
            parts.append(f"ignored {_dims_text(self.ignored)}")
        return ", ".join(parts)

    def reordered(self, order: Sequence[str]) -> ActionHierarchy:
        """The same groups in another decomposition order (paper Table 15)."""
        by_name = {lvl.name: lvl for lvl in self.levels}
        if sorted(order) != sorted(by_name):
            raise HierarchyError(
                f"order {list(order)} must name each level once; levels are {list(by_name)}"
            )
        return ActionHierarchy(levels=tuple(by_name[n] for n in order), ignored=self.ignored)

    def level_of_dim(self, action_dim: int) -> torch.Tensor:
        """Long tensor [action_dim]: the level index of every dim, -1 for ignored dims."""
        out = torch.full((action_dim,), -1, dtype=torch.long)
        for i, lvl in enumerate(self.levels):
            out[list(lvl.dims)] = i
        return out

    def to_dict(self) -> dict:
        return {
            "levels": [{"name": lvl.name, "dims": list(lvl.dims)} for lvl in self.levels],
            "ignored": list(self.ignored),
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> ActionHierarchy:
        form = "the {levels: [{name: .., dims: ..}, ...], ignored: [...]} form"
        if "levels" not in data:
            raise HierarchyError(f"a hierarchy needs a 'levels' list of {{name, dims}} ({form})")
        unknown = sorted(str(k) for k in data if k not in ("levels", "ignored"))
        if unknown:
            raise HierarchyError(f"hierarchy: unknown key(s) {unknown} in {form}")
        levels = data["levels"]
        if not isinstance(levels, list) or not all(
                isinstance(lvl, Mapping) and {"name", "dims"} <= set(lvl) for lvl in levels):
            raise HierarchyError(f"hierarchy: 'levels' must be a list of {{name, dims}} "
                                 f"({form}), got {levels!r}")
        return cls.from_groups([(lvl["name"], lvl["dims"]) for lvl in levels],
                               data.get("ignored") or ())


def _dims_text(dims: Sequence[int]) -> str:
    """'0:3' for a run of consecutive dims (stop excluded, as the settings write it), else the
    list."""
    dims = list(dims)
    if dims and dims == list(range(dims[0], dims[-1] + 1)):
        return f"{dims[0]}:{dims[-1] + 1}"
    return str(dims)


def example_hierarchy(action_dim: int) -> dict[str, str]:
    """A two-level hierarchy for an action of `action_dim` dims: the first min(3, D - 1) dims (a
    mobile base), then the rest (an arm)."""
    split = min(3, action_dim - 1)
    return {"base": f"0:{split}", "arm": f"{split}:{action_dim}"}


def how_to_give_a_hierarchy(action_dim: int) -> str:
    """The fix for a hierarchy that does not fit, for this action size: the exact lines."""
    flat = "--set hierarchy=flat (one level: HVD without the hierarchy)"
    if action_dim < 2:
        return f"An action of {action_dim} dim has one level only: {flat}."
    example = example_hierarchy(action_dim)
    as_yaml = "{" + ", ".join(f"{name}: '{dims}'" for name, dims in example.items()) + "}"
    return (
        f"Name your robot's parts, which action dims form each (0..{action_dim - 1}), in "
        f'decomposition order, e.g. --set "hierarchy={as_yaml}" (\'start:stop\' excludes stop, '
        "'first-last' includes both, or a list of dims; an ignored: [...] key lists dims of no "
        f"level), or {flat}. In a recipe: hierarchy: {as_yaml}; in Python: "
        f"wrap_policy(..., hierarchy={example})."
    )


DEFAULT_PRESET = "r1_21dof"  # HVDConfig.hierarchy's default

PRESETS: dict[str, ActionHierarchy] = {
    # Galaxea R1 as in WB-50 and our simulator: holonomic base, 4-joint torso, two 6-DoF arms
    # with grippers.
    "r1_21dof": ActionHierarchy.from_groups({"base": "0:3", "torso": "3:7", "arms": "7:21"}),
    # BEHAVIOR-1K's R1 action layout (paper App. D.6): 23 dims.
    "behavior_r1_23": ActionHierarchy.from_groups({"base": "0-2", "torso": "3-6", "arms": "7-22"}),
}


def resolve_hierarchy(spec: object, action_dim: int) -> ActionHierarchy:
    """A preset name, "flat", a mapping {name: indices}, a dict from `to_dict`, or an
    ActionHierarchy; always validated against `action_dim`."""
    if isinstance(spec, ActionHierarchy):
        hierarchy = spec
    elif spec is None or spec == "flat":
        hierarchy = ActionHierarchy.flat(action_dim)
    elif isinstance(spec, str):
        if spec not in PRESETS:
            raise HierarchyError(
                f"unknown hierarchy preset {spec!r}; known: {sorted(PRESETS)} or 'flat'. "
                + how_to_give_a_hierarchy(action_dim)
            )
        hierarchy = PRESETS[spec]
        if hierarchy.action_dim != action_dim:
            # the usual first failure on a robot other than R1: the default preset
            default = " (the default)" if spec == DEFAULT_PRESET else ""
            raise HierarchyError(
                f"hierarchy preset {spec!r}{default} is {hierarchy.layout()}: "
                f"{hierarchy.action_dim} action dims, but this dataset's action has "
                f"{action_dim}. " + how_to_give_a_hierarchy(action_dim)
            )
    elif isinstance(spec, Mapping) and "levels" in spec:
        hierarchy = ActionHierarchy.from_dict(spec)
    elif isinstance(spec, Mapping):
        hierarchy = ActionHierarchy.from_groups(spec)
    else:
        raise HierarchyError(f"cannot read a hierarchy from {spec!r}")
    return hierarchy.validate(action_dim)
