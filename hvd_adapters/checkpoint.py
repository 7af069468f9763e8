"""The run folder on disk: its layout (every file name, `RunFolder` / `CheckpointFolder`), a
policy's checkpoint written and read (`save_checkpoint`, `save_policy`, `load_policy`,
`resume_run`), and the files under it: safetensors for tensors, JSON for everything else; never
pickle.

Layout of a run folder (LeRobot's, `lerobot/common/train_utils.py`'s `save_checkpoint`):
    config.json                    the run's settings (HVDConfig.to_dict, nested as parsed;
                                   a run folder of the earlier flat layout also has
                                   train_config.json, no longer read)
    logs/metrics.jsonl, logs/<phase>.csv   the training log (engine.RunLog)
    summary.json, summary.md, curves.png   the run summary (report.py)
    checkpoints/<phase>-<step>/    one checkpoint (`<step>` below):
    <step>/pretrained_model/       the policy: for a LeRobot-based backbone a LeRobot checkpoint
                                   (config.json with its `type`, model.safetensors,
                                   policy_pre/postprocessor.json carrying HVD's normalisation
                                   statistics) with HVD's adapter metadata beside it
                                   (hvd_adapter.json); other backbones: their own save_pretrained
    <step>/algorithm/              hvd.json (normaliser, hierarchy, HVD config, diagnostics),
                                   q, q_target, v and the cached advantages (safetensors)
    <step>/training_state/         rng.safetensors; state.json (phase, step, the optimiser's
                                   groups and scalars, the schedule) + optimizer.safetensors;
                                   with policy_ema_decay, mid-phase-2: policy_ema.safetensors
                                   (the weight average; pretrained_model holds the raw weights
                                   until the phase's last checkpoint, which holds the average)
    <step>/checksums.json          sha256 and size of every file above, written last
    checkpoints/last               a relative symlink to the newest complete checkpoint, as
                                   LeRobot's `update_last_checkpoint` makes it (runs written before
                                   it was a symlink hold a text file naming it; both are read)
A checkpoint is written into a temporary folder and renamed into place; `last` is replaced
(a new symlink renamed over it) only after that, so a crash never leaves a half-written
checkpoint behind. Loading verifies checksums.json first (`verify_checksums`), so a file damaged
later (cut short by a full disk, changed by a copy) is named before anything reads it;
`--resume` then falls back to the newest intact checkpoint (`intact_checkpoints`). `prune`
keeps the newest `keep_last`.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from hvd_adapters import objectives
from hvd_adapters.adapter import AdapterError, get_adapter_class
from hvd_adapters.config import HVDConfig, saved_tree
from hvd_adapters.critics.build import build_critics
from hvd_adapters.data.normalize import EPS, Normalizer
from hvd_adapters.distributed import is_main_process
from hvd_adapters.hierarchy import ActionHierarchy
from hvd_adapters.policy_state import PolicyState

CHECKPOINT_FORMAT = 1  # algorithm/hvd.json's and training_state/state.json's format_version

# ---- the layout: every name in a run folder, its checkpoints and an export's HVD files ------
CONFIG_JSON = "config.json"
SUMMARY_JSON = "summary.json"
SUMMARY_MD = "summary.md"
EVAL_REPORT_JSON = "eval_report.json"  # `hvd-wrap eval` of a run, beside its summary
CURVES_PNG = "curves.png"
LOGS = "logs"
METRICS_JSONL = "metrics.jsonl"
CHECKPOINTS = "checkpoints"
LAST = "last"
PRETRAINED = "pretrained_model"
ALGORITHM = "algorithm"
HVD_JSON = "hvd.json"
TRAINING_STATE = "training_state"
STATE_JSON = "state.json"
CHECKSUMS = "checksums.json"
EXPORT_INFO = "hvd_export.json"  # an `hvd-wrap export` folder's record (beside its algorithm/)
_NAME = re.compile(r"^(critics|policy)-(\d+)$")
_PHASE_ORDER = {"critics": 0, "policy": 1}


class RunFolder:
    """The paths of a run folder (the module docstring's layout)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    config_json = property(lambda self: self.root / CONFIG_JSON)
    summary_json = property(lambda self: self.root / SUMMARY_JSON)
    summary_md = property(lambda self: self.root / SUMMARY_MD)
    curves_png = property(lambda self: self.root / CURVES_PNG)
    logs = property(lambda self: self.root / LOGS)
    metrics = property(lambda self: self.root / LOGS / METRICS_JSONL)
    checkpoints = property(lambda self: self.root / CHECKPOINTS)
    last = property(lambda self: self.root / CHECKPOINTS / LAST)

    def checkpoint(self, name: str) -> Path:
        return self.root / CHECKPOINTS / name


class CheckpointFolder:
    """The paths of one checkpoint (or a save_policy folder; an export's algorithm/ too)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    pretrained = property(lambda self: self.root / PRETRAINED)
    algorithm = property(lambda self: self.root / ALGORITHM)
    hvd_json = property(lambda self: self.root / ALGORITHM / HVD_JSON)
    q = property(lambda self: self.root / ALGORITHM / "q.safetensors")
    q_target = property(lambda self: self.root / ALGORITHM / "q_target.safetensors")
    v = property(lambda self: self.root / ALGORITHM / "v.safetensors")
    advantages = property(lambda self: self.root / ALGORITHM / "advantages.safetensors")
    training_state = property(lambda self: self.root / TRAINING_STATE)
    rng = property(lambda self: self.root / TRAINING_STATE / "rng.safetensors")
    optimizer = property(lambda self: self.root / TRAINING_STATE / "optimizer.safetensors")
    policy_ema = property(lambda self: self.root / TRAINING_STATE / "policy_ema.safetensors")
    state_json = property(lambda self: self.root / TRAINING_STATE / STATE_JSON)
    checksums = property(lambda self: self.root / CHECKSUMS)


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged or from something else."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint whose files differ from what was written (checksums.json) or cannot be read.
    `checkpoint`: its folder; `problems`: one line per damaged file."""

    def __init__(self, checkpoint: Path, problems: list[str], fix: str = ""):
        self.checkpoint, self.problems = Path(checkpoint), list(problems)
        more = f" (and {len(problems) - 1} more damaged file(s))" if len(problems) > 1 else ""
        super().__init__(f"checkpoint {checkpoint} is damaged: {problems[0]}{more}"
                         + (f"; {fix}" if fix else ""))
        self.fix = fix

    def __reduce__(self):  # picklable across evaluation worker processes
        return (type(self), (self.checkpoint, self.problems, self.fix))


class DamagedFileError(CheckpointError):
    """One checkpoint file that cannot be read (not JSON, not safetensors): a checkpoint written
    before checksums existed, damaged afterwards."""


def write_json(path: Path, data: dict) -> None:
    """Keys in the order given: some orders mean something (weight_stats' levels are in
    hierarchy order, and a resumed run's summary lists them so); no sort_keys."""
    path.write_text(json.dumps(data, indent=2))


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: not a complete hvd-adapters checkpoint")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DamagedFileError(f"{path} is not valid JSON ({err}); the checkpoint is "
                               "damaged") from err


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    """Write `tensors` as safetensors; a failed write (full disk, quota) is an OSError, as any
    other file's, not safetensors' own error type."""
    try:
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path))
    except SafetensorError as err:
        text = str(err)
        code = errno.ENOSPC if "code: 28" in text or "StorageFull" in text else errno.EIO
        raise OSError(code, f"{os.strerror(code)}: cannot write {path} ({text})") from err


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: not a complete hvd-adapters checkpoint")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as err:
        raise DamagedFileError(f"{path} cannot be read as safetensors ({err}): the file is "
                               "damaged (cut short or overwritten)") from err


