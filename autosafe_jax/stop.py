"""Clean stops on SIGINT and SIGTERM for command-line training.

Inside ``with stop_on_signals():`` (the sweep's CLI; a notebook keeps Python's own Ctrl-C)
either signal raises ``RunInterrupted`` in the main thread as soon as the current jitted
segment (at most ``segment_target_steps`` steps) returns. A signal that arrives while a chunk's
checkpoint and metrics are being written is held until they are complete (``uninterrupted``), so
a finished chunk is always kept. The training loop adds where the run stopped to the exception;
the CLI prints it with the command that resumes, and exits with ``128 + signal``.

Python drops an exception raised inside a garbage-collection callback (JAX runs one), so the
signal is also recorded and ``raise_if_stopped`` raises it at the next safe point (after each
segment). ``hold_stop_signals`` covers a process's first seconds, while JAX imports: a signal
then is only recorded, and ``stop_on_signals`` raises it as it begins, so an early Ctrl-C ends
the sweep with its one-line message instead of a traceback or not at all.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator

_STATE: dict = {"critical": 0, "deferred": None, "pending": None, "before_hold": None}


class RunInterrupted(Exception):
    """Training was stopped by a signal; ``signum`` is the signal, ``where`` (the text) says
    where it stopped ("" when the place is unknown)."""

    def __init__(self, signum: int, where: str = "") -> None:
        self.signum, self.where = signum, where
        name = signal.Signals(signum).name
        super().__init__(where or f"stopped by {name}")

    @property
    def exit_code(self) -> int:
        """The shell's convention for a process ended by this signal."""
        return 128 + self.signum


def _handler(signum: int, _frame) -> None:
    if _STATE["critical"]:
        _STATE["deferred"] = signum
        return
    _STATE["pending"] = signum
    raise RunInterrupted(signum)


def _record(signum: int, _frame) -> None:
    _STATE["pending"] = signum


def hold_stop_signals() -> None:
    """Until ``stop_on_signals`` begins, SIGINT and SIGTERM are recorded, not raised (call it
    first thing in a command-line entry point, before the slow imports)."""
    _STATE["before_hold"] = {s: signal.signal(s, _record) for s in (signal.SIGINT, signal.SIGTERM)}


def take_held_signal() -> int | None:
    """The stop signal recorded and not yet raised to a ``stop_on_signals`` block (one that
    arrived during ``hold_stop_signals``, or whose exception Python dropped), now forgotten;
    None when there is none."""
    signum, _STATE["pending"] = _STATE["pending"], None
    return signum


def raise_if_stopped() -> None:
    """Raise ``RunInterrupted`` for the signal of ``take_held_signal``; a no-op without one."""
    signum = take_held_signal()
    if signum is not None:
        raise RunInterrupted(signum)


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM raise ``RunInterrupted`` (enter it in the main
    thread; a signal held by ``hold_stop_signals`` raises as it begins); the previous
    handlers come back when it ends."""
    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        raise_if_stopped()
        yield
    finally:
        take_held_signal()
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def release_stop_signals() -> None:
    """The handlers from before ``hold_stop_signals`` again (Python's own in a fresh process:
    SIGINT raises ``KeyboardInterrupt``, SIGTERM ends it), and a signal still held is
    delivered now; a no-op where nothing was held (``main`` called from Python)."""
    previous, _STATE["before_hold"] = _STATE["before_hold"], None
    if previous is None:
        return
    for signum, handler in previous.items():
        signal.signal(signum, handler)
    held = take_held_signal()
    if held is not None:
        signal.raise_signal(held)


@contextlib.contextmanager
def uninterrupted() -> Iterator[None]:
    """Hold a stop signal until the block (a checkpoint write) ends, then raise it."""
    _STATE["critical"] += 1
    try:
        yield
    finally:
        _STATE["critical"] -= 1
        deferred = _STATE["deferred"]
        if not _STATE["critical"] and deferred is not None:
            _STATE["deferred"] = None
            raise RunInterrupted(deferred)


def stopped_text(label: str, signum: int, chunk: int, chunk_steps: int, saved: int | None) -> str:
    """Where a run stopped: the chunk abandoned (``chunk``) and the newest checkpoint kept
    (``saved``, a chunk index, or None)."""
    name = signal.Signals(signum).name
    if saved is not None and saved >= chunk:
        return f"{label} stopped by {name} after checkpointing chunk {saved}; nothing is lost"
    kept = f"its checkpoint of chunk {saved}" if saved is not None else "no checkpoint yet"
    return (
        f"{label} stopped by {name} inside chunk {chunk} (steps {chunk * chunk_steps}-"
        f"{(chunk + 1) * chunk_steps}), which will be trained again; the run keeps {kept}"
    )


__all__ = [
    "RunInterrupted",
    "hold_stop_signals",
    "raise_if_stopped",
    "release_stop_signals",
    "stop_on_signals",
    "stopped_text",
    "take_held_signal",
    "uninterrupted",
]
