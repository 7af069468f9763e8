"""Two processes that find the same stale lock (its pid dead) at the same moment: at most one
may take the run folder over (folders.run_lock). Many synchronised trials, as the probe ran."""

from __future__ import annotations

import multiprocessing as mp
import os
import subprocess
import sys

from hvd_adapters.folders import LOCK, FolderLockedError, run_lock

TRIALS = 100


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _contender(folders, start, inside, held) -> None:
    for trial, folder in enumerate(folders):
        start.wait()
        try:
            with run_lock(folder):
                with held.get_lock():
                    held[trial] += 1
                inside.wait()  # both in the block at once if both took the lock
        except FolderLockedError:
            inside.wait()


def test_two_processes_never_both_take_over_a_stale_lock(tmp_path):
    dead = _dead_pid()
    folders = []
    for i in range(TRIALS):
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        (folder / LOCK).write_text(f"{dead}\n")
        os.utime(folder / LOCK, (0, 0))  # old: not a lock being written
        folders.append(folder)
    ctx = mp.get_context("fork")
    start, inside, held = ctx.Barrier(2), ctx.Barrier(2), ctx.Array("i", TRIALS)
    procs = [ctx.Process(target=_contender, args=(folders, start, inside, held))
             for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    outcomes = list(held)
    assert all(p.exitcode == 0 for p in procs)
    assert outcomes.count(2) == 0, f"both processes held the lock in {outcomes.count(2)} trials"
    assert outcomes.count(1) == TRIALS  # and one always did
