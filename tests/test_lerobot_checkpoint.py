"""A run's checkpoints are LeRobot checkpoints: `checkpoints/last/pretrained_model` loads with
LeRobot's own `from_pretrained` + `make_pre_post_processors` (no export) and acts as the run's
`HVDPolicy.select_action` does, for dp (state-only and with a camera) and pi0 (tiny)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.wrap import HVDPolicy, wrap_policy

STATE = "observation.state"
ENV_STATE = "observation.environment_state"
HEAD = "observation.images.head"
FAST = dict(critic="tiny", critic_steps=4, policy_steps=3, critic_chunk_size=4, log_freq=2,
            critic_batch_size=16, policy_batch_size=8, policy_options={"preset": "tiny"},
            progress=False)


def lerobot_actor(pretrained, **overrides):
    """LeRobot's own loading: its config, the policy class of its `type`, its processors."""
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    policy = get_policy_class(cfg.type).from_pretrained(pretrained)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(pretrained), **overrides)

    def act(obs: dict) -> np.ndarray:
        batch = pre({k: torch.as_tensor(v) if not isinstance(v, str) else v
                     for k, v in obs.items()})
        return post(policy.select_action(batch))[0].numpy()

    return policy, act


def same_actions(run, pretrained, observations: list[dict], lerobot_obs, **overrides) -> float:
    """Both from the same global RNG state (the sampling noise); the largest difference."""
    ours = HVDPolicy.from_pretrained(run)
    ours.reset()
    policy, theirs = lerobot_actor(pretrained, **overrides)
    policy.reset()
    torch.manual_seed(0)
    a = np.stack([ours.select_action(obs) for obs in observations])
    torch.manual_seed(0)
    b = np.stack([theirs(lerobot_obs(obs)) for obs in observations])
    assert a.shape == b.shape
    return float(np.abs(a - b).max())


@pytest.fixture(scope="module")
def dp_run(toy_data, tmp_path_factory):
    run = tmp_path_factory.mktemp("dp") / "run"
    wrap_policy("dp", **FAST).fit(toy_data, run_dir=run)
    return run


def test_last_is_a_relative_symlink_to_the_newest_checkpoint(dp_run):
    last = dp_run / "checkpoints" / "last"
    assert last.is_symlink() and os.readlink(last) == "policy-000003"
    assert (last / "pretrained_model" / "config.json").is_file()
    assert ckpt.last_checkpoint(dp_run) == dp_run / "checkpoints" / "policy-000003"


def test_state_only_dp_checkpoint_is_lerobots_and_reads_the_state_alone(dp_run, toy_data):
    pretrained = dp_run / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((pretrained / "config.json").read_text())
    assert config["type"] == "diffusion"
    assert config["input_features"][ENV_STATE]["shape"] == [0]  # no state fed twice
    assert (pretrained / "model.safetensors").is_file()
    assert (pretrained / "policy_preprocessor.json").is_file()
    assert (pretrained / "hvd_adapter.json").is_file()
    assert not (pretrained / "q.safetensors").exists()  # critics stay in algorithm/
    assert (dp_run / "checkpoints" / "last" / "algorithm" / "q.safetensors").is_file()
    states = [toy_data.state[i].numpy() for i in (5, 6, 7, 8, 9)]
    gap = same_actions(dp_run, pretrained, [{STATE: s} for s in states], lambda obs: obs)
    assert gap <= 1e-5, gap


def test_dp_with_a_camera_checkpoint_loads_in_lerobot_and_acts_the_same(toy_root_rgb_pcd,
                                                                       tmp_path):
    from hvd_adapters.data.offline import load_lerobot_dataset

    data = load_lerobot_dataset(toy_root_rgb_pcd)
    run = tmp_path / "run"
    wrap_policy("dp", **FAST).fit(data, run_dir=run)
    pretrained = run / "checkpoints" / "last" / "pretrained_model"
    config = PreTrainedConfig.from_pretrained(pretrained)
    assert list(config.image_features) == [HEAD] and config.env_state_feature is None
    rng = np.random.default_rng(0)
    observations = [{STATE: data.state[i].numpy(),
                     HEAD: (rng.random((*data.features().image_shapes[HEAD][1:], 3)) * 255
                            ).astype(np.uint8)} for i in range(3)]

    def lerobot_obs(obs):  # LeRobot's environments hand the policy CHW float images in [0, 1]
        return {STATE: obs[STATE],
                HEAD: torch.from_numpy(obs[HEAD]).permute(2, 0, 1).float() / 255.0}

    gap = same_actions(run, pretrained, observations, lerobot_obs)
    assert gap <= 1e-5, gap


