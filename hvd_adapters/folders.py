"""Folders hvd-adapters makes, and who may write into them.

A dataset or run folder the project creates carries a marker file (`MARKER`), so that an
`--overwrite` removes only what the project made, never a folder a user typed by mistake. A run
folder has one writer at a time: `run_lock` holds a lock file with the writer's pid, refuses a
second writer, and takes over the lock of a process that no longer exists (killed with -9, or on
a machine that rebooted).
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hvd_adapters.errors import ConfigError

MARKER = ".hvd-adapters.json"  # {"kind": "dataset" | "run", "made_by": command}
LOCK = ".hvd-lock"  # the pid of the process writing the run folder
# files of the project itself, not of the run: a folder holding only these is empty to a run
BOOKKEEPING = (MARKER, LOCK)

_held: dict[Path, int] = {}  # lock files this process holds, with how often they were taken
FRESH_LOCK_S = 10.0  # a lock file without a pid yet, this young, is being written by its owner


class FolderLockedError(FileExistsError):
    """A run folder another live process is writing."""


def mark_folder(folder: str | Path, kind: str, made_by: str) -> None:
    """Write the marker saying the project made `folder` (a `kind` folder, by `made_by`)."""
    path = Path(folder) / MARKER
    tmp = path.with_name(f"{MARKER}.tmp")
    tmp.write_text(json.dumps({"kind": kind, "made_by": made_by}))
    os.replace(tmp, path)


def made_by_project(folder: str | Path, kind: str) -> bool:
    """Whether `folder` carries the marker of a `kind` folder the project made."""
    try:
        marker = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(marker, dict) and marker.get("kind") == kind


def refuse_overwrite(folder: str | Path, kind: str) -> None:
    """Raise FileExistsError unless `folder` may be replaced: missing, empty, or a `kind`
    folder the project made (its marker); the message names the folder."""
    folder = Path(folder)
    if not folder.exists() and not folder.is_symlink():
        return
    if folder.is_symlink() or not folder.is_dir():
        raise FileExistsError(f"{folder} is not a folder; overwriting replaces only a {kind} "
                              "folder hvd-adapters made: choose another one")
    if any(folder.iterdir()) and not made_by_project(folder, kind):
        raise FileExistsError(
            f"{folder} holds files hvd-adapters did not make (no {MARKER} marker of a {kind} "
            f"it wrote); overwriting replaces only such a folder: choose another one, or move "
            "its contents away yourself")


def holds_files(folder: str | Path) -> bool:
    """Whether `folder` exists and holds anything besides the project's bookkeeping files."""
    folder = Path(folder)
    return folder.is_dir() and any(p.name not in BOOKKEEPING for p in folder.iterdir())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _lock_owner(path: Path) -> int | None:
    try:
        return int(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _take(path: Path) -> bool:
    """Create the lock file holding this pid; False when it exists already."""
    try:
        handle = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(handle, "w") as lock:
        lock.write(f"{os.getpid()}\n")
    return True


@contextmanager
def run_lock(run_dir: str | Path) -> Iterator[Path]:
    """Hold `run_dir`'s lock file while the block runs. A second writer gets FolderLockedError
    naming the folder and the pid that writes it; the lock of a pid that is gone is taken over.
    Re-entrant within one process. A folder the lock had to create is removed again when the
    block leaves nothing in it but the project's bookkeeping files (a run refused at start)."""
    run_dir = Path(run_dir)
    made = [p for p in [run_dir, *run_dir.parents] if not p.exists()]  # deepest first
    path = (run_dir / LOCK).absolute()
    if path in _held:
        _held[path] += 1
    else:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            _acquire(run_dir, path)
        except BaseException:
            _remove_made(made)
            raise
        _held[path] = 1
    try:
        yield path
    finally:
        _held[path] -= 1
        if not _held[path]:
            del _held[path]
            if _lock_owner(path) == os.getpid():
                path.unlink(missing_ok=True)
            if made and not holds_files(run_dir):
                _remove_made(made)


def _remove_made(made: list[Path]) -> None:
    """Remove the folders run_lock created (the outermost holds the others)."""
    if made:
        shutil.rmtree(made[-1], ignore_errors=True)


def _acquire(run_dir: Path, path: Path) -> None:
    if _take(path):
        return
    # Taking over a stale lock reads its owner, deletes it and creates our own: two processes
    # that both read the same dead pid would otherwise both delete and create (the second
    # deleting the first's new lock). The folder's own flock makes that one step at a time; the
    # second then reads the first's live pid and is refused.
    folder = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        if not _take(path):
            _take_over_stale(run_dir, path)
    finally:
        os.close(folder)  # releases the flock


def _take_over_stale(run_dir: Path, path: Path) -> None:
    owner = _lock_owner(path)
    try:
        young = owner is None and time.time() - path.stat().st_mtime < FRESH_LOCK_S
    except OSError:
        young = False
    if young or (owner is not None and owner != os.getpid() and _pid_alive(owner)):
        raise FolderLockedError(
            f"run folder {run_dir} is being written by process {owner or '(starting)'} (its "
            f"lock file {path}); wait for it to finish, or stop it first; if no such run is "
            "going on, delete the lock file")
    path.unlink(missing_ok=True)  # the writer is gone: its lock is stale
    if not _take(path):
        raise FolderLockedError(f"run folder {run_dir}: another process took its lock "
                                f"({path}) at the same moment; try again when it is done")


def check_out_folder(out: Path, what: str = "--out") -> None:
    """Refuse an output folder (a run's, an export's, explain's) that cannot become one: it or
    a parent is a file, or the nearest existing parent is not writable (a read-only
    filesystem, no permission). ConfigError naming `what`, before any work is done."""
    existing = out.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        where = "is a file" if existing == out.absolute() else f"lies under the file {existing}"
        raise ConfigError(f"{what} {out} {where}, not a folder; choose another {what}")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} {out}: {existing} is not writable (a read-only filesystem "
                          f"or no permission); choose an {what} where you can write")
