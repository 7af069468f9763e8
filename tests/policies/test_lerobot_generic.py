"""The generic LeRobot adapter (policies/lerobot_generic): naming, loss modes, the per-sample
weight combination, loading LeRobot checkpoints, and an HVD run on ACT."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hvd_adapters.adapter import AdapterError, DatasetFeatures, example_batch, get_adapter_class
from hvd_adapters.cli import main
from hvd_adapters.hierarchy import PRESETS
from hvd_adapters.objectives import per_element_weights, policy_loss
from hvd_adapters.wrap import HVDPolicy, wrap_policy
from hvd_policies.lerobot_generic.adapter import ACTAdapter, LeRobotAdapter, SmolVLAAdapter

STATE_ONLY = DatasetFeatures(action_dim=21, state_dim=24, tasks=["reach"])
TINY = {"preset": "tiny"}


@pytest.fixture(scope="module")
def smolvla():
    torch.manual_seed(0)
    features = SmolVLAAdapter.contract_features()
    return SmolVLAAdapter.build(features, TINY), features


def test_lerobot_type_names_resolve_to_the_generic_adapter_bound_to_it():
    cls = get_adapter_class("lerobot:act")
    assert issubclass(cls, LeRobotAdapter) and cls.policy_type == "act"
    assert cls.name == "lerobot:act"
    assert get_adapter_class("lerobot:act") is cls  # one class per name
    path_cls = get_adapter_class("lerobot:/some/lerobot/checkpoint")
    assert path_cls.bound_path == "/some/lerobot/checkpoint" and path_cls.policy_type is None


def test_unknown_family_or_type_is_refused_with_the_registered_names():
    with pytest.raises(AdapterError, match="unknown policy 'nofamily:act'"):
        get_adapter_class("nofamily:act")
    with pytest.raises(AdapterError, match="cannot load the LeRobot policy 'no_such_policy'"):
        get_adapter_class("lerobot:no_such_policy").build(STATE_ONLY, {})


def test_bare_generic_adapter_asks_for_a_type_or_path():
    with pytest.raises(AdapterError, match="lerobot:<type>"):
        LeRobotAdapter.build(STATE_ONLY, {})


def test_act_runs_in_element_mode_and_smolvla_in_sample_mode(smolvla):
    act = ACTAdapter.build(STATE_ONLY, TINY)
    assert act.loss_mode == "element" and act.options["loss_mode"] == "element"
    assert smolvla[0].loss_mode == "sample"


def test_policy_without_element_or_per_sample_loss_is_refused_naming_the_method():
    features = DatasetFeatures(action_dim=21, state_dim=24,
                               image_shapes={"observation.images.head": (3, 16, 16)})
    with pytest.raises(AdapterError, match=r"VQBeTPolicy.forward lacks the `reduction` argument"):
        get_adapter_class("lerobot:vqbet").build(features, {})


def test_forcing_a_loss_mode_the_policy_lacks_is_refused():
    with pytest.raises(AdapterError, match="ACTPolicy.forward has no `reduction` argument"):
        ACTAdapter.build(STATE_ONLY, {**TINY, "loss_mode": "sample"})
    with pytest.raises(AdapterError, match="no element-wise loss is known for SmolVLAPolicy"):
        SmolVLAAdapter.build(SmolVLAAdapter.contract_features(), {**TINY, "loss_mode": "element"})


def test_sample_mode_weights_each_sample_by_the_dim_share_mean_of_its_level_weights(smolvla):
    adapter, features = smolvla
    batch = example_batch(adapter.spec, features, 4, seed=1)
    hierarchy = PRESETS["r1_21dof"]
    level_weights = torch.tensor([[0.5, 2.0, 1.0], [1.0, 1.0, 1.0], [3.0, 0.0, 0.2],
                                  [0.1, 0.1, 4.0]])
    w = per_element_weights(level_weights, hierarchy.level_of_dim(21), adapter.spec.horizon)
    torch.manual_seed(3)
    elements = adapter.per_element_loss(batch)
    loss, _, _ = policy_loss(elements, w, torch.zeros(4, dtype=torch.bool), beta=0.0,
                             element_mask=adapter.loss_mask(batch))
    torch.manual_seed(3)
    per_sample, _ = adapter.policy.forward(adapter._lerobot_batch(batch), reduction="none")
    shares = torch.tensor([len(level.dims) / 21 for level in hierarchy.levels])
    expected = (per_sample * (level_weights * shares).sum(1)).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)


def test_sample_mode_native_loss_is_lerobots_mean_loss_when_nothing_is_padded(smolvla):
    adapter, features = smolvla
    batch = example_batch(adapter.spec, features, 3, seed=2)
    batch["action_is_pad"][:] = False
    torch.manual_seed(4)
    native = adapter.native_loss(batch)
    torch.manual_seed(4)
    lerobot_mean, _ = adapter.policy.forward(adapter._lerobot_batch(batch))
    assert native.item() == pytest.approx(lerobot_mean.item(), rel=1e-6)


def test_act_element_loss_without_vae_is_the_l1_error_of_the_prediction():
    adapter = ACTAdapter.build(STATE_ONLY, {**TINY, "config": {"use_vae": False}})
    batch = example_batch(adapter.spec, STATE_ONLY, 3, seed=5)
    adapter.eval()  # no dropout: the two passes see the same network
    elements = adapter.per_element_loss(batch)
    predicted = adapter.policy.model(adapter._lerobot_batch(batch))[0]
    assert torch.allclose(elements, (batch["action"] - predicted).abs(), atol=1e-6)


def test_a_lerobot_checkpoint_folder_loads_through_lerobot_colon_path(tmp_path):
    torch.manual_seed(0)
    source = ACTAdapter.build(STATE_ONLY, TINY)
    source.policy.save_pretrained(tmp_path / "act_ckpt")  # LeRobot's own format
    loaded = get_adapter_class(f"lerobot:{tmp_path / 'act_ckpt'}").build(STATE_ONLY, {})
    assert loaded.options["type"] == "act" and loaded.loss_mode == "element"
    obs = example_batch(source.spec, STATE_ONLY, 2, seed=6, with_actions=False)
    assert torch.allclose(source.sample_actions(obs), loaded.sample_actions(obs))
    wrong = DatasetFeatures(action_dim=7, state_dim=24)
    with pytest.raises(AdapterError, match="does not fit the dataset"):
        get_adapter_class(f"lerobot:{tmp_path / 'act_ckpt'}").build(wrong, {})


def test_adapter_checkpoint_is_a_lerobot_checkpoint(tmp_path):
    from lerobot.policies.act.modeling_act import ACTPolicy

    adapter = ACTAdapter.build(STATE_ONLY, TINY)
    adapter.save_pretrained(tmp_path / "adapter")
    policy = ACTPolicy.from_pretrained(tmp_path / "adapter")
    for a, b in zip(policy.state_dict().values(), adapter.policy.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    assert json.loads((tmp_path / "adapter" / "hvd_adapter.json").read_text())["adapter"] == "act"


def test_an_adapter_folder_saved_with_its_lerobot_checkpoint_in_lerobot_still_loads(tmp_path):
    """The layout before the folder was the LeRobot checkpoint: lerobot/ + hvd's config.json."""
    torch.manual_seed(0)
    adapter = ACTAdapter.build(STATE_ONLY, TINY)
    folder = tmp_path / "old"
    adapter.policy.save_pretrained(folder / "lerobot")
    (folder / "config.json").write_text(json.dumps({
        "adapter": "act", "format_version": 1, "spec": adapter.spec.to_dict(),
        "features": adapter.features.to_dict(), "options": {**adapter.options, "path": "lerobot"}}))
    loaded = ACTAdapter.from_pretrained(folder)
    obs = example_batch(adapter.spec, STATE_ONLY, 2, seed=6, with_actions=False)
    assert torch.allclose(adapter.sample_actions(obs), loaded.sample_actions(obs))


