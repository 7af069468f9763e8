"""Export back to LeRobot (hvd_adapters/export.py): LeRobot's own API loads the exported policy
(a checkpoint's own LeRobot folder, pi0's LoRA merged) and its processors, and acts as the HVD
policy does; HVD's weights through LeRobot's SampleWeighter."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors

from hvd_adapters.adapter import DatasetFeatures
from hvd_adapters.config import HVDConfig
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.export import (
    ExportError,
    HVDSampleWeighter,
    export_lerobot,
    export_sample_weights,
    install_sample_weighter,
    main,
)
from hvd_adapters.hierarchy import resolve_hierarchy
from hvd_adapters.wrap import HVDPolicy, wrap_policy

STATE = "observation.state"

FAST = dict(critic="tiny", critic_steps=6, policy_steps=4, critic_chunk_size=4, log_freq=2,
            critic_batch_size=16, policy_batch_size=8, policy_options={"preset": "tiny"},
            progress=False)


@pytest.fixture(scope="module")
def dp_run(toy_data, tmp_path_factory):
    run = tmp_path_factory.mktemp("dp") / "run"
    wrap_policy("dp", **FAST).fit(toy_data, run_dir=run)
    return run


def _lerobot_actor(pretrained):
    """LeRobot's way: its config, policy class and processors; one select_action per step, fed
    the state alone."""
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    policy = get_policy_class(cfg.type).from_pretrained(pretrained)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(pretrained))

    def act(state: np.ndarray, steps: int) -> np.ndarray:
        policy.reset()
        out = []
        for _ in range(steps):
            obs = {STATE: torch.from_numpy(state)}
            out.append(post(policy.select_action(pre(obs)))[0].numpy())
        return np.stack(out)

    return act


def _hvd_actor(run):
    policy = HVDPolicy.from_pretrained(run)

    def act(state: np.ndarray, steps: int) -> np.ndarray:
        policy.reset()
        return np.stack([policy.select_action({STATE: state}) for _ in range(steps)])

    return act


def _same_actions(ours, theirs, state: np.ndarray, steps: int) -> None:
    """Both actors from the same random state (DP's sampling noise), built before seeding."""
    torch.manual_seed(0)
    a = ours(state, steps)
    torch.manual_seed(0)
    b = theirs(state, steps)
    assert a.shape == b.shape == (steps, 21)
    assert np.allclose(a, b, atol=1e-4), np.abs(a - b).max()


def test_exported_dp_loads_in_lerobot_and_acts_like_the_hvd_policy(dp_run, toy_data, tmp_path):
    pretrained = export_lerobot(dp_run, tmp_path / "export")
    assert (pretrained / "config.json").is_file() and (pretrained / "model.safetensors").is_file()
    assert (pretrained / "policy_preprocessor.json").is_file()
    assert (tmp_path / "export" / "algorithm" / "q.safetensors").is_file()  # critics beside it
    info = json.loads((tmp_path / "export" / "hvd_export.json").read_text())
    assert info["lerobot_policy_type"] == "diffusion" and info["inputs"][-1] == STATE
    _same_actions(_hvd_actor(dp_run), _lerobot_actor(pretrained), toy_data.state[5].numpy(),
                  steps=3)


def test_a_conditioned_export_says_what_to_feed_and_acts_so_in_lerobot(toy_data, tmp_path,
                                                                       capsys):
    """An advantage-conditioned DP run exports as any other; the export names the input its
    indicators take, and LeRobot's own policy fed them so acts as HVDPolicy does."""
    run = tmp_path / "run"
    wrap_policy("dp", method="conditioned", **FAST).fit(toy_data, run_dir=run)
    out = tmp_path / "export"
    assert main(["export", str(run), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    info = json.loads((out / "hvd_export.json").read_text())
    dim = info["features"]["condition_dim"]
    assert dim == 3  # one indicator per level of r1_21dof
    assert f"observation.environment_state to torch.ones({dim})" in info["condition"]
    assert f"note: {info['condition']}" in printed
    pretrained = out / "pretrained_model"
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    policy = get_policy_class(cfg.type).from_pretrained(pretrained)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(pretrained))

    def lerobot_fed_ones(state: np.ndarray, steps: int) -> np.ndarray:
        policy.reset()
        obs = {STATE: torch.from_numpy(state), "observation.environment_state": torch.ones(dim)}
        return np.stack([post(policy.select_action(pre(obs)))[0].numpy() for _ in range(steps)])

    _same_actions(_hvd_actor(run), lerobot_fed_ones, toy_data.state[5].numpy(), steps=3)
    # --weights: the policy takes indicators, not weights
    assert main(["export", str(run), "--out", str(tmp_path / "w"), "--weights"]) == 2
    assert "advantage conditioning" in capsys.readouterr().err


def test_make_policy_loads_the_export_with_the_datasets_features(dp_run, toy_root, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    pretrained = export_lerobot(dp_run, tmp_path / "export")
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    cfg.pretrained_path = str(pretrained)
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/toy", root=toy_root))
    exported = get_policy_class("diffusion").from_pretrained(pretrained)
    for (name, a), b in zip(policy.state_dict().items(), exported.state_dict().values(),
                            strict=True):
        assert torch.equal(a, b), name


def test_exported_lerobot_act_acts_like_the_hvd_policy(toy_data, tmp_path):
    run = tmp_path / "act"
    wrap_policy("lerobot:act", **{**FAST, "method": "il_expert"}).fit(toy_data, run_dir=run)
    pretrained = export_lerobot(run, tmp_path / "export")
    _same_actions(_hvd_actor(run), _lerobot_actor(pretrained), toy_data.state[2].numpy(),
                  steps=2)


def test_exported_pi0_has_its_lora_merged(tmp_path):
    from hvd_policies.pi0.adapter import Pi0Adapter
    from hvd_policies.pi0.model import SizedPI0Policy

    torch.manual_seed(0)
    features = Pi0Adapter.contract_features()
    adapter = Pi0Adapter.build(features, {"preset": "tiny"})
    with torch.no_grad():  # a trained LoRA: non-zero B matrices
        for name, p in adapter.net.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.05)
    policy = HVDPolicy(adapter, HVDConfig(method="il_expert"))
    policy.state.hierarchy = resolve_hierarchy("r1_21dof", 21)
    policy.state.normalizer = Normalizer.fit(
        {STATE: torch.randn(50, 24), "action": torch.randn(50, 21)}, adapter.spec.normalization)
    policy.save_pretrained(tmp_path / "ckpt")
    pretrained = export_lerobot(tmp_path / "ckpt", tmp_path / "export")
    loaded = SizedPI0Policy.from_pretrained(pretrained)  # LeRobot's PreTrainedPolicy method
    assert not any("lora" in k for k in loaded.state_dict())
    obs = {STATE: torch.randn(2, 24), "task": ["insert the pen into the holder"] * 2,
           **{k: torch.rand(2, *s) for k, s in features.image_shapes.items()}}
    lerobot_obs = adapter._lerobot_batch({**obs, STATE: obs[STATE].unsqueeze(1)})
    adapter.eval()
    torch.manual_seed(1)
    ours = adapter.sample_actions({**obs, STATE: obs[STATE].unsqueeze(1)})
    torch.manual_seed(1)
    loaded.eval()
    theirs = loaded.predict_action_chunk(lerobot_obs)[:, : adapter.spec.n_action_steps, :21]
    assert torch.allclose(ours, theirs, atol=1e-4)


def test_an_adapter_without_a_lerobot_policy_is_refused(toy_data, tmp_path):
    from hvd_policies.wbvima.adapter import WBVIMAAdapter

    features = DatasetFeatures(action_dim=21, state_dim=24)
    if hasattr(WBVIMAAdapter, "contract_features"):
        features = WBVIMAAdapter.contract_features()
    adapter = WBVIMAAdapter.build(features, {"preset": "tiny"})
    policy = HVDPolicy(adapter, HVDConfig(method="il_expert"))
    policy.state.hierarchy = resolve_hierarchy("r1_21dof", 21)
    policy.state.normalizer = Normalizer.fit({STATE: torch.randn(10, features.state_dim),
                                              "action": torch.randn(10, 21)},
                                             adapter.spec.normalization)
    policy.save_pretrained(tmp_path / "ckpt")
    with pytest.raises(ExportError, match="holds no LeRobot policy"):
        export_lerobot(tmp_path / "ckpt", tmp_path / "export")


def test_export_refuses_a_folder_that_is_no_run(tmp_path):
    with pytest.raises(ExportError, match="neither an hvd-adapters run folder nor a checkpoint"):
        export_lerobot(tmp_path, tmp_path / "export")


def test_export_command_writes_policy_and_weights(dp_run, toy_root, tmp_path, capsys):
    out = tmp_path / "export"
    assert main(["export", str(dp_run), "--out", str(out), "--weights",
                 "--dataset", str(toy_root)]) == 0
    assert (out / "pretrained_model" / "config.json").is_file()
    assert (out / "hvd_weights.safetensors").is_file()
    assert "--sample_weighting.type=hvd" in capsys.readouterr().out


def test_sample_weights_are_lerobots_sample_weighter_keyed_by_frame_index(dp_run, toy_root,
                                                                           toy_data, tmp_path):
    from lerobot.utils import sample_weighting
    from lerobot.utils.sample_weighting import SampleWeighter, SampleWeightingConfig

    path = export_sample_weights(dp_run, tmp_path / "w.safetensors", toy_root)
    weighter = HVDSampleWeighter(path)
    assert isinstance(weighter, SampleWeighter)
    all_frames = torch.arange(toy_data.num_frames)
    weights, stats = weighter.compute_batch_weights({"index": all_frames})
    assert weights.shape == (toy_data.num_frames,) and (weights > 0).all()
    assert weights.mean().item() == pytest.approx(1.0, rel=1e-5)
    assert weights[toy_data.is_expert].mean() > weights[~toy_data.is_expert].mean()  # BC term
    assert stats["mean_weight"] == pytest.approx(1.0, rel=1e-5)
    with pytest.raises(KeyError, match="not all in"):
        weighter.compute_batch_weights({"index": torch.tensor([10**6])})

    install_sample_weighter()
    install_sample_weighter()  # idempotent
    made = sample_weighting.make_sample_weighter(
        SampleWeightingConfig(type="hvd", progress_path=str(path)), None, torch.device("cpu"))
    assert isinstance(made, HVDSampleWeighter)
    uniform = sample_weighting.make_sample_weighter(
        SampleWeightingConfig(type="uniform"), None, torch.device("cpu"))
    assert type(uniform).__name__ == "UniformWeighter"  # other types: LeRobot's own factory


def _image_dataset(root) -> None:
    """Two episodes with a camera, the columns HVD reads (reward, done, source), 6-dim actions."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        STATE: {"dtype": "float32", "shape": (6,), "names": None},
        "observation.images.head": {"dtype": "image", "shape": (16, 16, 3),
                                    "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (6,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "source": {"dtype": "int64", "shape": (1,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id="local/cam", fps=10, root=root, features=features,
                                    use_videos=False)
    rng = np.random.default_rng(0)
    for episode, source in enumerate((0, 1)):
        for t in range(10):
            dataset.add_frame({
                STATE: rng.standard_normal(6).astype(np.float32),
                "observation.images.head": (rng.random((16, 16, 3)) * 255).astype(np.uint8),
                "action": rng.standard_normal(6).astype(np.float32),
                "next.reward": np.array([1.0 if t == 9 and episode == 0 else -0.001], np.float32),
                "next.done": np.array([t == 9]), "source": np.array([source]),
                "task": "pick the cube"})
        dataset.save_episode()
    dataset.finalize()


@pytest.mark.slow  # ~45 s: an HVD run, then LeRobot's trainer in a subprocess
def test_lerobot_train_trains_smolvla_with_hvds_sample_weights(tmp_path):
    """The whole LeRobot-user path: HVD on SmolVLA (sample mode), export, then LeRobot's own
    lerobot-train with the exported weights through its SampleWeighter."""
    pytest.importorskip("num2words", reason="SmolVLA's processor needs LeRobot's smolvla extra")
    root = tmp_path / "cam"
    _image_dataset(root)
    policy = wrap_policy("lerobot_smolvla", hierarchy={"arm": "0:4", "gripper": "4:6"},
                         **{**FAST, "critic_chunk_size": 3})
    policy.fit(root, run_dir=tmp_path / "run")
    assert policy.adapter.loss_mode == "sample"
    weights = export_sample_weights(tmp_path / "run", tmp_path / "w.safetensors", root)
    vlm = policy.adapter.policy.config.vlm_model_name
    result = subprocess.run(
        [sys.executable, "-m", "hvd_adapters.export", "lerobot-train", "--policy.type=smolvla",
         f"--policy.vlm_model_name={vlm}", "--policy.load_vlm_weights=false",
         "--policy.num_vlm_layers=2", "--policy.chunk_size=4", "--policy.n_action_steps=4",
         "--policy.resize_imgs_with_padding=[32,32]", "--policy.tokenizer_max_length=16",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--dataset.repo_id=local/cam",
         f"--dataset.root={root}", "--steps=2", "--batch_size=4", "--log_freq=1",
         "--save_freq=2", "--num_workers=0", f"--output_dir={tmp_path / 'lerobot-out'}",
         "--wandb.enable=false", "--sample_weighting.type=hvd",
         f"--sample_weighting.progress_path={weights}"],
        capture_output=True, text=True, timeout=600,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"})
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    assert "Creating sample weighter: hvd" in log and "sample_weight_mean_weight" in log
