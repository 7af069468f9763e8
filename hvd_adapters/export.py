"""Back to LeRobot: a run's policy as a plain LeRobot checkpoint folder, and HVD's weights for
`lerobot-train`.

    hvd-wrap export RUN_OR_CHECKPOINT --out DIR                # export_lerobot
    hvd-wrap export RUN --out DIR --weights [--dataset ROOT]   # also DIR/hvd_weights.safetensors
    python -m hvd_adapters.export lerobot-train --sample_weighting.type=hvd \\
        --sample_weighting.progress_path=DIR/hvd_weights.safetensors ...   # lerobot-train + HVD

Every checkpoint of a LeRobot-based backbone is a LeRobot checkpoint already
(`RUN/checkpoints/last/pretrained_model`: hvd_adapters/checkpoint.py), which LeRobot loads with
`PreTrainedConfig.from_pretrained` + `get_policy_class(cfg.type).from_pretrained(...)`,
`make_policy` or `lerobot-eval --policy.path=...`, and whose processors
(`make_pre_post_processors(cfg, pretrained_path=...)`) carry HVD's statistics; a state-only
policy is fed `observation.state` alone. `export_lerobot` remains for what a checkpoint is not:

    DIR/pretrained_model/   the policy as one plain LeRobot checkpoint: pi0's LoRA merged into
                            its weights (`merge_lora()`; a run's pi0 checkpoint is peft's adapter
                            over its base, or the merged weights beside the base), every other
                            LeRobot-based backbone's checkpoint folder as it is
    DIR/algorithm/          HVD's critics, normaliser, hierarchy and cached advantages, as trained
    DIR/hvd_export.json     where it came from, and the dataset features the critics were built
                            for (`hvd_adapters.guided.GuidedPolicy(policy, DIR)`)

A backbone with no LeRobot policy (an adapter holding no `PreTrainedPolicy` as `.policy` nor
handing one back from `merge_lora()`, e.g. wbvima) is refused.

`HVDSampleWeighter` is LeRobot 0.6.1's `SampleWeighter` interface
(`lerobot.utils.sample_weighting`) over the weights file. LeRobot's factory
`make_sample_weighter` knows only the types "rabc" and "uniform", so `install_sample_weighter()`
wraps it to add the type "hvd" (others pass through unchanged), and `lerobot_train_main` runs
LeRobot's own `lerobot_train.main()` with it installed. The weight of frame b is one number (a
`SampleWeighter` weights a sample, not an action dim):

    s_b = sum_i (|D_i| / D) * w_i[b]  +  beta * 1[b is expert] / p_expert,   then s /= mean(s)

(the dim-share-weighted mean of the level weights, as the generic adapter's sample mode; plus the
Eq. 10 BC term in expectation over batches, p_expert the expert share of the frames). LeRobot
divides the weighted loss by the batch's weight sum; with weights of dataset mean 1 that changes
the loss's scale from batch to batch, not its direction. `lerobot-train` weights only policies
whose `forward` takes `reduction="none"` (in 0.6.1: pi0, pi0.5, smolvla, evo1, molmoact2; not
act, diffusion or vqbet).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import torch
from lerobot.utils.sample_weighting import SampleWeighter
from safetensors import safe_open
from safetensors.torch import save_file

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.adapter import (
    AdapterError,
    BackboneAdapter,
    get_adapter_class,
    read_adapter_config,
)
from hvd_adapters.config import HVDConfig
from hvd_adapters.data.normalize import Normalizer
from hvd_adapters.data.offline import DatasetError
from hvd_adapters.data.windows import critic_rows_for_policy
from hvd_adapters.extraction import get_method, run_level_weights
from hvd_adapters.folders import check_out_folder
from hvd_adapters.frames import training_frames
from hvd_adapters.hierarchy import ActionHierarchy
from hvd_adapters.weights import sample_weights

PRETRAINED, ALGORITHM, EXPORT_INFO = ckpt.PRETRAINED, ckpt.ALGORITHM, ckpt.EXPORT_INFO
WEIGHTS_FILE = "hvd_weights.safetensors"


class ExportError(ValueError):
    """A run or checkpoint that cannot be exported as asked."""


# ---- the policy ---------------------------------------------------------------------------------
def resolve_checkpoint(run_or_checkpoint_dir: str | Path) -> Path:
    """A run folder (its newest checkpoint) or one checkpoint folder."""
    path = Path(run_or_checkpoint_dir)
    if ckpt.RunFolder(path).checkpoints.is_dir() or (path / ckpt.CHECKSUMS).is_file():
        path = ckpt.resolve(path)  # the newest checkpoint, its files checked against checksums
    if not ckpt.CheckpointFolder(path).hvd_json.is_file() or not (path / PRETRAINED).is_dir():
        raise ExportError(
            f"{run_or_checkpoint_dir} is neither an hvd-adapters run folder nor a checkpoint "
            f"(no {PRETRAINED}/ and {ALGORITHM}/{ckpt.HVD_JSON}); pass runs/<name> or "
            "runs/<name>/checkpoints/<step>"
        )
    return path


def lerobot_policy_of(adapter: BackboneAdapter):
    """The LeRobot `PreTrainedPolicy` an adapter trains (LoRA merged for pi0)."""
    from lerobot.policies.pretrained import PreTrainedPolicy

    policy = adapter.merge_lora() if hasattr(adapter, "merge_lora") else getattr(
        adapter, "policy", None)
    if not isinstance(policy, PreTrainedPolicy):
        raise ExportError(
            f"the {adapter.name!r} adapter holds no LeRobot policy (a PreTrainedPolicy as "
            "`.policy`, or one returned by `merge_lora()`), so it has no LeRobot checkpoint to "
            "export; its own format is pretrained_model/ of the run"
        )
    return policy


def condition_note(adapter) -> str:
    """What a user must add to deploy an advantage-conditioned policy outside hvd-adapters (its
    indicators, all positive), from the adapter's condition_deploy."""
    dim = adapter.features.condition_dim
    where = type(adapter).condition_deploy.format(dim=dim) or (
        f"feed its {dim} advantage indicators, every one +1, as the {adapter.name!r} adapter's "
        "'condition' input")
    return (f"this policy was trained by advantage conditioning ({dim} indicators): to sample "
            f"the good behaviour, {where}; LeRobot's own select_action samples without "
            "classifier-free guidance")