def test_diffusion_and_pi0_run_in_element_mode_through_the_recorder_registry():
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from hvd_policies.lerobot_generic.recorders import ELEMENT_LOSSES, element_loss_for
    from hvd_policies.pi0.model import SizedPI0Policy

    diffusion = get_adapter_class("lerobot:diffusion").build(STATE_ONLY, TINY)
    assert diffusion.loss_mode == "element"
    # state-only: a zero-width environment state, so the U-Net reads the state once
    assert tuple(diffusion.policy.config.env_state_feature.shape) == (0,)
    features = LeRobotAdapter.bind("pi0").contract_features()
    pi0 = get_adapter_class("lerobot:pi0").build(features, TINY)
    assert pi0.loss_mode == "element" and isinstance(pi0.policy, SizedPI0Policy)
    assert element_loss_for(SizedPI0Policy) is ELEMENT_LOSSES["pi0"]  # a subclass: the same
    assert element_loss_for(SmolVLAPolicy) is None


def test_the_dp_adapter_and_lerobot_diffusion_record_the_same_element_loss():
    """One recorder for both: the same LeRobot network and batch give the same elements."""
    from hvd_policies.dp.adapter import DiffusionPolicyAdapter

    torch.manual_seed(0)
    dp = DiffusionPolicyAdapter.build(STATE_ONLY, {"preset": "tiny"})
    generic = get_adapter_class("lerobot:diffusion").build(STATE_ONLY, TINY)
    generic.policy.load_state_dict(dp.policy.state_dict())
    batch = example_batch(dp.spec, STATE_ONLY, 3, seed=2)
    torch.manual_seed(4)
    ours = dp.per_element_loss(batch)
    torch.manual_seed(4)
    theirs = generic.per_element_loss(batch)
    assert ours.shape == (3, dp.spec.horizon, 21) and torch.equal(ours, theirs)


FAST = dict(critic="tiny", critic_steps=6, policy_steps=4, critic_chunk_size=4, log_freq=2,
            critic_batch_size=16, policy_batch_size=8, policy_options=TINY, progress=False)


def test_hvd_trains_lerobot_act_and_reloads_it(toy_data, tmp_path):
    policy = wrap_policy("lerobot:act", **FAST)
    policy.fit(toy_data, run_dir=tmp_path / "run")
    assert policy.adapter.loss_mode == "element"
    restored = HVDPolicy.from_pretrained(tmp_path / "run")
    assert type(restored.adapter).policy_type == "act"
    obs = {"observation.state": toy_data.state[3].numpy()}
    for p in (policy, restored):
        p.reset()
    a = np.stack([policy.select_action(obs) for _ in range(3)])
    b = np.stack([restored.select_action(obs) for _ in range(3)])
    assert np.allclose(a, b, atol=1e-6) and a.shape == (3, 21)


def test_cli_trains_act_by_its_registered_name(toy_root, tmp_path):
    out = tmp_path / "act-run"
    code = main(["--policy", "act", "--dataset", str(toy_root), "--out", str(out),
                 "--set", "critic_preset=tiny", "--set", "critic_steps=4", "--set",
                 "policy_steps=2", "--set", "critic_chunk_size=4", "--set", "log_freq=2",
                 "--set", "policy_options={preset: tiny}", "--set", "progress=false"])
    assert code == 0
    assert json.loads((out / "summary.json").read_text())["policy"] == "act"
