"""Reliability, the minor cases: a misspelt recipe key is named with its close match,
mistyped values are reported together with unknown keys, bad dataset values name the column,
dim, episode and frame, a resumed run's summary keeps the hierarchy order, and expert episodes
all skipped as short are said to be so."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.cli import main
from hvd_adapters.config import ConfigError, HVDConfig
from hvd_adapters.data.offline import DatasetError, validate
from hvd_adapters.hierarchy import PRESETS
from hvd_adapters.recipes import resolve_config
from hvd_adapters.report import _in_hierarchy_order

TINY = ["--set", "critic_preset=tiny", "--set", "critic_chunk_size=4", "--set",
        "critic_batch_size=16",
        "--set", "policy_batch_size=8", "--set", "policy_options.preset=tiny",
        "--set", "progress=false", "--set", "log_freq=1"]


def _recipe(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "recipe.yaml"
    path.write_text(text)
    return path


# ---- 1. a misspelt top-level key ------------------------------------------------------------
def test_misspelt_policy_key_is_named_with_its_close_match(tmp_path, capsys):
    recipe = _recipe(tmp_path, "polcy: dp\ndataset: toy\n")
    out = tmp_path / "never"
    assert main(["--recipe", str(recipe), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert (f"hvd-wrap: error: {recipe}: unknown setting(s) ['polcy'] (did you mean: 'polcy' -> "
            "'policy'?); allowed: [") in err
    assert "no policy given" not in err and not out.exists()


def test_misspelt_keys_suggest_close_matches_only(tmp_path):
    recipe = _recipe(tmp_path,
                     "policy: dp\ndatset: toy\ncritic_chunk_sise: 4\n_target_: os.system\n")
    with pytest.raises(ConfigError) as err:
        resolve_config(str(recipe), [], None, None)
    assert (f"{recipe}: unknown setting(s) ['_target_', 'critic_chunk_sise', 'datset'] "
            "(did you mean: 'critic_chunk_sise' -> 'critic_chunk_size', 'datset' -> "
            "'dataset'?); allowed: [") in str(err.value)
    with pytest.raises(ConfigError, match=r"\['polcy'\] \(did you mean: 'polcy' -> 'policy'\?\)"):
        resolve_config(None, ["polcy=dp"], None, "toy")


# ---- 2. mistyped values and unknown keys in one message ---------------------------------------
def test_mistyped_value_is_reported_with_unknown_keys(tmp_path):
    recipe = _recipe(tmp_path, "policy: dp\ndataset: toy\ncritic_steps: many\ncritc_lr: 1\n"
                               "alpha: [1, 2]\n")
    with pytest.raises(ConfigError) as err:
        resolve_config(str(recipe), [], None, None)
    text = str(err.value)
    assert text.startswith(f"{recipe}: critic_steps must be int, got 'many' (str); alpha must be "
                           "float, got [1, 2] (list); unknown setting(s) ['critc_lr'] (did you "
                           "mean: 'critc_lr' -> 'critic_lr'?); allowed: [")
    with pytest.raises(ConfigError, match=r"^settings: seed must be int, got 'x' \(str\); "
                                          r"unknown setting\(s\) \['sed'\]"):
        resolve_config(None, ["seed=x", "sed=1"], "dp", "toy")


def test_from_dict_still_reports_one_problem_alone():
    with pytest.raises(ConfigError, match=r"^settings: critic_steps must be int, got .x. \(str\)$"):
        HVDConfig.from_dict({"critic_steps": "x"})
    with pytest.raises(ConfigError, match=r"^settings: unknown setting\(s\) \[.zzz.\]; allowed:"):
        HVDConfig.from_dict({"zzz": 1})


# ---- 3. bad dataset values name the column, dim, episode and frame ------------------------------
def _copy(data):
    from dataclasses import replace

    return replace(data, action=data.action.clone(), state=data.state.clone(),
                   reward=data.reward.clone(), source=data.source.clone())


def test_inf_in_actions_names_the_dim(toy_data):
    data = _copy(toy_data)
    row = int(data.episode_start[2]) + 3
    data.action[row, 5] = float("inf")
    data.action[row, 9] = float("nan")
    name = data.episode_name(2)
    with pytest.raises(DatasetError) as err:
        validate(data)
    assert (f"action holds NaN or inf in 1 frame(s) of 1 episode(s), first in {name} at frame 3, "
            "dim 5 (inf); clean those values or drop the episode(s) from the dataset"
            ) in str(err.value)
    data = _copy(toy_data)
    data.reward[row] = float("-inf")
    with pytest.raises(DatasetError, match=f"next.reward holds .* first in {name} at frame 3 "
                                           r"\(-inf\); clean"):
        validate(data)


def test_bad_source_names_the_episode_and_frame(toy_data):
    data = _copy(toy_data)
    start = int(data.episode_start[4])
    data.source[start + 2:int(data.episode_end[4])] = 7
    data.source[int(data.episode_start[9]) + 1] = 3
    frames = int((data.source == 7).sum()) + 1
    with pytest.raises(DatasetError) as err:
        validate(data)
    assert (f"feature 'source' holds [3, 7] in {frames} frame(s) of 2 episode(s), first 7 in "
            f"{data.episode_name(4)} at frame 2; allowed: 0 expert, 1 imperfect, 2 rollout (fix "
            "the column, or drop the episode(s))") in str(err.value)


# ---- 4. a resumed run's summary keeps the hierarchy order ----------------------------------------
def test_resumed_summary_lists_levels_in_hierarchy_order(toy_root, tmp_path):
    out = tmp_path / "run"
    assert main(["critics", "--policy", "dp", "--dataset", str(toy_root), *TINY,
                 "--set", "critic_steps=2", "--set", "policy_steps=1", "--out", str(out)]) == 0
    order = list(PRESETS["r1_21dof"].names)
    assert order == ["base", "torso", "arms"]
    meta = json.loads((out / "checkpoints" / "critics-000002" / "algorithm" / "hvd.json")
                      .read_text())
    assert list(meta["weight_stats"]["levels"]) == order
    assert main(["policy", "--out", str(out)]) == 0  # phase 2: a resume of the run folder
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["weights"]["levels"]) == order
    text = (out / "summary.md").read_text()
    assert text.index("  - base:") < text.index("  - torso:") < text.index("  - arms:")


def test_summary_reorders_levels_of_an_older_sorted_checkpoint(tmp_path):
    stats = {"fraction_clipped": 0.0, "levels": {"arms": 1, "base": 2, "torso": 3}}
    fixed = _in_hierarchy_order(stats, PRESETS["r1_21dof"])
    assert list(fixed["levels"]) == ["base", "torso", "arms"] and fixed["levels"]["arms"] == 1
    ckpt.write_json(tmp_path / "x.json", {"b": 1, "a": {"z": 1, "y": 2}})
    assert list(json.loads((tmp_path / "x.json").read_text())["a"]) == ["z", "y"]


# ---- 5. every expert episode shorter than one chunk -------------------------------------------
def test_all_expert_episodes_skipped_as_short_is_said(toy_root, toy_data, tmp_path, capsys):
    lengths = (toy_data.episode_end - toy_data.episode_start)
    expert = toy_data.source[toy_data.episode_start] == 0
    chunk = int(lengths[expert].max()) + 1
    assert bool((lengths[~expert] >= chunk).any())  # other episodes are long enough
    out = tmp_path / "never"
    assert main(["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set",
                 f"critic_chunk_size={chunk}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    longest = chunk - 1
    assert (f"{toy_root}: stats_from='expert' but no expert frames are left: all "
            f"{int(expert.sum())} expert episode(s) (source 0) are shorter than one chunk "
            f"(critic_chunk_size={chunk} frames; the longest has {longest}) and were skipped "
            f"(short_episodes=skip); lower critic_chunk_size to {longest} or less (--set "
            f"critic_chunk_size={longest}), or set stats_from=all") in err
    assert "Traceback" not in err and not out.exists()


def test_no_expert_at_all_keeps_its_message(toy_data):
    from hvd_adapters.data.offline import no_expert_frames_message

    data = _copy(toy_data)
    data.source[:] = torch.where(data.source == 0, 1, data.source)
    assert no_expert_frames_message(data, 20).endswith(
        "the dataset has no expert frames (source 0); set stats_from=all or mark the expert "
        "episodes")


def test_a_checkpoint_folder_gets_the_umask_permissions_not_mkdtemp_0700(tmp_path):
    import os
    import stat

    from hvd_adapters.checkpoint import atomic_dir

    old = os.umask(0o022)
    try:
        final = atomic_dir(tmp_path / "ckpt", lambda d: (d / "x.json").write_text("{}"))
    finally:
        os.umask(old)
    assert stat.S_IMODE(final.stat().st_mode) == 0o755
    assert (final / "x.json").read_text() == "{}"