def export_lerobot(run_or_checkpoint_dir: str | Path, out_dir: str | Path) -> Path:
    """Write the trained backbone as one plain LeRobot checkpoint (see the module docstring);
    returns `out_dir/pretrained_model`, the folder LeRobot's `from_pretrained` takes."""
    source = resolve_checkpoint(run_or_checkpoint_dir)
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"export folder {out} is not empty; choose another --out")
    meta = ckpt.read_json(ckpt.CheckpointFolder(source).hvd_json)
    adapter = ckpt.load_adapter(get_adapter_class(meta["adapter"]), source / PRETRAINED)
    merges = hasattr(adapter, "merge_lora")
    policy = lerobot_policy_of(adapter)

    def write(tmp: Path) -> None:
        if merges:  # the merged weights, LeRobot's processors with the run's statistics
            policy.save_pretrained(tmp / PRETRAINED)
            ckpt.save_lerobot_processors(adapter, Normalizer.from_dict(meta["normalizer"]),
                                         tmp / PRETRAINED)
        else:  # the checkpoint is LeRobot's already
            shutil.copytree(source / PRETRAINED, tmp / PRETRAINED)
        shutil.copytree(source / ALGORITHM, tmp / ALGORITHM)
        ckpt.write_json(tmp / EXPORT_INFO, {
            "source_checkpoint": str(source.resolve()),
            "adapter": meta["adapter"],
            "lerobot_policy_type": policy.config.type,
            "inputs": sorted(policy.config.input_features),
            "features": adapter.features.to_dict(),  # the critic's build (guided.GuidedPolicy)
            **({"condition": condition_note(adapter)} if adapter.features.condition_dim else {}),
        })

    ckpt.atomic_dir(out, write)
    return out / PRETRAINED


