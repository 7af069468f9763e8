"""Recipes: YAML files of settings (HVDConfig fields plus `policy` and `dataset`).

A recipe is data, never code: read with yaml.safe_load, validated by HVDConfig.from_dict
(unknown keys and wrong types are refused with the allowed values), overridable from the
command line with `--set key=value`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from hvd_adapters.adapter import get_adapter_class, registered_adapters
from hvd_adapters.config import ConfigError, HVDConfig

RECIPE_KEYS = ("policy", "dataset")  # a recipe's keys besides HVDConfig's fields


def load_recipe(path: str | None) -> dict:
    if path is None:
        return {}
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"recipe {path} does not exist")
    try:
        data = yaml.safe_load(file.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"recipe {path} is not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"recipe {path} must be a mapping of settings, got {type(data).__name__}")
    return data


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
        target[parts[-1]] = yaml.safe_load(value)
    return out


def merge_settings(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        both_dicts = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = merge_settings(out[key], value) if both_dicts else value
    return out


def resolve_settings(recipe: str | None, overrides: list[str], policy_flag: str | None,
                     dataset_flag: str | None) -> tuple[str, str, HVDConfig, dict]:
    """(policy, dataset, config, settings) from a recipe, --set overrides and CLI flags."""
    loaded = load_recipe(recipe)
    settings = merge_settings(loaded, parse_overrides(overrides))
    policy = policy_flag or settings.pop("policy", None)
    settings.pop("policy", None)
    dataset = dataset_flag or settings.pop("dataset", None)
    settings.pop("dataset", None)
    where = recipe or "settings"
    known = {f.name for f in dataclasses.fields(HVDConfig)}
    if set(settings) - known:  # before "no policy given": a misspelt `polcy:` is named
        HVDConfig.from_dict(settings, where=where, also_allowed=RECIPE_KEYS)
    if not policy:
        raise ConfigError(f"no policy given; pass --policy, one of {sorted(registered_adapters())}")
    get_adapter_class(policy)  # an unknown name fails here, listing the registered ones
    if not dataset:
        raise ConfigError("no dataset given; pass --dataset PATH (or wb50, wb50-sim, toy)")
    config = HVDConfig.from_dict(settings, where=where, also_allowed=RECIPE_KEYS)
    return policy, dataset, config, settings


