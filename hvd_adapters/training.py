"""One training run into one run folder, the same whatever started it: `hvd-wrap train` (cli.py
parses the command line and calls `train`) and `HVDPolicy.fit` from Python.

`train(cfg)` reads top to bottom: the checks that need no data (the settings under
several processes, the device, the run folder), the data (cfg.dataset), the policy against it,
the run folder (checkpoint.py's layout: config.json, the folder marker) and its lock
(folders.py), both phases (engine.Trainer), the summary (report.py). A run from Python and one
from the command line with the same settings write the same files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch

from hvd_adapters import checkpoint as ckpt
from hvd_adapters.config import ConfigError, HVDConfig
from hvd_adapters.data.offline import DatasetError, OfflineData
from hvd_adapters.data.select import frames_fingerprint, training_data
from hvd_adapters.distributed import dist_info, is_main_process
from hvd_adapters.engine import Trainer
from hvd_adapters.extraction import trains_critics
from hvd_adapters.folders import (
    BOOKKEEPING,
    MARKER,
    FolderLockedError,
    check_out_folder,
    holds_files,
    run_lock,
)
from hvd_adapters.policy_state import PolicyState
from hvd_adapters.report import write_summary
from hvd_adapters.stopping import Interrupted, stop_on_signals

PHASES = ("critics", "policy")
RESUME_MAY_CHANGE = ("progress", "keep_last")  # settings a resumed run may set anew


class RunFolderWriteError(OSError):
    """A checkpoint or log that could not be written during training (a full disk, a quota);
    the run folder keeps its newest complete checkpoint."""


@dataclass
class TrainedRun:
    state: PolicyState  # what it trained (with resume=True: the run folder's, continued)
    run_dir: Path | None
    summary: dict | None  # summary.json's content; None where nothing was written
    data_report: dict  # what reading the dataset skipped, its fingerprint


def train(cfg: HVDConfig, state: PolicyState | None = None, data: OfflineData | None = None, *,
          resume: dict | bool | None = None, phases: tuple[str, ...] = PHASES,
          started_by: str = "HVDPolicy.fit") -> TrainedRun:
    """Train cfg.policy (or `state`, an adapter and what it learnt so far) with `cfg` on
    `data`, or where none is given on cfg.dataset (a LeRobot dataset folder, read with the run's
    tasks, expert episodes and short-episode rule: `data.select.training_data`), into
    cfg.output_dir (None: nothing is written). `phases=("critics",)` stops after phase 1,
    `("policy",)` runs phase 2 alone. `resume`: a checkpoint's training state
    (`checkpoint.resume_run`), continuing the run it was read from; True: continue
    cfg.output_dir from its newest intact checkpoint (`--resume`), or start it again from step
    0 where it has none. A run folder holding another run, or other files, is refused unless
    the run is resumed or is one this state started."""
    started = time.perf_counter()
    run = Path(cfg.output_dir) if cfg.output_dir is not None else None
    check_phase_steps(cfg, phases)
    check_world_batches(cfg)
    check_device_available(cfg.policy.device)
    if run is not None:
        check_out_folder(run)
    # ---- the data, the policy against it
    data, data_report = _read_data(data, cfg)
    state = state or PolicyState.new(cfg.policy.type, cfg)
    state.config = cfg = dataclasses.replace(  # the run folder's config.json names both
        cfg, policy=dataclasses.replace(cfg.policy, type=cfg.policy.type or state.adapter_name),
        dataset=dataclasses.replace(cfg.dataset, root=str(Path(data.root).resolve())
                                    if data.root else None))
    restart = False
    if resume is True:
        state, resume, restart = _continue_run(state, run, data, data_report)
    elif resume is not None:
        _check_same_data(state, data, data_report, run)
    state.data_report = data_report
    state.prepare(data)  # every check (dims, hierarchy) before anything is written
    # ---- the run folder, phase 1, phase 2, the summary
    with _writing(state, run, resume, restart) as fresh:
        if run is not None and resume is not None and is_main_process():
            ckpt.remove_partial_checkpoints(run)  # the lock is ours: no writer is mid-write
        if fresh:
            start_run_folder(run, cfg.to_dict(), started_by)
        _fit(state, data, run, resume, phases)
        summary = None
        if run is not None and is_main_process():
            # a stop asked for while the summary is written waits for it (seconds): the run
            # has finished, and the lock is released on the way out as after any run
            with stop_on_signals() as received:
                root = Path(cfg.dataset.root) if cfg.dataset.root else None
                summary = write_summary(run, state, data, state.adapter_name, root,
                                        time.perf_counter() - started)
            if received["signal"] is not None:
                print(f"hvd-wrap: {signal.Signals(received['signal']).name} came while the "
                      f"summary of the finished run {run} was written; it is complete",
                      file=sys.stderr)
    return TrainedRun(state, run, summary, data_report)


def _fit(policy: PolicyState, data: OfflineData, run: Path | None, resume: dict | None,
         phases: tuple[str, ...]) -> None:
    """engine.Trainer's two phases, SIGINT and SIGTERM asking it to stop at a checkpoint."""
    try:
        with stop_on_signals() as received:
            Trainer(policy, data, run).fit(resume, phases)
    except Interrupted as err:
        err.signal = received["signal"] or err.signal
        raise
    except (FileExistsError, FileNotFoundError):
        raise  # bad input, not a failed write
    except OSError as err:  # a checkpoint or log that cannot be written: full disk, quota
        raise RunFolderWriteError(
            err.errno, f"cannot write the run folder {run} ({err.strerror or err}); it keeps "
            f"its newest complete checkpoint: free space, then continue with `hvd-wrap --out "
            f"{run} --resume`") from err