# ---- HVD's weights for lerobot-train ------------------------------------------------------------
def export_sample_weights(run_or_checkpoint_dir: str | Path, out_file: str | Path,
                          dataset_root: str | Path | None = None,
                          expert_episodes: list[int] | None = None) -> Path:
    """Per-frame HVD weights for LeRobot's `SampleWeighter` (see the module docstring), keyed by
    the dataset's global frame `index` (what LeRobot's batches carry). `expert_episodes`: for a
    dataset without a `source` column; default: the ones the run was trained with (its
    config.json, from `--expert-episodes`)."""
    source = resolve_checkpoint(run_or_checkpoint_dir)
    meta = ckpt.read_json(ckpt.CheckpointFolder(source).hvd_json)
    if not meta.get("has_critics"):
        raise ExportError(f"{source} was trained without critics (method "
                          f"{meta['config'].get('method')!r}): it has no HVD weights")
    config = HVDConfig.from_checkpoint(meta["config"], where=str(source))
    if get_method(config.method).condition_dim(config, len(meta["hierarchy"]["levels"])):
        raise ExportError(f"{source} was trained by advantage conditioning (method "
                          f"{config.method!r}): its policy takes indicators, not sample "
                          "weights; export it without --weights")
    hierarchy = ActionHierarchy.from_dict(meta["hierarchy"])
    cached = ckpt.load_tensors(ckpt.CheckpointFolder(source).advantages)
    advantages, values = cached["advantages"], cached.get("values")
    try:  # the frames (and expert flags) the run trained on, in its advantages' rows
        frames = training_frames(source, config.tasks, config.critic_chunk_size,
                                 advantages.shape[0], dataset_root, expert_episodes,
                                 fingerprint=(meta.get("data_report") or {}).get("fingerprint"))
    except DatasetError as err:
        raise ExportError(str(err)) from err
    index, data, is_expert = frames.index, frames.data, frames.is_expert
    adapter_config = read_adapter_config(source / PRETRAINED)
    spec = adapter_config["spec"]
    factorises = get_adapter_class(adapter_config["adapter"]).factorises_by_part
    # [N, L], per critic chunk, as the run's phase 2 used them (per part or whole body)
    level_weights, _ = run_level_weights(config, advantages, values, factorises)
    # frame h's sample trains the window from h + action_offset: the critic chunk there
    level_weights = level_weights[critic_rows_for_policy(data, spec.get("action_offset", 0))]
    weight, _ = sample_weights(level_weights, hierarchy.level_of_dim(spec["action_dim"]),
                               is_expert, config.beta)
    out = Path(out_file)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file({"index": index, "weight": weight.float().contiguous(),
               "level_weights": level_weights.float().contiguous(), "is_expert": is_expert},
              str(out), metadata={"levels": json.dumps(list(hierarchy.names)),
                                  "beta": str(config.beta), "source": str(source.resolve()),
                                  "formula": "mean_d w_level(d) + beta * expert / p_expert, "
                                             "scaled to mean 1"})
    return out


class HVDSampleWeighter(SampleWeighter):
    """LeRobot's `SampleWeighter` over a weights file written by `export_sample_weights`: the
    weight of each frame, looked up by the batch's global frame "index"."""

    def __init__(self, path: str | Path, device: torch.device | str = "cpu"):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"HVD weights file {path} does not exist; write it with "
                                    "`hvd-wrap export RUN --out DIR --weights`")
        with safe_open(str(path), framework="pt") as f:
            index, weight = f.get_tensor("index"), f.get_tensor("weight")
        self.device = torch.device(device)
        table = torch.full((int(index.max()) + 1,), float("nan"))
        table[index] = weight
        self.table = table.to(self.device)
        self.num_frames = len(index)
        self.path = path

    def compute_batch_weights(self, batch: dict) -> tuple[torch.Tensor, dict]:
        if "index" not in batch:
            raise KeyError("HVD sample weights are looked up by the batch's 'index' (the "
                           "dataset's global frame index); this batch has none")
        idx = torch.as_tensor(batch["index"]).reshape(-1).long().to(self.device)
        if int(idx.max()) >= len(self.table) or torch.isnan(self.table[idx]).any():
            raise KeyError(f"frames {idx.tolist()[:5]} are not all in {self.path}: weights "
                           "written for another dataset?")
        weights = self.table[idx]
        return weights, {"mean_weight": weights.mean().item(), "max_weight": weights.max().item()}

    def get_stats(self) -> dict:
        return {"type": "hvd", "frames": self.num_frames, "path": str(self.path)}


