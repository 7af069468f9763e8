"""Property-based fuzzing of bad inputs: a small valid dataset, recipe and
checkpoint, damaged at random (truncation, byte flips, dropped files, NaN/inf in any column,
bad source values, unknown or mistyped settings); every case must exit 2 with a one-line
`hvd-wrap: error: ...`, no traceback, and nothing written under --out.

In-process (`hvd_adapters.cli.main`), on a 5-episode toy dataset; ~240 cases in all."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.cli import main

FAST = ["--set", "critic_preset=tiny", "--set", "critic_chunk_size=4", "--set",
        "critic_batch_size=8",
        "--set", "policy_batch_size=4", "--set", "policy_options.preset=tiny",
        "--set", "progress=false", "--set", "critic_steps=1", "--set", "policy_steps=1"]
SETTINGS = dict(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


@pytest.fixture(scope="module")
def small_root(tmp_path_factory):
    from hvd_adapters.data.toy import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("fuzz") / "toy", episodes=(2, 1, 2), seed=3)


@pytest.fixture(scope="module")
def small_run(small_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzz") / "run"
    assert main(["--policy", "dp", "--dataset", str(small_root), *FAST, "--out", str(out)]) == 0
    return out


def _refused(capsys, args: list[str], out: Path) -> str:
    code = main(args)
    captured = capsys.readouterr()
    assert code == 2, (args, captured.err[-2000:])
    assert "Traceback" not in captured.err and "hvd-wrap: error: " in captured.err
    assert not out.exists(), f"{out} was written"
    return captured.err


# ---- settings: unknown keys, wrong types, bad values -----------------------------------------
_WORD = st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12)
_NOT_INT = st.one_of(_WORD, st.floats(allow_nan=True).map(lambda x: x + 0.5),
                     st.lists(st.integers(), max_size=3))
_BAD_SETTING = st.one_of(
    _WORD.filter(lambda w: w not in _fields()).map(lambda w: f"{w}=1"),  # unknown key
    st.tuples(st.sampled_from(["critic_steps", "policy_steps", "critic_chunk_size", "seed",
                               "critic_batch_size", "save_freq", "keep_last"]), _NOT_INT)
    .map(lambda kv: f"{kv[0]}={json.dumps(kv[1])}"),  # mistyped int
    st.tuples(st.sampled_from(["critic_chunk_size", "critic_batch_size", "policy_batch_size"]),
              st.integers(-5, 0)).map(lambda kv: f"{kv[0]}={kv[1]}"),
    st.tuples(st.sampled_from(["critic_steps", "keep_last", "log_freq"]),
              st.integers(-99, -1)).map(lambda kv: f"{kv[0]}={kv[1]}"),
    st.tuples(st.sampled_from(["method", "stats_from", "critic_preset", "policy.device"]), _WORD)
    .map(lambda kv: f"{kv[0]}={kv[1]}zz"),  # not one of the allowed values
    st.tuples(st.sampled_from(["alpha", "target_ema_rate", "gamma"]), st.floats(-10, 0))
    .map(lambda kv: f"{kv[0]}={kv[1]}"),
    _WORD.filter(lambda w: w not in _critic_fields()).map(lambda w: f"critic.{w}=1"),
    st.sampled_from(["width", "depth", "num_heads"]).map(lambda k: f"critic.{k}=abc"),
    st.sampled_from(["{a: '0:3'}", "{a: '0:12', b: '10:21'}", "{a: 'x:y', b: '3:21'}",
                     "{levels: [{name: a}]}", "{a: '0:21', ignored: [5]}", "nope"])
    .map(lambda h: f"hierarchy={h}"),
    st.sampled_from(["diffusion.horizon=abc", "diffusion.foo=1", "nope=1"])
    .map(lambda o: f"policy_options.{o}"),
)


def _fields() -> set[str]:
    """Every top-level key `hvd-wrap train` accepts: HVDConfig's fields (policy, dataset
    and LeRobot's `output_dir`, `save_freq`, ... included), so that the unknown-key strategy
    never draws a known one."""
    import dataclasses

    from hvd_adapters.config import HVDConfig

    return {f.name for f in dataclasses.fields(HVDConfig)}


def _critic_fields() -> set[str]:
    from hvd_adapters.critics.networks import CriticConfig

    return set(CriticConfig().to_dict())


@settings(max_examples=120, **SETTINGS)
@given(setting=_BAD_SETTING, in_recipe=st.booleans())
def test_fuzz_bad_settings(small_root, tmp_path_factory, capsys, setting, in_recipe):
    tmp_path = tmp_path_factory.mktemp("case")
    out = tmp_path / "never"
    args = ["--policy", "dp", "--dataset", str(small_root)]
    if in_recipe:  # the fast settings and the bad one as a recipe (no --set to override it)
        import yaml

        from hvd_adapters.recipes import merge_settings, parse_overrides

        tree = merge_settings(parse_overrides(FAST[1::2]), parse_overrides([setting]))
        recipe = tmp_path / "recipe.yaml"
        recipe.write_text(yaml.safe_dump(tree))
        args += ["--recipe", str(recipe)]
    else:
        args += [*FAST, "--set", setting]
    _refused(capsys, [*args, "--out", str(out)], out)


# ---- datasets: damaged files, NaN/inf, bad sources, missing columns ---------------------------
_DATASET_DAMAGE = st.one_of(
    st.tuples(st.just("cut"), st.floats(0.02, 0.98)),
    st.tuples(st.just("flip_header"), st.integers(0, 3)),
    st.tuples(st.just("drop_file"), st.sampled_from(["data", "meta/info.json"])),
    st.tuples(st.just("nonfinite"), st.tuples(
        st.sampled_from(["action", "observation.state", "next.reward"]),
        st.integers(0, 10_000), st.integers(0, 100),
        st.sampled_from([float("nan"), float("inf"), float("-inf")]))),
    st.tuples(st.just("source"), st.sampled_from([-1, 3, 7, 255])),
    st.tuples(st.just("drop_column"), st.sampled_from(["action", "observation.state",
                                                       "next.reward", "source"])),
    st.tuples(st.just("info_json"), st.floats(0.05, 0.95)),
)


def _damage_dataset(root: Path, damage) -> None:
    kind, arg = damage
    data_file = next((root / "data").rglob("*.parquet"))
    if kind == "cut":
        raw = data_file.read_bytes()
        data_file.write_bytes(raw[: int(len(raw) * arg)])
    elif kind == "flip_header":  # the footer: its length or the magic that ends the file
        raw = bytearray(data_file.read_bytes())  # (readers never check the leading magic)
        raw[[-1, -2, -5, -6][arg]] ^= 0x5A
        data_file.write_bytes(bytes(raw))
    elif kind == "drop_file":
        (data_file if arg == "data" else root / arg).unlink()
    elif kind == "info_json":
        info = root / "meta" / "info.json"
        raw = info.read_bytes()
        info.write_bytes(raw[: int(len(raw) * arg)])
    else:
        frame = pd.read_parquet(data_file)
        if kind == "nonfinite":
            column, row, dim, value = arg
            row = row % len(frame)
            cell = frame.at[row, column]
            if isinstance(cell, np.ndarray):
                cell = cell.copy()
                cell[dim % len(cell)] = value
                frame.at[row, column] = cell
            else:
                frame.loc[row, column] = value
        elif kind == "source":
            frame.loc[len(frame) // 2, "source"] = arg
        elif kind == "drop_column":
            frame = frame.drop(columns=[arg])
            info_file = root / "meta" / "info.json"
            info = json.loads(info_file.read_text())
            del info["features"][arg]
            info_file.write_text(json.dumps(info, indent=4))
        frame.to_parquet(data_file)


@settings(max_examples=70, **SETTINGS)
@given(damage=_DATASET_DAMAGE)
def test_fuzz_damaged_dataset(small_root, tmp_path_factory, capsys, damage):
    work = tmp_path_factory.mktemp("case")
    root = work / "data"
    shutil.copytree(small_root, root)
    _damage_dataset(root, damage)
    out = work / "never"
    _refused(capsys, ["--policy", "dp", "--dataset", str(root), *FAST, "--out", str(out)], out)


# ---- checkpoints: truncation, byte flips, dropped files ---------------------------------------
_CHECKPOINT_DAMAGE = st.tuples(st.sampled_from(["cut", "flip", "drop"]), st.integers(0, 10_000),
                               st.floats(0.0, 0.99), st.sampled_from(["export", "eval", "explain"]))


@settings(max_examples=50, **SETTINGS)
@given(damage=_CHECKPOINT_DAMAGE)
def test_fuzz_damaged_checkpoint(small_run, tmp_path_factory, capsys, damage):
    kind, pick, where, command = damage
    work = tmp_path_factory.mktemp("case")
    run = work / "run"
    shutil.copytree(small_run, run, symlinks=True)
    last = ckpt.last_checkpoint(run)
    files = sorted(p for p in last.rglob("*") if p.is_file() and p.name != ckpt.CHECKSUMS)
    target = files[pick % len(files)]
    raw = bytearray(target.read_bytes())
    if kind == "cut":
        target.write_bytes(bytes(raw[: int(len(raw) * where)]))
    elif kind == "flip":
        raw[int(len(raw) * where)] ^= 0xA5
        target.write_bytes(bytes(raw))
    else:
        target.unlink()
    out = work / "never"
    args = {"export": ["export", str(run), "--out", str(out)],
            "eval": ["eval", "--policy-checkpoint", str(run), "--episodes", "1", "--workers", "1",
                     "--out", str(out)],
            "explain": ["explain", str(run), "--episode", "0"]}[command]
    err = _refused(capsys, args, out)
    assert f"checkpoint {last} is damaged: {target}" in err, err
    assert not (run / "explain").exists()
