"""Recipes: YAML files of settings (HVDConfig's, with the short forms `policy: NAME`, `dataset:
NAME`).

A recipe is data, never code: read with yaml.safe_load, validated by HVDConfig.from_dict
(unknown keys and wrong types are refused with the allowed values), overridable from the
command line with `--set key=value` or `--key=value`. `base: FILE` (or a list of files) names
recipes it starts from, resolved relative to the recipe's own folder; its own keys then
override theirs (mappings such as policy_options and critic merge key by key; a hierarchy is
replaced whole). A base is only ever another YAML file: nothing is imported.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from hvd_adapters.adapter import get_adapter_class, registered_adapters
from hvd_adapters.config import (
    ConfigError,
    HVDConfig,
    normalize_settings,
    typed_fields,
)

BASE_KEY = "base"
RECIPE_KEYS = ("policy", "dataset", BASE_KEY)  # a recipe's keys besides HVDConfig's fields
REPLACED_WHOLE = ("hierarchy",)  # a later layer's value replaces, never merges into, these


class DuplicateKeyError(ValueError):
    """A YAML mapping that gives one key twice."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (safe_load keeps the last
    silently, so one of the two settings would be lost)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise DuplicateKeyError(f"the key {key!r} is given twice (lines {seen[key] + 1} "
                                        f"and {key_node.start_mark.line + 1}); keep one")
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep)


def _read_yaml(text: str):
    """One YAML document, read by the safe loader that refuses a key given twice."""
    loader = _UniqueKeyLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def load_recipe(path: str | Path | None, _inheriting: tuple[Path, ...] = ()) -> dict:
    """The recipe's settings, its `base:` recipes merged under them."""
    if path is None:
        return {}
    file = Path(path)
    if not file.is_file():
        via = f" (the base of {_inheriting[-1]})" if _inheriting else ""
        what = (f"is a folder, not a recipe file (a YAML file; e.g. {file / 'hvd.yaml'})"
                if file.is_dir() else "does not exist")
        raise ConfigError(f"recipe {path}{via} {what}")
    try:
        data = _read_yaml(file.read_text()) or {}
    except DuplicateKeyError as err:
        raise ConfigError(f"recipe {path}: {err}") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"recipe {path} is not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"recipe {path} must be a mapping of settings, got {type(data).__name__}")
    bases = data.pop(BASE_KEY, None)
    if bases is None:
        return data
    if isinstance(bases, str):
        bases = [bases]
    if not isinstance(bases, list) or not all(isinstance(b, str) for b in bases):
        raise ConfigError(f"recipe {path}: {BASE_KEY} must name a recipe file (relative to "
                          f"{file.parent}) or a list of them, got {bases!r}")
    here = file.resolve()
    merged: dict = {}
    for base in bases:
        base_file = (file.parent / base).resolve()
        if base_file in (*_inheriting, here):
            chain = " -> ".join(str(p) for p in (*_inheriting, here, base_file))
            raise ConfigError(f"recipe {path}: {BASE_KEY} {base!r} inherits from itself ({chain})")
        merged = merge_settings(merged, load_recipe(base_file, (*_inheriting, here)))
    return merge_settings(merged, data)


def parse_overrides(items: list[str]) -> dict:
    """--set key=value (value parsed as YAML: numbers, bools, lists, dicts)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: write key=value")
        key, value = item.split("=", 1)
        target = out
        parts = key.split(".")
        for part in parts[:-1]:
            target = target.setdefault(part, {})
            if not isinstance(target, dict):
                raise ConfigError(f"--set {item!r}: {part} is given both as a value and as a "
                                  "mapping")
        try:
            target[parts[-1]] = yaml.safe_load(value)
        except yaml.YAMLError as err:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML ({err})") from err
    return out


def merge_settings(base: dict, extra: dict, top: bool = True) -> dict:
    out = dict(base)
    for key, value in extra.items():
        both_dicts = isinstance(value, dict) and isinstance(out.get(key), dict)
        if both_dicts and not (top and key in REPLACED_WHOLE):
            out[key] = merge_settings(out[key], value, top=False)
        else:
            out[key] = value
    return out


def layer_settings(layers: list[tuple[dict, str]]) -> tuple[dict, dict]:
    """Settings trees, later ones winning, each read with HVDConfig's and the short names
    (normalize_settings) first; and {nested name: the name written} for messages."""
    tree: dict = {}
    shown: dict = {}
    for layer, where in layers:
        normal, names = normalize_settings(layer, where)
        tree = merge_settings(tree, normal)
        shown.update(names)
    return tree, shown


def resolve_config(recipe: str | None, overrides: list[str], policy_flag: str | None,
                   dataset_flag: str | None, extra: list[tuple[dict, str]] = ()) -> HVDConfig:
    """The run's config from a recipe, --set overrides, `extra` layers (--key=value, --out,
    ...) and the --policy / --dataset flags, in that order of precedence (the last wins)."""
    where = recipe or "settings"
    layers = [(load_recipe(recipe), where), (parse_overrides(overrides), "--set"), *extra]
    if policy_flag:
        layers.append(({"policy": {"type": policy_flag}}, "--policy"))
    if dataset_flag:
        layers.append(({"dataset": {"root": dataset_flag}}, "--dataset"))
    tree, shown = layer_settings(layers)
    # every mistyped or unknown key first: a misspelt `polcy:` is named, not "no policy given"
    typed_fields(HVDConfig, tree, where, also_allowed=RECIPE_KEYS, shown=shown)
    policy = tree.get("policy", {})
    if policy.get("path") and not policy.get("type"):
        policy["type"] = f"lerobot:{policy['path']}"  # LeRobot's --policy.path alone
    if not policy.get("type"):
        raise ConfigError(f"no policy given; pass --policy, one of {sorted(registered_adapters())}")
    get_adapter_class(policy["type"])  # an unknown name fails here, listing the registered ones
    if not tree.get("dataset", {}).get("root"):
        raise ConfigError("no dataset given; pass --dataset PATH (or wb50, wb50-sim, toy)")
    return HVDConfig.from_dict(tree, where=where, shown=shown)
