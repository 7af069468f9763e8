"""The typed, nested config: LeRobot's names parsed by draccus beside the short
forms, every setting and preset checked with real types before a run folder exists,
`hvd-wrap train --help` listing every setting, the run folder's one config.json, old run
folders, and wrap_policy's `critic`."""

from __future__ import annotations

import dataclasses
import json
from typing import get_args, get_type_hints

import pytest

from hvd_adapters.cli import _settings_names, build_parser, config_from_args, main
from hvd_adapters.config import (
    WEIGHTING_PRESETS,
    ConfigError,
    HVDConfig,
    Weighting,
    type_text,
)
from hvd_adapters.critics.networks import CRITIC_PRESETS, CriticConfig
from hvd_adapters.hierarchy import HierarchyError


def _config(argv: list[str]) -> HVDConfig:
    """The config `hvd-wrap ARGV` would run with (nothing is read or written)."""
    parser = build_parser()
    args, rest = parser.parse_known_args(["train", *argv])
    args.settings_args = rest
    args.resume = getattr(args, "resume", False)
    return config_from_args(args)


# ---- refused before anything is written: the "Done when" -----------------------------
@pytest.mark.parametrize("setting, names", [
    (["--set", "critic.widht=64"],
     ["critic: unknown setting(s) ['widht'] (did you mean: 'widht' -> 'width'?); allowed: [",
      "'width'"]),
    (["--critic.widht=64"], ["critic: unknown setting(s) ['widht']", "'width'"]),
    (["--set", "critic_preset=huge"],
     ["critic_preset 'huge' is unknown; known: ['cpu', 'paper', 'tiny']"]),
    (["--set", "weighting=papr"], ["weighting 'papr' is not one of ('normalized', 'paper')"]),
    (["--set", "hierarchy=r2"],
     ["unknown hierarchy preset 'r2'; known: ['behavior_r1_23', 'r1_21dof'] or 'flat'"]),
    (["--set", "method=hvdd"], ["method 'hvdd' is not one of (", "'hvd'"]),
    (["--set", "level_order=arms"], ["level_order must be list[str] | None, got 'arms' (str)"]),
    (["--set", "level_order=[arms, base]"], ["level_order ['arms', 'base'] must name each "
                                             "level of the hierarchy 'r1_21dof' once"]),
    (["--set", "policy.typ=dp"], ["policy: unknown setting(s) ['typ'] (did you mean: "
                                  "'typ' -> 'type'?); allowed: ['device', 'path', 'type']"]),
    (["--save_freq=often"], ["save_freq must be int, got 'often' (str)"]),
    (["--set", "save_freq=often"], ["save_freq must be int, got 'often' (str)"]),
    (["--wandb.enable=maybe"], ["wandb.enable must be bool, got 'maybe' (str)"]),
    (["--critc_steps=3"], ["unknown setting(s) ['critc_steps'] (did you mean: 'critc_steps' "
                           "-> 'critic_steps'?)"]),
    (["--dataset.short_episodes=keep"], ["dataset.short_episodes 'keep' is not one of "
                                         "('skip', 'refuse')"]),
])
def test_bad_setting_exits_2_naming_it_and_writes_nothing(toy_root, tmp_path, capsys, setting,
                                                          names):
    out = tmp_path / "never"
    assert main(["--policy", "dp", "--dataset", str(toy_root), "--out", str(out),
                 *setting]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hvd-wrap: error: ") and "Traceback" not in err
    for name in names:
        assert name in err, err
    assert not out.exists() and not any(tmp_path.iterdir())


def test_types_are_the_annotations_not_their_text():
    with pytest.raises(ConfigError, match="level_order must be list"):
        HVDConfig.from_dict({"level_order": "arms"})
    with pytest.raises(ConfigError, match=r"tasks must be list\[int \| str\] \| None"):
        HVDConfig.from_dict({"tasks": 3})
    with pytest.raises(ConfigError, match="progress must be bool, got 1"):
        HVDConfig.from_dict({"progress": 1})
    with pytest.raises(ConfigError, match="critic_chunk_size must be int, got True"):
        HVDConfig.from_dict({"critic_chunk_size": True})
    with pytest.raises(ConfigError, match="critic_steps must be int, got 2.5"):
        HVDConfig.from_dict({"critic_steps": 2.5})
    assert HVDConfig.from_dict({"alpha": 2}).alpha == 2.0  # an int is a float
    assert isinstance(HVDConfig.from_dict({"alpha": 2}).alpha, float)
    # a config built in code is held to the same types
    with pytest.raises(ConfigError, match="level_order must be list"):
        HVDConfig(level_order="arms").validate()
    with pytest.raises(ConfigError, match=r"critic.value_mlp must be tuple\[int, \.\.\.\]"):
        HVDConfig(critic={"value_mlp": [32, "x"]}).validate()
    with pytest.raises(ConfigError, match="critic.width must be int >= 1, got 0"):
        HVDConfig(critic={"width": 0}).validate()
    with pytest.raises(HierarchyError, match="'levels' must be a list"):
        HVDConfig(hierarchy={"levels": [{"name": "a"}]}).validate()


def test_the_literal_types_are_the_presets():
    assert set(get_args(Weighting)) == set(WEIGHTING_PRESETS)
    for preset in CRITIC_PRESETS:
        assert HVDConfig(critic_preset=preset).validate().critic_preset == preset


# ---- LeRobot's names and the short forms: one config ------------------------------------------
def test_lerobot_names_and_short_forms_give_the_same_config(tmp_path, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec  # wandb need not be installed to parse its switch
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: object() if name == "wandb" else find_spec(name, *a))
    short = _config(["--policy", "dp", "--dataset", "toy", "--out", str(tmp_path / "r"),
                     "--set", "save_freq=5", "--set", "log_freq=7", "--set", "policy.device=cpu",
                     "--set", "critic.width=64", "--set", "policy_options.preset=tiny",
                     "--expert-episodes", "0,3", "--short-episodes", "refuse",
                     "--set", "loggers=[wandb]"])
    lerobot = _config(["--policy.type=dp", "--dataset.root", "toy",
                       f"--output_dir={tmp_path / 'r'}", "--save_freq=5", "--log_freq", "7",
                       "--policy.device=cpu", "--critic.width=64",
                       "--policy_options.preset=tiny", "--dataset.expert_episodes=[0, 3]",
                       "--dataset.short_episodes=refuse", "--wandb.enable=true"])
    assert short.logger_names() == lerobot.logger_names() == ["wandb"]
    assert dataclasses.replace(short, loggers=[], wandb=lerobot.wandb) == lerobot
    assert (lerobot.save_freq, lerobot.log_freq, lerobot.policy.device) == (5, 7, "cpu")
    assert lerobot.critic == {"width": 64}
    assert lerobot.dataset.expert_episodes == [0, 3]
    assert lerobot.output_dir == str(tmp_path / "r")


def test_the_documented_set_forms_parse(tmp_path):
    config = _config(["--policy", "dp", "--dataset", "toy",
                      "--set", "hierarchy={base: [0,1,2], arm: [3,4,5,6]}",
                      "--set", "critic.width=64", "--set", "policy_options={preset: tiny}"])
    assert config.hierarchy == {"base": [0, 1, 2], "arm": [3, 4, 5, 6]}
    assert config.critic == {"width": 64} and config.policy_options == {"preset": "tiny"}
    config = _config(["--policy", "dp", "--dataset", "toy", "--set",
                      "hierarchy={levels: [{name: base, dims: '0:3'}, {name: arm, dims: '3:7'}],"
                      " ignored: [7]}"])
    assert config.hierarchy["ignored"] == [7]


def test_recipe_then_set_then_long_forms_then_flags(tmp_path):
    recipe = tmp_path / "r.yaml"
    recipe.write_text("policy: dp\ndataset: toy\ncritic_steps: 10\nseed: 1\nalpha: 3\n"
                      "hierarchy: {a: '0:3', b: '3:21'}\n")
    config = _config(["--recipe", str(recipe), "--set", "critic_steps=20", "--set", "seed=2",
                      "--seed=3", "--policy", "pi0", "--set", "hierarchy={all: '0:21'}"])
    assert (config.critic_steps, config.seed, config.alpha) == (20, 3, 3.0)
    assert config.policy.type == "pi0"
    assert config.hierarchy == {"all": "0:21"}  # replaced whole, not merged with the recipe's
    # lerobot-train's --config_path is the recipe
    assert _config([f"--config_path={recipe}"]).critic_steps == 10


def test_each_setting_has_one_name_and_an_earlier_name_points_to_it():
    for earlier, present in (("chunk_size", "critic_chunk_size"), ("w_max", "weight_clip"),
                             ("device", None), ("log_every", "log_freq")):
        with pytest.raises(ConfigError) as err:
            HVDConfig.from_dict({earlier: 1})
        assert f"unknown setting(s) ['{earlier}']" in str(err.value)
        if present:
            assert f"'{earlier}' -> '{present}'" in str(err.value)
    # a run folder's saved fields under an earlier name are read back under the present one
    saved = {**HVDConfig().to_dict(), "mc_mix": 0.25, "tau": 0.01}
    for name in ("mc_return_mix", "target_ema_rate"):
        del saved[name]
    loaded = HVDConfig.from_checkpoint(saved, "hvd.json")
    assert (loaded.mc_return_mix, loaded.target_ema_rate) == (0.25, 0.01)


def test_policy_path_goes_to_the_adapters_checkpoint_option(tmp_path):
    folder = str(tmp_path)
    lerobot = HVDConfig.from_dict({"policy": {"type": "lerobot:act", "path": folder}})
    assert lerobot.adapter_options()["path"] == folder
    pi0 = HVDConfig.from_dict({"policy": {"type": "pi0", "path": folder}})
    assert pi0.adapter_options()["checkpoint"] == folder
    with pytest.raises(ConfigError, match="policy.path: the 'dp' policy does not start from "
                                          "a checkpoint"):
        HVDConfig.from_dict({"policy": {"type": "dp", "path": folder}})
    with pytest.raises(ConfigError, match="give one"):
        HVDConfig.from_dict({"policy": {"type": "pi0", "path": folder},
                             "policy_options": {"checkpoint": "/elsewhere"}})
    # --policy.path alone: a LeRobot checkpoint folder, as `--policy lerobot:FOLDER`
    assert _config([f"--policy.path={folder}", "--dataset", "toy"]).policy.type \
        == f"lerobot:{folder}"


# ---- --help ------------------------------------------------------------------------------------
def test_train_help_lists_every_setting_with_type_and_default(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--policy", "--dataset", "--recipe", "--set", "--out", "--resume",
                 "--expert-episodes", "--short-episodes"):
        assert flag in text
    lines = {line.split()[0]: line for line in text.splitlines()
             if line.startswith("  --") and "(default: " in line}
    defaults = HVDConfig()
    for name in _settings_names():
        line = lines[f"--{name}"]
        value = defaults
        for part in name.split("."):
            value = getattr(value, part)
        assert f"(default: {value!r})" in line, line
    hints, paper = get_type_hints(CriticConfig), CriticConfig()
    for f in dataclasses.fields(CriticConfig):
        assert lines[f"--critic.{f.name}"].startswith(
            f"  --critic.{f.name} {type_text(hints[f.name])} "
            f"(default: {getattr(paper, f.name)!r})")
    assert lines["--critic.width"].startswith("  --critic.width int (default: 256)")
    assert "--critic.value_mlp tuple[int, ...] (default: (128, 256, 64))" in text
    assert lines["--level_order"].startswith("  --level_order list[str] | None (default: None)")
    assert ("--method {conditioned,filtered_bc,hvd,il_all,il_expert,pct_bc} (default: 'hvd')"
            in text)


def test_help_comes_from_the_main_form_too(capsys):
    with pytest.raises(SystemExit):
        main(["--policy", "dp", "--help"])
    assert "--critic_steps int (default: 30000)" in capsys.readouterr().out


# ---- the run folder: one config.json, nested as parsed; earlier layouts still resume -----------
FEW = ["--set", "critic_steps=1", "--set", "policy_steps=1", "--set", "critic_preset=tiny",
       "--set", "policy_options.preset=tiny", "--set", "progress=false", "--set",
       "critic_batch_size=8", "--set", "policy_batch_size=4", "--set", "critic_chunk_size=4"]


def test_run_saves_one_config_and_resumes_from_it(toy_root, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["critics", "--policy.type=dp", f"--dataset.root={toy_root}",
                 f"--output_dir={out}", "--log_freq=1", "--critic.width=16", *FEW]) == 0
    assert sorted(p.name for p in out.glob("*.json")) == [".hvd-adapters.json", "config.json",
                                                          "summary.json"]
    saved = json.loads((out / "config.json").read_text())
    assert saved["policy"] == {"type": "dp", "path": None, "device": "cpu"}
    assert saved["dataset"]["root"] == str(toy_root.resolve())
    assert saved["log_freq"] == 1 and saved["critic"] == {"width": 16}
    assert saved["output_dir"] == str(out)
    again = HVDConfig.from_dict(saved, where="config.json")
    assert again.to_dict() == saved
    # every checkpoint's hvd.json holds the same settings
    hvd = json.loads(next(out.glob("checkpoints/*/algorithm/hvd.json")).read_text())
    assert hvd["config"] == saved
    # a resumed run takes its settings from the folder; one that differs is refused
    assert main(["--out", str(out), "--resume", "--set", "alpha=2"]) == 2
    assert main([f"--output_dir={out}", "--resume=true", "--alpha=2"]) == 2  # lerobot-train's
    assert "--resume: settings ['alpha'] differ from the run's" in capsys.readouterr().err
    assert main(["policy", "--out", str(out)]) == 0


def test_an_old_run_folders_config_json_still_resumes(tmp_path):
    """A config.json of the earlier flat layout (the algorithm's fields with device, log_freq
    and save_freq beside them, policy and dataset as names, expert_episodes as "0,3", and a
    train_config.json beside it): --resume reads it into the same settings."""
    run = tmp_path / "old"
    run.mkdir()
    fields = HVDConfig(critic_steps=7, log_freq=3, save_freq=2, critic={"width": 8}).to_dict()
    for block in ("policy", "dataset", "output_dir", "wandb"):
        del fields[block]
    old = {"policy": "dp", "dataset": "/data/x", "expert_episodes": "0,3",
           "short_episodes": "refuse", **fields, "device": "cpu"}
    del old["guidance_level"]  # a setting the folder predates: takes its default
    (run / "config.json").write_text(json.dumps(old))
    (run / "train_config.json").write_text("{no longer read")
    config = _config(["--out", str(run), "--resume", "--set", "keep_last=2"])
    assert (config.critic_steps, config.log_freq, config.save_freq, config.keep_last) == (7, 3,
                                                                                          2, 2)
    assert config.critic == {"width": 8} and config.guidance_level == "whole"
    assert config.dataset.expert_episodes == [0, 3] and config.dataset.root == "/data/x"
    assert config.dataset.short_episodes == "refuse" and config.policy.type == "dp"
    with pytest.raises(ConfigError, match=r"settings \['log_freq'\] differ from the run's"):
        _config(["--out", str(run), "--resume", "--log_freq=9"])


def _flat_layout(nested: dict) -> dict:
    """A config in the earlier flat layout: the algorithm's fields with the device, log and
    save frequencies beside them (no policy, dataset, output_dir or wandb blocks)."""
    flat = {k: v for k, v in nested.items()
            if k not in ("policy", "dataset", "output_dir", "wandb")}
    return {**flat, "device": nested["policy"]["device"]}


def test_a_run_folder_of_the_earlier_flat_layout_loads_resumes_and_exports(toy_root, tmp_path):
    """A run folder as the earlier layout wrote it (a flat config.json with policy and dataset
    as names, train_config.json beside it, flat settings in every checkpoint's hvd.json):
    phase 2 continues it, it loads, it exports."""
    from hvd_adapters import checkpoint as ckpt
    from hvd_adapters.wrap import HVDPolicy

    run = tmp_path / "run"
    assert main(["critics", "--policy", "dp", "--dataset", str(toy_root), "--out", str(run),
                 *FEW]) == 0
    nested = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({
        "policy": "dp", "dataset": nested["dataset"]["root"], "expert_episodes": None,
        "short_episodes": "skip", **_flat_layout(nested)}))
    (run / "train_config.json").write_text(json.dumps(nested))
    for hvd_json in {p.resolve() for p in run.glob("checkpoints/*/algorithm/hvd.json")}:
        meta = ckpt.read_json(hvd_json)
        meta["config"] = _flat_layout(meta["config"])
        ckpt.write_json(hvd_json, meta)
        ckpt.write_checksums(hvd_json.parent.parent)
    assert main(["policy", "--out", str(run)]) == 0  # phase 2 continues the run
    policy = HVDPolicy.from_pretrained(run)
    assert policy.config.dataset.root == str(toy_root.resolve())
    assert policy.config.critic_steps == 1 and policy.config.policy.type == "dp"
    assert main(["export", str(run), "--out", str(tmp_path / "exported")]) == 0


# ---- wrap_policy(critic=...) --------------------------------------------------------------------
def test_wrap_policy_critic_is_a_preset_or_overrides():
    from hvd_adapters.wrap import wrap_policy

    assert wrap_policy("dp", critic="cpu").config.critic_preset == "cpu"
    overrides = wrap_policy("dp", critic={"width": 64}).config
    assert (overrides.critic_preset, overrides.critic) == ("paper", {"width": 64})
    both = wrap_policy("dp", critic={"preset": "tiny", "depth": 2}).config
    assert (both.critic_preset, both.critic) == ("tiny", {"depth": 2})
    assert wrap_policy("dp", critic_preset="tiny").config.critic_preset == "tiny"
    with pytest.raises(ConfigError, match="give the critic preset once"):
        wrap_policy("dp", critic="cpu", critic_preset="tiny")
    with pytest.raises(ConfigError, match=r"critic: unknown setting\(s\) \['widht'\]"):
        wrap_policy("dp", critic={"widht": 64})
    with pytest.raises(ConfigError, match="critic_preset 'huge' is unknown"):
        wrap_policy("dp", critic="huge")
    with pytest.raises(ConfigError, match="critic must be a critic preset name"):
        wrap_policy("dp", critic=5)