def load_adapter(adapter_cls, directory: Path):
    """`adapter_cls.from_pretrained(directory)`, a file it cannot read named as damage."""
    try:
        return adapter_cls.from_pretrained(directory)
    except (SafetensorError, UnicodeDecodeError, json.JSONDecodeError, EOFError) as err:
        raise DamagedFileError(
            f"{directory}: a file of the policy cannot be read ({type(err).__name__}: {err}); "
            "the checkpoint is damaged") from err


def lerobot_stats(normalizer) -> dict[str, dict[str, torch.Tensor]]:
    """HVD's normalisation statistics in LeRobot's `dataset_stats` form
    ({feature: {mean, std, min, max}}, float32 tensors)."""
    return {key: {name: torch.tensor(v, dtype=torch.float32) for name, v in values.items()}
            for key, values in normalizer.stats.items()}


def save_lerobot_processors(adapter, normalizer, directory: Path) -> bool:
    """LeRobot's pre/post-processor pipelines of an adapter whose folder is a LeRobot checkpoint
    (`BackboneAdapter.lerobot_processors`), with HVD's statistics and its epsilon, saved into
    `directory` beside the policy; False (nothing written) for any other adapter."""
    from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep  # heavy

    made = adapter.lerobot_processors(lerobot_stats(normalizer))
    if made is None:
        return False
    for pipeline in made:
        for step in pipeline.steps:
            if isinstance(step, (NormalizerProcessorStep, UnnormalizerProcessorStep)):
                step.eps = EPS  # hvd-adapters' normaliser: (x - mean) / (std + 1e-6)
        pipeline.save_pretrained(directory)
    return True


