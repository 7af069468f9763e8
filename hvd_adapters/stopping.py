"""How training stops before a phase ends: SIGINT or SIGTERM asks the loop for a checkpoint and a
stop, a non-finite loss stops it at the last good state, and the test-only kill
switch dies like SIGKILL after a given step."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class TrainingStopped(RuntimeError):
    """Training stopped before the end of a phase; a checkpoint of `step` was written."""

    def __init__(self, message: str, phase: str, step: int, checkpoint: Path | None = None):
        super().__init__(message)
        self.phase, self.step, self.checkpoint = phase, step, checkpoint


class Interrupted(TrainingStopped):
    """SIGINT (or SIGTERM): the state after the last completed step was saved; `--resume`
    continues. `signal`: the signal that stopped it."""

    signal: int = signal.SIGINT


class NonFiniteLoss(TrainingStopped):
    """A NaN/inf loss or gradient: the last good state was saved, the bad step not applied."""


_STOP = {"requested": False}


@contextmanager
def stop_on_signals() -> Iterator[dict]:
    """While active, SIGINT or SIGTERM (a scheduler's or `kill`'s stop) asks the training loop to
    save a checkpoint after the current step and stop; a second one interrupts at once
    (KeyboardInterrupt). Yields {"signal": the last one received}. Outside the main thread,
    where Python delivers no signals, it changes nothing."""
    received = {"signal": None}
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, frame):
        received["signal"] = signum
        if _STOP["requested"]:
            raise KeyboardInterrupt
        _STOP["requested"] = True

    for sig in previous:
        signal.signal(sig, handler)
    try:
        yield received
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
        _STOP["requested"] = False


def stop_requested() -> bool:
    """Whether a signal asked the loop to stop (under stop_on_signals)."""
    return _STOP["requested"]


def stop_after_step() -> tuple[str, int] | None:
    """HVD_STOP_AFTER_STEP=phase:step (tests only): die like SIGKILL after that step."""
    value = os.environ.get("HVD_STOP_AFTER_STEP")
    if not value:
        return None
    phase, step = value.split(":")
    return phase, int(step)
