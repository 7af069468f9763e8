"""Every setting and the one place that checks it.

HVDConfig.validate (config.py) checks every setting's type and range when a config is made,
before anything is read or written. A few values can only be judged against what they name,
and are checked once, where that is read: the adapter registry (policy.type), the adapter's
own options (policy_options), the dataset reader (dataset.root, tasks), the run folder
(output_dir), another run's critics (guidance_critics) and, for a phase that runs, its steps
(training.check_phase_steps)."""

from __future__ import annotations

import traceback

import pytest

from hvd_adapters.cli import _settings_names
from hvd_adapters.config import ConfigError, DatasetConfig, HVDConfig
from hvd_adapters.hierarchy import HierarchyError

# setting: (a value HVDConfig.validate refuses, what its message says)
VALIDATED = {
    "advantage_normalization": ("zscore", "advantage_normalization 'zscore' is not one of"),
    "alpha": (0, "alpha must be > 0"),
    "awr_weights": ("both", "awr_weights 'both' is not one of"),
    "beta": ("one", "beta must be float"),
    "condition_dropout": (1.0, "condition_dropout must be in [0, 1)"),
    "condition_expert_positive": ("yes", "condition_expert_positive must be bool"),
    "condition_guidance": (-1.0, "condition_guidance must be >= 0"),
    "condition_levels": ("all", "condition_levels 'all' is not one of"),
    "condition_positive_share": (0.0, "condition_positive_share must be in (0, 1)"),
    "critic": ({"widht": 8}, "critic: unknown setting(s) ['widht']"),
    "critic_batch_size": (0, "critic_batch_size must be >= 1"),
    "critic_chunk_size": (0, "critic_chunk_size must be >= 1"),
    "critic_holdout": (0.9, "critic_holdout must be in [0, 0.5]"),
    "critic_lr": (0.0, "critic_lr must be a learning rate > 0"),
    "critic_preset": ("huge", "critic_preset 'huge' is unknown"),
    "critic_steps": (-1, "critic_steps must be >= 0"),
    "critic_weight_decay": (-1.0, "critic_weight_decay must be >= 0"),
    "dataset.expert_episodes": ([-1], "dataset.expert_episodes must be episode indices >= 0"),
    "dataset.root": (3, "dataset.root must be str | None"),
    "dataset.short_episodes": ("keep", "dataset.short_episodes 'keep' is not one of"),
    "gamma": (0.0, "gamma must be in (0, 1]"),
    "guidance_critics": (5, "guidance_critics must be str | None"),
    "guidance_level": ("part", "guidance_level 'part' is not one of"),
    "guidance_rule": ("max", "guidance_rule 'max' is not one of"),
    "guidance_samples": (0, "guidance_samples must be >= 1"),
    "guidance_temperature": (0.0, "guidance_temperature must be > 0"),
    "hierarchy": ("r2", "unknown hierarchy preset 'r2'"),
    "keep_last": (-1, "keep_last must be >= 0"),
    "level_credit": ("own", "level_credit 'own' is not one of"),
    "level_order": (["arms"], "level_order ['arms'] must name each level"),
    "log_freq": (0, "log_freq must be >= 1"),
    "loggers": (["mlflow"], "loggers ['mlflow'] unknown"),
    "mc_return_mix": (2.0, "mc_return_mix must be in [0, 1]"),
    "method": ("hvdd", "method 'hvdd' is not one of"),
    "output_dir": (3, "output_dir must be str | None"),
    "pct_bc_fraction": (0.0, "pct_bc_fraction must be in (0, 1]"),
    "policy.device": ("gpu", "device 'gpu' is not a torch device"),
    "policy.path": ("/a/checkpoint", "policy does not start from a checkpoint"),
    "policy.type": (3, "policy.type must be str | None"),
    "policy_batch_size": (0, "policy_batch_size must be >= 1"),
    "policy_ema_decay": (1.0, "policy_ema_decay must be in [0, 1)"),
    "policy_lr": (-1.0, "policy_lr must be a learning rate > 0"),
    "policy_options": ("tiny", "policy_options must be dict"),
    "policy_sampling": ("best", "policy_sampling 'best' is not one of"),
    "policy_steps": (-1, "policy_steps must be >= 0"),
    "policy_warmup_steps": (-1, "policy_warmup_steps must be >= 0"),
    "policy_weight_decay": (-1.0, "policy_weight_decay must be >= 0"),
    "progress": ("yes", "progress must be bool"),
    "reward_scale": (0.0, "reward_scale must be > 0"),
    "save_freq": (-1, "save_freq must be >= 0"),
    "seed": (1.5, "seed must be int"),
    "state_value_share": (2.0, "state_value_share must be in [0, 1]"),
    "stats_from": ("some", "stats_from 'some' is not one of"),
    "target_ema_rate": (0.0, "target_ema_rate must be in (0, 1]"),
    "target_ess": (2.0, "target_ess must be in (0, 1]"),
    "tasks": ("pick", "tasks must be list[int | str] | None"),
    "wandb.enable": ("maybe", "wandb.enable must be bool"),
    "weight_clip": (0.0, "weight_clip must be > 0"),
    "weight_function": ("sigmoid", "weight_function 'sigmoid' is not one of"),
    "weight_normalization": ("sum", "weight_normalization 'sum' is not one of"),
    "weight_temperature": (0.0, "weight_temperature must be > 0"),
    "weighting": ("papr", "weighting 'papr' is not one of"),
}
# settings whose value is judged, once, where what it names is read (the test below each)
CHECKED_WHERE_READ = {
    "policy.type": "adapter.get_adapter_class",
    "policy_options": "the adapter's build (adapter.build_adapter)",
    "dataset.root": "training._read_data",
    "tasks": "data.select.training_data",
    "output_dir": "folders.check_out_folder",
    "guidance_critics": "guided.CriticScorer.from_checkpoint",
    "critic_steps": "training.check_phase_steps",
    "policy_steps": "training.check_phase_steps",
}