# ---- checksums ----------------------------------------------------------------------------
def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_checksums(directory: Path) -> None:
    """checksums.json: sha256 and size of every file under `directory` (call it last)."""
    files = {}
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        rel = path.relative_to(directory).as_posix()
        if rel != CHECKSUMS:
            files[rel] = {"sha256": file_sha256(path), "bytes": path.stat().st_size}
    write_json(directory / CHECKSUMS, {"algorithm": "sha256", "files": files})


def checksum_problems(directory: Path) -> list[str]:
    """What differs from checksums.json: one line per missing, cut-short or changed file;
    [] when all match or the checkpoint predates checksums (no checksums.json)."""
    manifest_path = Path(directory) / CHECKSUMS
    if not manifest_path.exists():
        return []
    try:
        files = json.loads(manifest_path.read_text())["files"]
        entries = [(str(rel), str(e["sha256"]), int(e["bytes"])) for rel, e in files.items()]
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as err:
        return [f"{manifest_path} is unreadable ({type(err).__name__}: {err})"]
    problems = []
    for rel, sha, size in entries:
        path = Path(directory) / rel
        if not path.is_file():
            problems.append(f"{path} is missing")
        elif path.stat().st_size != size:
            problems.append(f"{path} holds {path.stat().st_size} bytes, {size} were written "
                            "(cut short or overwritten)")
        elif file_sha256(path) != sha:
            problems.append(f"{path} differs from what was written (sha256 mismatch)")
    return problems


def verify_checksums(directory: Path, fix: str = "") -> None:
    problems = checksum_problems(directory)
    if problems:
        raise DamagedCheckpointError(directory, problems, fix)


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


def load_policy_ema(ema, state: dict, folder: CheckpointFolder) -> None:
    """Load a mid-phase-2 checkpoint's policy weight average (optim.ParameterEMA) into `ema`;
    a checkpoint written without one (policy_ema_decay was 0 then) is refused."""
    if "policy_ema_steps" not in state or not folder.policy_ema.is_file():
        raise CheckpointError(
            f"{folder.root}: policy_ema_decay is set but this mid-phase checkpoint holds no "
            f"policy weight average ({folder.policy_ema.name}); resume it with the settings it "
            "was written with (policy_ema_decay 0), or start phase 2 again")
    try:
        ema.load(load_tensors(folder.policy_ema), int(state["policy_ema_steps"]))
    except ValueError as err:
        raise CheckpointError(f"{folder.policy_ema}: {err}; start phase 2 again") from err