def test_a_run_whose_last_is_a_text_file_still_loads_and_resumes(dp_run, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(dp_run, old, symlinks=True)
    last = old / "checkpoints" / "last"
    last.unlink()
    last.write_text("policy-000003\n")  # as runs were written before `last` was a symlink
    assert ckpt.last_checkpoint(old) == old / "checkpoints" / "policy-000003"
    assert HVDPolicy.from_pretrained(old).adapter_name == "dp"
    _, state = HVDPolicy.resume(old)
    assert state["checkpoint"].endswith("policy-000003")
    ckpt.point_last(old / "checkpoints", "critics-000004")  # the next save replaces the file
    assert last.is_symlink() and os.readlink(last) == "critics-000004"


def test_tiny_pi0_checkpoint_loads_in_lerobot_and_acts_the_same(toy_root_rgb_pcd, tmp_path):
    """pi0 (tiny): LoRA on a random-initialised base, so the checkpoint is LeRobot's plain
    layout with the LoRA merged; the sized type is LeRobot's once hvd_policies.pi0.model (its
    plug-in module) is imported; its character tokenizer is passed to the processors."""
    from hvd_adapters.data.offline import load_lerobot_dataset
    from hvd_policies.pi0.model import SIZED_PI0_TYPE, char_tokenizer

    data = load_lerobot_dataset(toy_root_rgb_pcd, load_images=True)
    run = tmp_path / "run"
    options = {"preset": "tiny", "pi0": {"max_state_dim": data.features().state_dim}}
    wrap_policy("pi0", **{**FAST, "method": "il_expert", "policy_options": options}).fit(
        data, run_dir=run)
    pretrained = run / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((pretrained / "config.json").read_text())["type"] == SIZED_PI0_TYPE
    assert (pretrained / "model.safetensors").is_file()
    assert (pretrained / "adapter_model.safetensors").is_file()  # HVD's LoRA, to resume
    rng = np.random.default_rng(1)
    shape = data.features().image_shapes[HEAD]
    observations = [{STATE: data.state[i].numpy(), "task": data.features().tasks[0],
                     HEAD: (rng.random((*shape[1:], 3)) * 255).astype(np.uint8)}
                    for i in range(5)]

    def lerobot_obs(obs):
        return {STATE: obs[STATE], "task": obs["task"],
                HEAD: torch.from_numpy(obs[HEAD]).permute(2, 0, 1).float() / 255.0}

    gap = same_actions(run, pretrained, observations, lerobot_obs, preprocessor_overrides={
        "tokenizer_processor": {"tokenizer": char_tokenizer()}})
    assert gap <= 1e-5, gap


def test_pi0_on_a_base_checkpoint_is_lerobots_peft_layout_that_make_policy_loads(
        toy_root_rgb_pcd, tmp_path):
    """pi0 fine-tuned from a base checkpoint: the run's checkpoint is what LeRobot's trainer
    writes for a PEFT run (peft's adapter over the base, config.json with use_peft), and
    LeRobot's `make_policy` loads it as it loads its own (`lerobot-eval --policy.path`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from hvd_adapters.data.offline import load_lerobot_dataset
    from hvd_policies.pi0.adapter import Pi0Adapter
    from hvd_policies.pi0.model import char_tokenizer

    data = load_lerobot_dataset(toy_root_rgb_pcd, load_images=True)
    fresh = {"preset": "tiny", "pi0": {"max_state_dim": data.features().state_dim}}
    torch.manual_seed(0)
    base = Pi0Adapter.build(data.features(), fresh).merge_lora()
    base.save_pretrained(tmp_path / "base")  # a user's LeRobot pi0 checkpoint
    run = tmp_path / "run"
    options = {"preset": "tiny", "checkpoint": str(tmp_path / "base")}
    wrap_policy("pi0", **{**FAST, "method": "il_expert", "policy_options": options}).fit(
        data, run_dir=run)
    pretrained = run / "checkpoints" / "last" / "pretrained_model"
    assert not (pretrained / "model.safetensors").exists()  # the base is not copied
    assert json.loads((pretrained / "config.json").read_text())["use_peft"] is True
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    cfg.pretrained_path = pretrained
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/rgb", root=toy_root_rgb_pcd))
    policy.eval()
    tokenizer = {"tokenizer_processor": {"tokenizer": char_tokenizer()}}
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(pretrained),
                                         preprocessor_overrides=tokenizer)
    ours = HVDPolicy.from_pretrained(run)
    ours.reset()
    image = torch.rand(*data.features().image_shapes[HEAD])
    task = data.features().tasks[0]
    torch.manual_seed(0)
    a = ours.select_action({STATE: data.state[3].numpy(), HEAD: image.numpy(), "task": task})
    torch.manual_seed(0)
    b = post(policy.select_action(pre({STATE: data.state[3], HEAD: image, "task": task})))[0]
    gap = float(np.abs(a - b.numpy()).max())
    assert gap <= 1e-5, gap


def test_a_dp_folder_saved_before_it_was_a_lerobot_checkpoint_still_loads(tmp_path):
    """The earlier layout: hvd's config.json, the adapter's own state dict, and a state-only DP
    that fed the state twice (an environment state as wide as the state)."""
    from hvd_adapters.adapter import BackboneAdapter, DatasetFeatures, example_batch
    from hvd_policies.dp.adapter import DiffusionPolicyAdapter

    features = DatasetFeatures(action_dim=21, state_dim=24)
    torch.manual_seed(0)
    old = DiffusionPolicyAdapter.build(features, {"preset": "tiny", "env_state": "state"})
    options = old.options
    old.options = {k: v for k, v in options.items() if k != "env_state"}  # as then saved
    BackboneAdapter.save_pretrained(old, tmp_path / "old")
    old.options = options
    assert "adapter" in json.loads((tmp_path / "old" / "config.json").read_text())
    loaded = DiffusionPolicyAdapter.from_pretrained(tmp_path / "old")
    assert tuple(loaded.policy.config.env_state_feature.shape) == (24,)
    obs = example_batch(old.spec, features, 2, seed=1, with_actions=False)
    torch.manual_seed(3)
    a = old.sample_actions(obs)
    torch.manual_seed(3)
    assert torch.equal(a, loaded.sample_actions(obs))