def install_sample_weighter() -> None:
    """Teach LeRobot's `make_sample_weighter` the type "hvd" (config.progress_path, or
    config.extra_params["path"], names the weights file); every other type goes to LeRobot's own
    factory unchanged. Idempotent."""
    from lerobot.utils import sample_weighting

    original = sample_weighting.make_sample_weighter
    if getattr(original, "_hvd", False):
        return

    def make_sample_weighter(config, policy, device, dataset_root=None, dataset_repo_id=None):
        if config is not None and config.type == "hvd":
            path = config.extra_params.get("path", config.progress_path)
            if path is None:
                raise ValueError("sample_weighting.type=hvd needs the weights file: "
                                 "--sample_weighting.progress_path=PATH/hvd_weights.safetensors")
            return HVDSampleWeighter(path, device)
        return original(config, policy, device, dataset_root=dataset_root,
                        dataset_repo_id=dataset_repo_id)

    make_sample_weighter._hvd = True
    sample_weighting.make_sample_weighter = make_sample_weighter


def lerobot_train_main(argv: list[str]) -> None:
    """LeRobot's own `lerobot-train` (its `main()`, its argument parsing) with the "hvd" sample
    weighting installed."""
    from lerobot.scripts import lerobot_train

    install_sample_weighter()
    sys.argv = ["lerobot-train", *argv]
    lerobot_train.main()


# ---- the command line -------------------------------------------------------------------------
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `hvd-wrap export` to hvd-wrap's sub-commands."""
    parser = subparsers.add_parser(
        "export", help="write a trained policy as a LeRobot checkpoint (+ HVD's sample weights)")
    parser.add_argument("run", help="run folder or checkpoint folder")
    parser.add_argument("--out", required=True, help="export folder (must be new or empty)")
    parser.add_argument("--weights", action="store_true",
                        help=f"also write OUT/{WEIGHTS_FILE} for lerobot-train's SampleWeighter")
    parser.add_argument("--dataset", help="the run's dataset root (default: from the run's "
                        "config.json); needed with --weights")
    parser.add_argument("--expert-episodes", metavar="0,1,5",
                        help="with --weights, for a dataset without a 'source' column: the "
                        "expert episodes' episode_index values (default: the run's own "
                        "--expert-episodes, from its config.json)")
    parser.set_defaults(func=run_export)


def run_export(args) -> int:
    import tempfile

    from hvd_adapters.config import ConfigError
    from hvd_adapters.data.offline import DatasetError

    try:
        out = Path(args.out)
        check_out_folder(out)  # a file, or a place that cannot be written: before any work
        if out.exists() and any(out.iterdir()):  # before any work: a retry names it at once
            raise FileExistsError(f"export folder {out} is not empty; choose another --out")
        with tempfile.TemporaryDirectory(prefix="hvd-export-") as staging:
            weights = None
            if args.weights:  # first: weights that cannot be made leave no export folder
                from hvd_adapters.data.episodes import parse_expert_episodes

                weights = export_sample_weights(
                    args.run, Path(staging) / WEIGHTS_FILE, args.dataset,
                    parse_expert_episodes(getattr(args, "expert_episodes", None)))
            pretrained = export_lerobot(args.run, out)
            print(f"wrote {pretrained} (load it with LeRobot's from_pretrained / make_policy)")
            note = ckpt.read_json(out / EXPORT_INFO).get("condition")
            if note:
                print(f"note: {note}")
            if weights is not None:
                weights = Path(shutil.move(weights, out / WEIGHTS_FILE))
                print(f"wrote {weights} (python -m hvd_adapters.export lerobot-train "
                      f"--sample_weighting.type=hvd --sample_weighting.progress_path={weights} "
                      "...)")
    except (ExportError, AdapterError, ckpt.CheckpointError, FileExistsError, DatasetError,
            ConfigError) as err:
        print(f"hvd-wrap: error: {err}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m hvd_adapters.export lerobot-train ARGS...` (LeRobot's trainer + HVD weights) or
    `python -m hvd_adapters.export export RUN --out DIR` (as `hvd-wrap export`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "lerobot-train":
        lerobot_train_main(argv[1:])
        return 0
    parser = argparse.ArgumentParser(prog="python -m hvd_adapters.export")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