def atomic_dir(final: Path, write: Callable[[Path], None]) -> Path:
    """Run `write(tmp_dir)` and rename tmp_dir to `final` only when it returned."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp.", dir=final.parent))
    try:
        # mkdtemp makes the folder 0700; the finished one gets what mkdir would give it under
        # the user's umask, so a run shared with a group stays readable
        tmp.chmod(0o777 & ~_umask())
        write(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def point_last(checkpoints: Path, name: str) -> None:
    """Make `checkpoints/last` a relative symlink to `name`, atomically (a new link renamed over
    the old link, or over the text file of a run written before `last` was a link)."""
    tmp, last = checkpoints / f".{LAST}.tmp", checkpoints / LAST
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(name, target_is_directory=True)
    if last.is_dir() and not last.is_symlink():  # a copy that followed the link: a duplicate
        shutil.rmtree(last)
    os.replace(tmp, last)


def last_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint folder `checkpoints/last` names: a symlink's target, or (a run written
    before `last` was a symlink) the name in the text file; None when it names none."""
    pointer = RunFolder(run_dir).last
    try:  # (a real folder `last`: a copy that followed the link; it names no checkpoint)
        if pointer.is_symlink():
            name = Path(os.readlink(pointer)).name
        elif pointer.is_file():
            name = pointer.read_text().strip()
        else:
            return None
    except (OSError, UnicodeDecodeError):
        return None
    path = RunFolder(run_dir).checkpoint(name)
    return path if name and _NAME.match(name) and path.is_dir() else None


def _order(path: Path) -> tuple[int, int]:
    match = _NAME.match(path.name)
    return (_PHASE_ORDER[match.group(1)], int(match.group(2)))


def checkpoints_newest_first(run_dir: Path) -> list[Path]:
    """Every checkpoint folder of a run, newest first (`last` first where it names one)."""
    folder = RunFolder(run_dir).checkpoints
    found = sorted((p for p in folder.iterdir() if p.is_dir() and _NAME.match(p.name)),
                   key=_order, reverse=True) if folder.is_dir() else []
    last = last_checkpoint(run_dir)
    return ([last] + [p for p in found if p != last]) if last is not None else found


def intact_checkpoints(run_dir: Path) -> tuple[Path | None, list[tuple[Path, list[str]]]]:
    """The newest checkpoint whose files match their checksums, and the damaged ones passed
    over on the way (newest first) with their problems."""
    damaged = []
    for path in checkpoints_newest_first(run_dir):
        problems = checksum_problems(path)
        if not problems:
            return path, damaged
        damaged.append((path, problems))
    return None, damaged


def damage_fix(checkpoint: Path) -> str:
    """What a user does about a damaged checkpoint: the run's newest intact one, if any."""
    checkpoint = Path(checkpoint)
    run = checkpoint.parent.parent if checkpoint.parent.name == CHECKPOINTS else None
    if run is None or not RunFolder(run).checkpoints.is_dir():
        return "restore it from a copy, or train again"
    intact, _ = intact_checkpoints(run)
    if intact is None or intact == checkpoint:
        return f"no intact checkpoint is left in {run}; restore it from a copy or train again"
    return (f"the newest intact checkpoint of the run is {intact}: pass that folder instead "
            f"(eval --policy-checkpoint / export / explain), or continue training from it with "
            f"`hvd-wrap --out {run} --resume` (it falls back to it)")


def resolve(run_or_checkpoint: Path) -> Path:
    """A run folder's newest checkpoint (named by `last`), or the checkpoint folder given;
    verified against its checksums, with the run's newest intact checkpoint as the fix."""
    path = Path(run_or_checkpoint)
    pointer = RunFolder(path).last
    if pointer.is_symlink() or pointer.exists() or RunFolder(path).checkpoints.is_dir():
        last = last_checkpoint(path)
        if last is None:
            intact, _ = intact_checkpoints(path)
            hint = (f"the newest intact checkpoint is {intact}: pass that folder, or "
                    f"`hvd-wrap --out {path} --resume` to continue from it" if intact is not None
                    else "the run has no complete checkpoint; train it again")
            raise CheckpointError(f"{pointer} is missing or names no checkpoint folder "
                                  f"(the run was stopped before it saved, or `last` is damaged); "
                                  f"{hint}")
        path = last
    verify_checksums(path, damage_fix(path))
    return path


