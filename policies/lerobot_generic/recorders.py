"""One registry of element-wise loss recorders for LeRobot policies: dp, pi0 and the generic
`lerobot:<type>` family read a policy's IL loss per element through it.

LeRobot's policies compute their loss element-wise and reduce it before returning. A recorder
runs the policy's own `forward` as it is (its own noising, timestep or flow-time sampling) and
records the tensors the element-wise loss is made of, so nothing of the loss is copied:

- Diffusion (`DiffusionPolicy`): `DiffusionModel.compute_loss` forms
  `F.mse_loss(pred, target, reduction="none")` with target the noise ("epsilon") or the clean
  trajectory ("sample"). Recorded: the U-Net's output (a forward hook) and the scheduler's
  `add_noise` inputs (the instance's method shadowed for the call). With
  `do_mask_loss_for_padding`, LeRobot zeroes padded steps and still averages over all elements;
  the recorder zeroes them too, so the unit-weight mean is LeRobot's loss.
- ACT (`ACTPolicy`): `forward` computes `F.l1_loss(action, actions_hat, reduction="none")`.
  Recorded: the inner model's output (a forward hook on `policy.model`: `actions_hat` and the
  VAE's `mu`, `log_sigma_x2`). The KL term (`kl_weight * mean_b KL_b`) is per sample; it is
  spread over each sample's unpadded elements, element (b, t, d) carrying
  `kl_weight * KL_b * N / (B * n_b)` (N: unpadded elements of the batch, n_b: of sample b), so
  the masked mean with unit weights is ACT's loss and under HVD a sample's KL is weighted by the
  mean of its element weights.
- pi0 (`PI0Policy`, and subclasses such as policies/pi0's sized one): the inner
  `PI0Pytorch.forward` returns the velocity MSE unreduced, [B, chunk, max_action_dim], which
  `PI0Policy.forward` cuts to the real action dims and averages. `PI0Policy.forward` calls
  `self.model.forward(...)` directly, which no module hook sees, so the instance's `forward` is
  wrapped for the call and restored. LeRobot's pi0 averages padded steps too: no mask.

A policy is matched by class (`element_loss_for`): any subclass of a registered policy class has
the same inner structure. `mask` gives the elements the native loss counts (None: all).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from lerobot.policies.factory import get_policy_class


@dataclass(frozen=True)
class ElementLoss:
    """How to read a policy's IL loss per element by running its own forward."""

    compute: Callable[[Any, dict[str, Any]], torch.Tensor]  # (policy, batch) -> [B, T, D]
    mask: Callable[[Any, dict[str, Any]], torch.Tensor | None]  # -> [B, T, D] or None


def _all_elements(policy, batch: dict[str, Any]) -> None:
    return None


def _valid_steps(policy, batch: dict[str, Any]) -> torch.Tensor:
    valid = ~batch["action_is_pad"]
    return valid.unsqueeze(-1).expand(-1, -1, batch["action"].shape[-1]).float()


# ---- diffusion ----------------------------------------------------------------------------
def diffusion_element_loss(policy, batch: dict[str, Any]) -> torch.Tensor:
    model = policy.diffusion
    record: dict[str, torch.Tensor] = {}
    add_noise = model.noise_scheduler.add_noise

    def recording_add_noise(original, noise, timesteps):
        record["noise"], record["clean"] = noise, original
        return add_noise(original, noise, timesteps)

    handle = model.unet.register_forward_hook(lambda _m, _i, out: record.__setitem__("pred", out))
    model.noise_scheduler.add_noise = recording_add_noise
    try:
        policy.forward(batch)
    finally:
        handle.remove()
        del model.noise_scheduler.add_noise  # back to the class's method
    target = record["noise"] if policy.config.prediction_type == "epsilon" else record["clean"]
    elements = (record["pred"] - target).pow(2)
    if policy.config.do_mask_loss_for_padding:
        elements = elements * (~batch["action_is_pad"]).unsqueeze(-1)
    return elements


# ---- ACT ----------------------------------------------------------------------------------
def act_element_loss(policy, batch: dict[str, Any]) -> torch.Tensor:
    record: dict[str, Any] = {}
    handle = policy.model.register_forward_hook(lambda _m, _i, out: record.__setitem__("out", out))
    try:
        policy.forward(batch)
    finally:
        handle.remove()
    actions_hat, (mu, log_sigma_x2) = record["out"]
    elements = (batch["action"] - actions_hat).abs()
    if policy.config.use_vae and log_sigma_x2 is not None:
        kld = (-0.5 * (1 + log_sigma_x2 - mu.pow(2) - log_sigma_x2.exp())).sum(-1)  # [B]
        valid = (~batch["action_is_pad"]).sum(1).to(elements.dtype)  # unpadded steps per sample
        share = valid.sum() / (len(valid) * valid.clamp(min=1))  # N / (B n_b), dims cancel
        elements = elements + (policy.config.kl_weight * kld * share).view(-1, 1, 1)
    return elements


# ---- pi0 ----------------------------------------------------------------------------------
@contextlib.contextmanager
def recording_pi0_loss(policy):
    """Capture `PI0Pytorch.forward`'s output, the velocity MSE [B, chunk, max_action_dim], while
    `PI0Policy.forward` runs (the instance's `forward` wrapped, then restored)."""
    record: dict[str, torch.Tensor] = {}
    model = policy.model
    shadowed = model.__dict__.get("forward")  # set when LeRobot compiled it
    inner = model.forward

    def recording_forward(*args, **kwargs):
        record["loss"] = inner(*args, **kwargs)
        return record["loss"]

    model.forward = recording_forward
    try:
        yield record
    finally:
        if shadowed is None:
            del model.forward
        else:
            model.forward = shadowed


def pi0_element_loss(policy, batch: dict[str, Any]) -> torch.Tensor:
    with recording_pi0_loss(policy) as record:
        policy.forward(batch)
    return record["loss"][:, :, : batch["action"].shape[-1]]


# ---- the registry -------------------------------------------------------------------------
# LeRobot policy type -> recorder; a policy class matches its type's class or any subclass
ELEMENT_LOSSES: dict[str, ElementLoss] = {
    "act": ElementLoss(act_element_loss, _valid_steps),
    "diffusion": ElementLoss(diffusion_element_loss, _all_elements),
    "pi0": ElementLoss(pi0_element_loss, _all_elements),
}


def element_loss_for(policy_cls: type) -> ElementLoss | None:
    """The recorder of `policy_cls` (a LeRobot `PreTrainedPolicy` class): the first registered
    type whose policy class it is or derives from; None when none matches."""
    for policy_type, loss in ELEMENT_LOSSES.items():
        if issubclass(policy_cls, get_policy_class(policy_type)):
            return loss
    return None