# ---- checks before anything is written ----------------------------------------------------
def check_phase_steps(config: HVDConfig, phases: tuple[str, ...]) -> None:
    """A phase that runs needs steps: with 0 its model would be saved as initialised, as if
    trained (settings hold 0 for the phase a run leaves out: `hvd-wrap critics`)."""
    if "critics" in phases and trains_critics(config.method) and config.critic_steps < 1:
        raise ConfigError(f"critic_steps must be >= 1 for method {config.method!r} (its "
                          f"weights come from the critics), got {config.critic_steps}")
    if "policy" in phases and config.policy_steps < 1:
        raise ConfigError(f"policy_steps must be >= 1, got {config.policy_steps} (the policy "
                          "would be saved untrained); to train the critics alone: "
                          "`hvd-wrap critics ...` (from Python: policy.fit_critics(data))")


def check_world_batches(config: HVDConfig) -> None:
    """Under several processes the batch sizes are global: each must split evenly."""
    _, world = dist_info()
    for name in ("critic_batch_size", "policy_batch_size"):
        if world > 1 and getattr(config, name) % world:
            raise ConfigError(f"{name}={getattr(config, name)} is the global batch; under "
                              f"{world} processes it must be a multiple of {world}")


def check_device_available(device: str) -> None:
    """Refuse a device this machine lacks before anything is loaded or written."""
    kind = torch.device(device).type
    if kind == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r}: this machine has no CUDA GPU (torch "
                          f"{torch.__version__}, CUDA build {torch.version.cuda}); use "
                          "--set policy.device=cpu (wrap_policy: policy={'device': 'cpu'}), or "
                          "run where a GPU is")
    if kind == "cuda" and torch.device(device).index is not None \
            and torch.device(device).index >= torch.cuda.device_count():
        raise ConfigError(f"device {device!r}: this machine has {torch.cuda.device_count()} "
                          "CUDA device(s)")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device {device!r}: MPS is not available here; use --set "
                          "policy.device=cpu")
    if kind not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"device {device!r}: hvd-wrap trains on cpu, cuda or mps")


def _read_data(data: OfflineData | None, cfg: HVDConfig) -> tuple[OfflineData, dict]:
    """The frames the run trains on and the data report (skipped episodes, fingerprint)."""
    if isinstance(data, OfflineData):
        return data, {"fingerprint": frames_fingerprint(data)}
    if cfg.dataset.root is None:
        raise DatasetError("no dataset to train on: pass a LeRobot v3 dataset root folder")
    root = Path(cfg.dataset.root).resolve()
    if not root.is_dir():
        raise DatasetError(f"dataset {cfg.dataset.root!r} resolves to {root}, which is not a "
                           "folder; pass a LeRobot v3 dataset root folder")
    frames, report = training_data(root, cfg.tasks, cfg.critic_chunk_size,
                                   cfg.dataset.short_episodes, cfg.dataset.expert_episodes)
    report["fingerprint"] = frames_fingerprint(frames)
    return frames, report


def _check_same_data(policy: PolicyState, data: OfflineData, data_report: dict,
                     run: Path | None) -> None:
    """A resumed run trains on the frames it started on (the fingerprint its checkpoint keeps;
    a checkpoint that predates fingerprints is not checked)."""
    trained_on = (policy.data_report or {}).get("fingerprint")
    if trained_on is not None and trained_on != data_report["fingerprint"]:
        raise DatasetError(f"--resume: {data.root or 'the dataset'} is not the dataset {run} "
                           f"trained on: its {data.num_frames} frames hold other values (states, "
                           "actions, rewards, ends or sources) than when the run started; resume "
                           "on the run's own dataset, or start a new run")