def remove_partial_checkpoints(run_dir: Path) -> list[Path]:
    """Delete the half-written checkpoint folders (atomic_dir's `.<name>.tmp.*`) a killed
    writer left in the run folder; for pi0 each can be gigabytes. Call it only while holding
    the run's lock (no other writer is mid-write). Returns the deleted folders."""
    checkpoints = RunFolder(run_dir).checkpoints
    partial = [p for p in checkpoints.glob(".*.tmp.*") if p.is_dir() and not p.is_symlink()]
    for path in partial:
        shutil.rmtree(path, ignore_errors=True)
    return partial


def prune(run_dir: Path, keep_last: int) -> list[Path]:
    """Delete all but the newest `keep_last` checkpoints (0: keep all); the newest intact one
    is always kept, even when newer ones are damaged, and the half-written folders a killed
    writer left (remove_partial_checkpoints: a checkpoint's writer calls prune under the run
    lock, after its own folder is in place). Returns the deleted folders."""
    if keep_last <= 0:
        return []
    remove_partial_checkpoints(run_dir)
    ordered = checkpoints_newest_first(run_dir)
    keep = ordered[:keep_last]
    if all(checksum_problems(p) for p in keep):  # none of the kept is intact: keep one that is
        intact = next((p for p in ordered[keep_last:] if not checksum_problems(p)), None)
        if intact is not None:
            keep.append(intact)
    deleted = [p for p in ordered if p not in keep]
    for path in deleted:
        shutil.rmtree(path, ignore_errors=True)
    return deleted


# ---- a policy's checkpoint: written, read, resumed -----------------------------------------
def holds_run(folder: Path) -> bool:
    """Whether `folder` holds a run's training output: a checkpoint or a log."""
    logs = RunFolder(folder).logs
    return bool(checkpoints_newest_first(folder)) or (logs.is_dir() and any(logs.iterdir()))


def save_checkpoint(policy: PolicyState, run_dir: Path, phase: str, step: int,
                    complete: bool = False, training=None) -> Path | None:
    """Write checkpoints/<phase>-<step>/ (atomically), then point `checkpoints/last` at it (a
    relative symlink) and prune to `keep_last`; only rank 0 writes (others return None).
    Returns the folder.

    `complete`: the phase has finished (for phase 1: the advantages are cached). `training`:
    the phase's optimiser and LR schedule (engine.TrainingState), written to training_state/ so
    that the run resumes mid-phase (ignored once the phase is complete); None writes none."""
    if not is_main_process():
        return None
    run = RunFolder(run_dir)
    name = f"{phase}-{step:06d}"
    where = {"phase": phase, "step": step, "complete": complete}
    path = atomic_dir(run.checkpoint(name),
                      lambda directory: _write_policy(policy, directory, where, training))
    point_last(run.checkpoints, name)
    prune(run.root, policy.config.keep_last)
    return path


def save_policy(policy: PolicyState, directory: str | Path) -> Path:
    """A checkpoint folder of `policy` without training state (HVDPolicy.save_pretrained)."""
    return atomic_dir(Path(directory), lambda folder: _write_policy(policy, folder))


