"""One writer per run directory: an advisory lock that a training process holds for its run's
life (``fcntl.flock`` on ``<run_dir>/.writer.lock``).

The operating system drops the lock when its holder exits, however it exits (``kill -9``
included), so a lock file left behind by a dead process never blocks a later run; no stale-lock
guessing. The file's text names the holder (pid, host, start time) for the error message. The
lock is per host: on storage shared by several machines (NFS) ``flock`` may not exclude a writer
on another host.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

LOCK_NAME = ".writer.lock"


class RunLockedError(RuntimeError):
    """Another live process is training the same run directory."""


@contextlib.contextmanager
def writer_lock(run_dir: str | Path) -> Iterator[None]:
    """Hold ``run_dir``'s writer lock for the ``with`` block; raise ``RunLockedError`` naming
    the holder when another process holds it."""
    path = Path(run_dir) / LOCK_NAME
    handle = open(path, "a+")  # noqa: SIM115 (held for the block, closed in finally)
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise RunLockedError(
                f"{Path(run_dir)} is being trained by {holder}; wait for it to finish or stop "
                "it (two writers would delete each other's checkpoints)"
            ) from None
        handle.seek(0)
        handle.truncate()
        started = time.strftime("%Y-%m-%d %H:%M:%S")
        handle.write(f"pid {os.getpid()} on {socket.gethostname()} since {started}\n")
        handle.flush()
        yield
    finally:
        handle.close()  # closing the descriptor releases the lock


__all__ = ["LOCK_NAME", "RunLockedError", "writer_lock"]
