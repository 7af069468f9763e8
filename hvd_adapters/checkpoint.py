"""Checkpoint files: safetensors for tensors, JSON for everything else; never pickle.

Layout of a run folder (LeRobot-like):
    checkpoints/<step>/pretrained_model/   the policy (the adapter's save_pretrained)
    checkpoints/<step>/algorithm/          critics, normaliser, hierarchy, HVD config, weights
    checkpoints/<step>/training_state/     optimiser, scheduler, RNG, phase and step
    checkpoints/last                       a text file naming the newest complete checkpoint
A checkpoint is written into a temporary folder and renamed into place; `last` is replaced
(write + rename) only after that, so a crash never leaves a half-written checkpoint behind.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged or from something else."""


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True))


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: not a complete hvd-adapters checkpoint")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path} is not valid JSON ({err}); the checkpoint is damaged") from err


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: not a complete hvd-adapters checkpoint")
    return load_file(str(path))


def optimizer_to_files(optimizer: torch.optim.Optimizer) -> tuple[dict, dict[str, torch.Tensor]]:
    """Split an optimiser state dict into JSON (param groups, scalars) and named tensors."""
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for pid, slots in state["state"].items():
        for name, value in slots.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{name}"] = value
            else:
                scalars[f"{pid}.{name}"] = value
    return {"param_groups": state["param_groups"], "scalars": scalars}, tensors


def optimizer_from_files(meta: dict, tensors: dict[str, torch.Tensor]) -> dict:
    state: dict[int, dict] = {}
    for key, value in list(tensors.items()) + list(meta["scalars"].items()):
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def load_optimizer(optimizer: torch.optim.Optimizer, meta: dict, tensors: dict[str, torch.Tensor],
                   where: str | Path) -> None:
    """Load what optimizer_to_files wrote into `optimizer`, refusing a state whose parameters
    differ in number or shape: torch's load_state_dict checks neither shapes nor, within a group,
    which parameter is which, so such a state would fail (or mislead) only at the next step."""
    state = optimizer_from_files(meta, tensors)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    saved = [pid for group in state["param_groups"] for pid in group["params"]]
    misfits = [f"{len(saved)} parameters saved, {len(params)} in the network"] \
        if len(saved) != len(params) else []
    for pid, param in zip(saved, params, strict=False):
        for name, value in state["state"].get(pid, {}).items():
            if torch.is_tensor(value) and value.ndim and value.shape != param.shape:
                misfits.append(f"parameter {pid} {name} {tuple(value.shape)}, network "
                               f"{tuple(param.shape)}")
    if misfits:
        raise CheckpointError(
            f"{where}: the optimiser state does not fit the network ({'; '.join(misfits[:3])}); "
            "it was written by a version of hvd-adapters whose network had other parameters "
            "(e.g. per-level Q heads, before they were stacked): finish that phase with the "
            "version that wrote it, or start the run again")
    optimizer.load_state_dict(state)


def atomic_dir(final: Path, write: Callable[[Path], None]) -> Path:
    """Run `write(tmp_dir)` and rename tmp_dir to `final` only when it returned."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp.", dir=final.parent))
    try:
        write(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def point_last(checkpoints: Path, name: str) -> None:
    tmp = checkpoints / ".last.tmp"
    tmp.write_text(name + "\n")
    os.replace(tmp, checkpoints / "last")


def last_checkpoint(run_dir: Path) -> Path | None:
    pointer = run_dir / "checkpoints" / "last"
    if not pointer.is_file():
        return None
    path = run_dir / "checkpoints" / pointer.read_text().strip()
    return path if path.is_dir() else None
