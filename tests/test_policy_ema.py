"""The policy's weight average (policy_ema_decay, optim.ParameterEMA): its update rule by hand,
the run's policy is the average, and a run killed mid-phase-2 resumes it bit-identically."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file
from test_reliability import TINY, _cli

from hvd_adapters.config import ConfigError, HVDConfig
from hvd_adapters.optim import ParameterEMA


def test_the_average_follows_its_warmed_up_decay_by_hand():
    param = torch.nn.Parameter(torch.tensor([2.0]))
    ema = ParameterEMA([param], max_decay=0.9)
    ema.update()  # t = 0: d = 1 - 1^-0.75 = 0, the average is the weights
    assert ema.shadow[0].item() == pytest.approx(2.0)
    with torch.no_grad():
        param.fill_(4.0)
    ema.update()  # t = 1: d = 1 - 2^-0.75 = 0.4054
    d = 1 - 2 ** -0.75
    assert ema.shadow[0].item() == pytest.approx(d * 2.0 + (1 - d) * 4.0)
    assert ema.decay(10**6) == 0.9  # capped at max_decay
    ema.copy_to_params()
    assert param.item() == pytest.approx(d * 2.0 + (1 - d) * 4.0)


def test_a_restored_average_must_fit_the_parameters():
    ema = ParameterEMA([torch.nn.Parameter(torch.zeros(3))], 0.99)
    with pytest.raises(ValueError, match="do not match"):
        ema.load({"shadow.0": torch.zeros(4)}, 5)
    ema.load({"shadow.0": torch.ones(3)}, 5)
    assert ema.steps == 5 and torch.equal(ema.shadow[0], torch.ones(3))


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5])
def test_a_decay_outside_0_1_is_refused(bad):
    with pytest.raises(ConfigError, match=r"policy_ema_decay must be in \[0, 1\)"):
        HVDConfig(policy_ema_decay=bad).validate()


def test_the_runs_policy_is_the_average_and_a_killed_run_resumes_it(toy_root, tmp_path):
    args = ["--policy", "dp", "--dataset", str(toy_root), *TINY, "--set", "method=il_expert",
            "--set", "policy_steps=6", "--set", "save_freq=3", "--set", "policy_ema_decay=0.9"]
    ref = _cli([*args, "--out", str(tmp_path / "ref")])
    assert ref.returncode == 0, ref.stderr[-2000:]
    raw = _cli([*args[:-2], "--out", str(tmp_path / "raw")])
    assert raw.returncode == 0, raw.stderr[-2000:]
    model = "pretrained_model/model.safetensors"
    final = load_file(str(tmp_path / "ref/checkpoints/policy-000006" / model))
    # the same steps without the average end on other weights; the mid-phase checkpoint holds
    # the raw ones, the same as the run without the average at that step
    assert any(not torch.equal(v, load_file(str(tmp_path / "raw/checkpoints/policy-000006" /
                                                 model))[k]) for k, v in final.items())
    mid, mid_raw = (load_file(str(tmp_path / r / "checkpoints/policy-000003" / model))
                    for r in ("ref", "raw"))
    assert all(torch.equal(v, mid_raw[k]) for k, v in mid.items())
    assert (tmp_path / "ref/checkpoints/policy-000003/training_state/policy_ema.safetensors"
            ).is_file()

    run = tmp_path / "killed"
    first = _cli([*args, "--out", str(run)], HVD_STOP_AFTER_STEP="policy:5")
    assert first.returncode == 137, first.stderr[-2000:]
    second = _cli(["--out", str(run), "--resume"])
    assert second.returncode == 0, second.stderr[-2000:]
    resumed = load_file(str(run / "checkpoints/policy-000006" / model))
    assert set(resumed) == set(final)
    assert all(torch.equal(v, final[k]) for k, v in resumed.items())
