"""training.train(cfg) is the one training path: a run started from Python (`train(cfg)`,
`HVDPolicy.fit`) and one started by `hvd-wrap` with the same settings write the same run
folder, and what it trained is a PolicyState, not fields of HVDPolicy."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.cli import main
from hvd_adapters.wrap import wrap_policy

SETTINGS = {"critic_preset": "tiny", "critic_chunk_size": 4, "critic_batch_size": 8,
            "policy_batch_size": 4, "progress": False, "log_freq": 1, "critic_steps": 2,
            "policy_steps": 2}


def _files(run: Path) -> list[str]:
    return sorted(p.relative_to(run).as_posix() for p in run.rglob("*")
                  if p.is_file() or p.is_symlink())


@pytest.fixture(scope="module")
def cli_run(toy_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "run"
    flags = [arg for key, value in SETTINGS.items()
             for arg in ("--set", f"{key}={str(value).lower()}")]
    assert main(["--policy", "dp", "--dataset", str(toy_root), *flags, "--set",
                 "policy_options.preset=tiny", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("given", ["folder", "loaded"])
def test_python_and_cli_runs_write_the_same_run_folder(cli_run, toy_root, toy_data, tmp_path,
                                                       given):
    run = tmp_path / "run"
    policy = wrap_policy("dp", policy_options={"preset": "tiny"}, **SETTINGS)
    policy.fit(toy_root if given == "folder" else toy_data, run_dir=run)
    assert _files(run) == _files(cli_run)
    for name in (ckpt.CONFIG_JSON, ckpt.SUMMARY_JSON):
        assert (run / name).is_file(), name
    # the same settings, policy and dataset in config.json, but for the run folder it names
    python_config, cli_config = (json.loads((r / ckpt.CONFIG_JSON).read_text())
                                 for r in (run, cli_run))
    assert python_config.pop("output_dir") == str(run)
    assert cli_config.pop("output_dir") == str(cli_run)
    assert python_config == cli_config
    if given == "folder":  # the same frames read the same way: the same training
        python_cached, cli_cached = (ckpt.load_tensors(ckpt.CheckpointFolder(
            ckpt.last_checkpoint(r)).advantages) for r in (run, cli_run))
        assert torch.equal(python_cached["advantages"], cli_cached["advantages"])


def test_train_takes_the_config_alone_and_returns_what_it_trained(cli_run, toy_root, tmp_path):
    """train(cfg): the policy, dataset and run folder come from the config; it returns the
    PolicyState it trained, which acts as HVDPolicy and trains as the command line's run."""
    import dataclasses

    from hvd_adapters.config import HVDConfig
    from hvd_adapters.policy_state import PolicyState
    from hvd_adapters.training import train
    from hvd_adapters.wrap import HVDPolicy

    cfg = HVDConfig.from_dict({**SETTINGS, "policy": {"type": "dp"},
                               "policy_options": {"preset": "tiny"},
                               "dataset": {"root": str(toy_root)},
                               "output_dir": str(tmp_path / "run")})
    run = train(cfg)
    assert isinstance(run.state, PolicyState) and run.run_dir == tmp_path / "run"
    assert run.summary is not None and _files(run.run_dir) == _files(cli_run)
    saved = json.loads((run.run_dir / ckpt.CONFIG_JSON).read_text())
    assert saved == dataclasses.asdict(run.state.config)
    cli_cached = ckpt.load_tensors(ckpt.CheckpointFolder(ckpt.last_checkpoint(cli_run)).advantages)
    assert torch.equal(run.state.advantages, cli_cached["advantages"])
    policy = HVDPolicy.from_state(run.state)
    policy.reset(seed=0)
    spec = run.state.adapter.spec
    action = policy.select_action({"observation.state": torch.zeros(spec.state_dim)})
    assert action.shape == (spec.action_dim,)


def test_hvd_policy_holds_what_acting_needs_and_its_state(toy_data):
    """What training makes lives in the PolicyState; HVDPolicy keeps the state and what acting
    needs (observation histories, queued actions, guidance)."""
    policy = wrap_policy("dp", policy_options={"preset": "tiny"}, **SETTINGS)
    policy.fit(toy_data)
    assert set(vars(policy)) == {"state", "_obs_history", "_action_queue",
                                 "_guidance_generator", "_guidance_scorer", "last_guidance",
                                 "_batch"}
    for trained in ("q", "q_target", "v", "advantages", "values", "weight_stats",
                    "critic_stats", "data_report", "generator", "run_dirs"):
        assert not hasattr(policy, trained), trained
        assert hasattr(policy.state, trained), trained