def _write_policy(policy: PolicyState, directory: Path, where: dict | None = None,
                  training=None) -> None:
    """pretrained_model/ (the adapter's folder: for a LeRobot-based backbone a LeRobot
    checkpoint, with LeRobot's processors carrying this run's statistics), algorithm/,
    training_state/ (the RNG; with `where`, the checkpoint's phase, step and completeness,
    state.json and `training`'s optimiser and schedule; None: a save_policy folder), then
    checksums.json over all of them."""
    folder = CheckpointFolder(directory)
    policy.adapter.save_pretrained(folder.pretrained)
    save_lerobot_processors(policy.adapter, policy.normalizer, folder.pretrained)
    folder.algorithm.mkdir()
    write_json(folder.hvd_json, {
        "format_version": CHECKPOINT_FORMAT,
        "adapter": policy.adapter_name,
        "config": policy.config.to_dict(),
        "hierarchy": policy.hierarchy.to_dict(),
        "normalizer": policy.normalizer.to_dict(),
        "weight_stats": policy.weight_stats,
        "critic_stats": policy.critic_stats,
        "has_critics": policy.q is not None,
        "data_report": policy.data_report,
    })
    if policy.q is not None:
        save_tensors(folder.q, policy.q.state_dict())
        save_tensors(folder.q_target, policy.q_target.state_dict())
        save_tensors(folder.v, policy.v.state_dict())
        if policy.advantages is not None:
            # both level credits (objectives.level_credit): u_i = Q_i - V and the increments
            # Q_i - Q_{i-1}, whichever the run's weights read
            cached = {"advantages": policy.advantages,
                      "increments": objectives.level_credit(policy.advantages, "increment")}
            if policy.values is not None:
                cached["values"] = policy.values
            save_tensors(folder.advantages, cached)
    folder.training_state.mkdir()
    save_tensors(folder.rng, {"torch": torch.get_rng_state(),
                              "generator": policy.generator.get_state()})
    if where is not None:
        state = {"format_version": CHECKPOINT_FORMAT, **where, "optimizer": None,
                 "scheduler": None}
        if not where["complete"] and training is not None:
            meta, tensors = optimizer_to_files(training.optimizer)
            save_tensors(folder.optimizer, tensors)
            state["optimizer"], state["scheduler"] = meta, training.scheduler.state_dict()
            if training.ema is not None:
                save_tensors(folder.policy_ema, training.ema.state_tensors())
                state["policy_ema_steps"] = training.ema.steps
        write_json(folder.state_json, state)
    write_checksums(directory)  # last: it covers every file written above


def load_policy(directory: str | Path, expect_adapter: str | None = None, verify: bool = True,
                device: str | None = None) -> PolicyState:
    """The PolicyState of a run folder (its `last` checkpoint) or a checkpoint folder. Only
    JSON and safetensors are read, after checking every file against the checkpoint's
    checksums (`verify`). `expect_adapter`: refuse a checkpoint of another
    backbone. `device`: where the policy runs; None: the device it was trained on where this
    machine has it, else the CPU (a policy trained on a GPU deploys anywhere)."""
    directory = resolve(Path(directory)) if verify else Path(directory)
    try:
        return _read_policy(CheckpointFolder(directory), expect_adapter, device)
    except DamagedFileError as err:  # a checkpoint without checksums, damaged
        raise DamagedFileError(f"{err}; {damage_fix(directory)}") from err


def available_device(device: str) -> str:
    """`device` where this machine has it, else "cpu"."""
    kind = torch.device(device).type
    if kind == "cuda" and (not torch.cuda.is_available() or (
            torch.device(device).index or 0) >= torch.cuda.device_count()):
        return "cpu"
    if kind == "mps" and not torch.backends.mps.is_available():
        return "cpu"
    return device