def _continue_run(policy: PolicyState, run: Path, data: OfflineData, data_report: dict
                  ) -> tuple[PolicyState, dict | None, bool]:
    """`--resume`: the policy and training state of `run`'s newest intact checkpoint, which
    must hold the settings `policy.config` gives (but RESUME_MAY_CHANGE) and have trained on
    `data`; (policy, None, True) for a run killed before its first checkpoint (it restarts)."""
    if run is None:
        raise ConfigError("--resume needs the run folder to continue (--out RUN)")
    if not ckpt.checkpoints_newest_first(run):
        return policy, None, True
    config = policy.config
    resumed, state = ckpt.resume_run(run, expect_adapter=policy.adapter_name)
    if _compared(resumed.config) != _compared(config):
        raise ConfigError(f"--resume: {state['checkpoint']} was written with other settings "
                          f"than {ckpt.RunFolder(run).config_json}; the run folder is "
                          "inconsistent")
    _check_same_data(resumed, data, data_report, run)
    resumed.config = config  # the same settings (_compared), as the run folder's config.json
    #                          names them, with what a resumed run may set anew
    if state["damaged"] and is_main_process():
        passed = "; ".join(f"{Path(p).name}: {why}" for p, why in state["damaged"])
        print(f"hvd-wrap: passed over {len(state['damaged'])} damaged checkpoint(s) "
              f"({passed}); resuming from {state['checkpoint']}, the newest intact one",
              file=sys.stderr)
    return resumed, state, False


def _compared(config: HVDConfig) -> dict:
    """The settings a resumed run must share with its checkpoint: all but RESUME_MAY_CHANGE,
    the run folder (named relative or absolute, it is the same) and the dataset block (the
    data's identity is its fingerprint, _check_same_data; the adapter's, resume_run's check),
    with the adapter's options and the loggers as they take effect (a checkpoint of the flat
    layout holds them so)."""
    out = config.to_dict()
    for key in (*RESUME_MAY_CHANGE, "output_dir", "dataset", "policy", "policy_options",
                "loggers", "wandb"):
        out.pop(key)
    return {**out, "adapter_options": config.adapter_options(), "device": config.policy.device,
            "loggers": config.logger_names()}


# ---- the run folder -----------------------------------------------------------------------
def _refuse_other_run(policy: PolicyState, run: Path, resume: dict | None, restart: bool) -> None:
    """Refuse a run folder that holds a run this policy neither started nor resumes, or other
    files: its checkpoints and logs would mix with the new run's, and `last` would name a model
    of other settings."""
    if resume is not None or restart or run.absolute() in policy.run_dirs or not holds_files(run):
        return
    if ckpt.holds_run(run):
        what = (f"a run already ({ckpt.CHECKPOINTS}/ or {ckpt.LOGS}/); choose another run "
                f"folder, or continue that run: `hvd-wrap --out {run} --resume`, or from "
                "Python: policy, state = HVDPolicy.resume(run_dir); policy.fit(data, run_dir, "
                "resume=state)")
    else:
        names = sorted(p.name for p in run.iterdir() if p.name not in BOOKKEEPING)
        what = f"{names[:5]}; choose another --out (or add --resume to continue the run in it)"
    raise FileExistsError(f"run folder {run} is not empty: it holds {what}")


@contextmanager
def _writing(policy: PolicyState, run: Path | None, resume: dict | None, restart: bool
             ) -> Iterator[bool]:
    """Hold `run`'s lock (one writer) from the moment the run folder is written until its
    summary is; yields whether the run folder is to be started (a new run: its settings are
    written). Only rank 0 writes the run folder."""
    if run is None:
        yield False
        return
    _refuse_other_run(policy, run, resume, restart)
    _, world = dist_info()
    if world > 1:
        torch.distributed.barrier()  # every rank passed every check before rank 0 writes
    if not is_main_process():
        yield False
        return
    with contextlib.ExitStack() as holding:
        try:
            holding.enter_context(run_lock(run))
        except FolderLockedError:
            raise
        except OSError as err:
            raise ConfigError(f"--out {run}: cannot write the run folder "
                              f"({err.strerror or err}); choose an --out on a writable "
                              "filesystem") from err
        _refuse_other_run(policy, run, resume, restart)  # another start wrote it meanwhile
        fresh = resume is None and not restart and run.absolute() not in policy.run_dirs
        if restart:
            print(f"hvd-wrap: {run} has no complete checkpoint yet; restarting the run from "
                  "step 0")
            shutil.rmtree(ckpt.RunFolder(run).logs, ignore_errors=True)
        policy.run_dirs.add(run.absolute())
        yield fresh


def start_run_folder(out: Path, settings: dict, started_by: str) -> None:
    """Create the run folder with its config.json (every setting, HVDConfig.to_dict: what
    --resume, explain, eval and export read) and the marker (`started_by` made it), or nothing:
    a failure (read-only, full disk) removes what was made and is reported as bad --out."""
    run = ckpt.RunFolder(out)
    made = [p for p in [out, *out.parents] if not p.exists()]
    files = {run.config_json: settings, out / MARKER: {"kind": "run", "made_by": started_by}}
    try:
        out.mkdir(parents=True, exist_ok=True)
        for path, content in files.items():
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text(json.dumps(content, indent=2))
            os.replace(tmp, path)
    except OSError as err:
        for path in made:  # deepest first: only folders this call created
            shutil.rmtree(path, ignore_errors=True)
        if out.is_dir():
            for path in files:
                path.with_name(f".{path.name}.tmp").unlink(missing_ok=True)
                if not made:
                    path.unlink(missing_ok=True)
        raise ConfigError(f"--out {out}: cannot write the run folder ({err.strerror or err}); "
                          "choose an --out on a writable filesystem") from err