def _tree(name: str, value) -> dict:
    *blocks, leaf = name.split(".")
    tree = node = {}
    for block in blocks:
        node = node.setdefault(block, {})
    node[leaf] = value
    return tree


def test_every_setting_is_listed_with_the_place_that_checks_it():
    assert set(VALIDATED) == _settings_names()
    assert set(CHECKED_WHERE_READ) <= _settings_names()


@pytest.mark.parametrize("name", sorted(VALIDATED))
def test_validate_refuses_a_bad_value_of_each_setting_in_config_py(name):
    value, message = VALIDATED[name]
    with pytest.raises((ConfigError, HierarchyError)) as err:
        HVDConfig.from_dict(_tree(name, value))
    assert message in str(err.value)
    raised_in = traceback.extract_tb(err.value.__traceback__)[-1].filename
    assert raised_in.endswith(("hvd_adapters/config.py", "hvd_adapters/hierarchy.py")), raised_in


def test_the_settings_checked_where_they_are_read(toy_data, toy_root, tmp_path):
    from hvd_adapters.adapter import AdapterError, get_adapter_class
    from hvd_adapters.checkpoint import CheckpointError
    from hvd_adapters.data.offline import DatasetError
    from hvd_adapters.folders import check_out_folder
    from hvd_adapters.guided import CriticScorer
    from hvd_adapters.policy_state import PolicyState
    from hvd_adapters.training import _read_data, check_phase_steps

    with pytest.raises(AdapterError, match="unknown"):
        get_adapter_class("no_such_policy")
    state = PolicyState.new("dp", HVDConfig(policy_options={"bogus": 1}))
    with pytest.raises(AdapterError, match=r"unknown dp options \[.bogus.\]"):
        state.prepare(toy_data)
    with pytest.raises(DatasetError, match="not a folder"):
        _read_data(None, HVDConfig(dataset=DatasetConfig(root=str(tmp_path / "none"))))
    with pytest.raises(DatasetError, match="no_such_task"):
        _read_data(None, HVDConfig(tasks=["no_such_task"],
                                   dataset=DatasetConfig(root=str(toy_root))))
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ConfigError, match="a_file"):
        check_out_folder(tmp_path / "a_file")
    with pytest.raises(CheckpointError, match="no such folder"):
        CriticScorer.from_checkpoint(tmp_path / "no_run")
    check_phase_steps(HVDConfig(critic_steps=0, policy_steps=0), ())  # no phase runs
    with pytest.raises(ConfigError, match="critic_steps must be >= 1 for method 'hvd'"):
        check_phase_steps(HVDConfig(critic_steps=0), ("critics",))
    check_phase_steps(HVDConfig(method="il_expert", critic_steps=0), ("critics",))
    with pytest.raises(ConfigError, match="policy_steps must be >= 1, got 0"):
        check_phase_steps(HVDConfig(policy_steps=0), ("critics", "policy"))
    # and HVDConfig takes each of these values: no second place checks them
    for name, value in (("policy.type", "no_such_policy"), ("policy_options", {"bogus": 1}),
                        ("dataset.root", str(tmp_path / "none")), ("tasks", ["no_such_task"]),
                        ("output_dir", str(tmp_path / "a_file")),
                        ("guidance_critics", str(tmp_path / "no_run")),
                        ("critic_steps", 0), ("policy_steps", 0)):
        HVDConfig.from_dict(_tree(name, value))