def _read_policy(folder: CheckpointFolder, expect_adapter: str | None,
                 device: str | None = None) -> PolicyState:
    meta = read_json(folder.hvd_json)
    if meta.get("format_version") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{folder.hvd_json}: format_version {meta.get('format_version')!r}, but this "
            f"version of hvd-adapters reads format {CHECKPOINT_FORMAT}; load it with the "
            "hvd-adapters version that wrote it")
    name = meta.get("adapter")
    if expect_adapter is not None and name != expect_adapter:
        raise CheckpointError(
            f"{folder.hvd_json}: adapter is {name!r}, not {expect_adapter!r}; this checkpoint "
            f"is from another backbone (use --policy {name}, or another run folder)")
    try:
        adapter_cls = get_adapter_class(name)
    except AdapterError as err:
        raise CheckpointError(f"{folder.hvd_json}: adapter {name!r} is not installed "
                              f"({err})") from err
    adapter = load_adapter(adapter_cls, folder.pretrained)
    config = HVDConfig.from_checkpoint(meta["config"], where=str(folder.root))
    config.policy.device = device or available_device(config.policy.device)
    adapter.to(config.policy.device)
    policy = PolicyState.new(adapter, config)
    policy.hierarchy = ActionHierarchy.from_dict(meta["hierarchy"])
    policy.normalizer = Normalizer.from_dict(meta["normalizer"])
    policy.weight_stats = meta.get("weight_stats", {})
    policy.critic_stats = meta.get("critic_stats", {})
    if meta.get("data_report") is not None:
        policy.data_report = meta["data_report"]
    if meta["has_critics"]:
        critics = build_critics(policy.config, adapter.features, policy.hierarchy,
                                device=config.policy.device)
        policy.q, policy.q_target, policy.v = critics.q, critics.q_target, critics.v
        load_state(policy.q, folder.q)
        load_state(policy.q_target, folder.q_target)
        load_state(policy.v, folder.v)
        if folder.advantages.is_file():
            cached = load_tensors(folder.advantages)
            policy.advantages, policy.values = cached["advantages"], cached.get("values")
    return policy


def load_state(module: torch.nn.Module, path: Path) -> None:
    """A network's weights from `path`, refused (naming it) when they do not fit its shape."""
    try:
        module.load_state_dict(load_tensors(path))
    except RuntimeError as err:
        raise CheckpointError(
            f"{path} does not fit the network its config describes ({str(err)[:300]}); was "
            "it written by another version?") from err


def resume_run(run_dir: str | Path, expect_adapter: str | None = None
               ) -> tuple[PolicyState, dict]:
    """The PolicyState and training state of a run folder's `checkpoints/last`,
    for `training.train(..., resume=state)`: the run continues bit-identically.

    A damaged checkpoint (files that differ from its checksums.json, or cannot be read) is
    passed over for the newest intact one; `state["damaged"]` lists what was passed over,
    as (checkpoint, first problem), newest first."""
    run_dir = Path(run_dir)
    candidates = checkpoints_newest_first(run_dir)
    if not candidates:
        raise CheckpointError(
            f"{RunFolder(run_dir).last} is missing or names no checkpoint: nothing to "
            "resume (start the run without --resume, or pass the right --out)")
    damaged: list[tuple[str, str]] = []
    for checkpoint in candidates:
        try:
            policy, state = _resume_from(checkpoint, expect_adapter)
        except DamagedCheckpointError as err:
            damaged.append((str(checkpoint), err.problems[0]))
            continue
        except DamagedFileError as err:
            damaged.append((str(checkpoint), str(err)))
            continue
        state["damaged"] = damaged
        return policy, state
    raise CheckpointError(
        f"{run_dir}: every checkpoint is damaged (newest: {damaged[0][0]}: {damaged[0][1]}); "
        "nothing intact to resume: restore the run folder from a copy, or start the run "
        "again in a new --out")


def _resume_from(last: Path, expect_adapter: str | None) -> tuple[PolicyState, dict]:
    verify_checksums(last)
    # a run resumes on the device it trains on (training checks this machine has it)
    saved = saved_tree(read_json(CheckpointFolder(last).hvd_json).get("config", {})
                       )["policy"].get("device", "cpu")
    policy = load_policy(last, expect_adapter=expect_adapter, verify=False,
                         device=saved)
    folder = CheckpointFolder(last)
    state = read_json(folder.state_json)
    if state.get("format_version") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{folder.state_json}: format_version {state.get('format_version')!r}; this "
            f"version resumes format {CHECKPOINT_FORMAT}")
    state["rng"] = load_tensors(folder.rng)
    if state["optimizer"] is not None:
        state["optimizer_tensors"] = load_tensors(folder.optimizer)
    state["checkpoint"] = str(last)
    return policy, state
