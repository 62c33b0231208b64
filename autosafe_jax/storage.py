"""Writing run files on a disk that may fill up: a free-space check before each checkpoint,
one plain error when a write fails anyway, and the checkpoint writer's native noise held back.

A full disk (or a quota, or a file-size limit) must end a run with one line that names the path,
the bytes it needed and what to do, leaving every finished chunk intact and no temporary
checkpoint behind. Orbax writes through TensorStore's threads and asyncio: when a write fails
there, dozens of secondary tracebacks (``Event loop is closed``) reach file descriptor 2 before
the real error surfaces. ``held_stderr`` keeps what the writer prints during one checkpoint
write; it is passed on unchanged when the write succeeds and saved to a log file beside the run
when it fails (``AUTOSAFE_VERBOSE=1`` passes it on in both cases).
"""

from __future__ import annotations

import contextlib
import errno
import gc
import logging
import os
import re
import shutil
import sys
import tempfile
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO, TextIO

# Room kept beside a checkpoint's own bytes: its metadata, the digest, metrics.jsonl.
SPACE_MARGIN_BYTES = 1 << 20
FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_NATIVE_FULL = re.compile(
    r"Failed to write (\d+) bytes to file.*?(No space left on device|Disk quota exceeded|"
    r"File too large)"
)
_NATIVE_PATH = re.compile(r'Failed writing: "([^"]+)"')


class DiskFullError(OSError):
    """A run file could not be written for lack of space; the message says which path, how
    many bytes and what to do. Everything written before it is intact."""

    def __init__(self, message: str) -> None:
        super().__init__(errno.ENOSPC, message)

    def __str__(self) -> str:
        return str(self.strerror)


def atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Write via ``write(file_object)`` to a temp file beside ``path``, then ``os.replace`` it."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes files private; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace`` (never partial);
    a full disk raises ``DiskFullError`` naming the file (the old file is left as it was)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = text.encode()
    try:
        atomic_write(path, lambda f: f.write(data))
    except OSError as error:
        if error.errno not in FULL_ERRNOS:
            raise
        raise DiskFullError(
            f"could not write {path} ({len(data)} bytes): {error.strerror}; the previous "
            "version is kept; free some space and resume with the same command",
        ) from None


def directory_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (0 when it does not exist)."""
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def require_space(directory: Path, needed: int, what: str) -> None:
    """Raise ``DiskFullError`` unless the filesystem of ``directory`` has ``needed`` bytes
    (plus ``SPACE_MARGIN_BYTES``) free for ``what`` (e.g. "checkpoint 3 of [glucose/sac]")."""
    free = shutil.disk_usage(directory).free
    if free < needed + SPACE_MARGIN_BYTES:
        raise DiskFullError(
            f"not enough space to write {what}: it needs about {_mib(needed)} in {directory}, "
            f"plus {_mib(SPACE_MARGIN_BYTES)} kept free for its metadata and metrics, and that "
            f"filesystem has {_mib(free)} free; free some space (finished chunks are "
            "kept) and resume with the same command",
        )


def _mib(count: int) -> str:
    return f"{count / 2**20:.1f} MiB"


def full_disk_cause(error: BaseException, native_text: str = "") -> str | None:
    """What filled up, if ``error`` (with its causes and context) or the writer's native output
    ``native_text`` says a write failed for lack of space; else None."""
    seen = error
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in FULL_ERRNOS:
            return f"{seen.strerror} writing {seen.filename or 'a file'}"
        found = _native_full(str(seen))
        if found:
            return found
        seen = seen.__cause__ or seen.__context__
    return _native_full(native_text)


def _native_full(text: str) -> str | None:
    match = _NATIVE_FULL.search(text)
    if not match:
        return None
    path = _NATIVE_PATH.search(text[: match.end()])
    where = f" to {path.group(1)}" if path else ""
    return f"{match.group(2)} (failed writing {match.group(1)} bytes{where})"


@contextlib.contextmanager
def held_stderr(log_path: Path) -> Iterator[dict]:
    """Hold what is written to file descriptor 2 inside the block (native threads included),
    and what Python reports there (``_python_output_into``), in memory: the disk may be full.
    On a normal exit it is passed on to stderr; on an exception it is written to ``log_path``
    instead (and passed on too when ``AUTOSAFE_VERBOSE=1``). Yields a dict whose "text" holds
    the captured output once the block has ended, and "log" the file it was kept in (or None)."""
    captured: dict = {"text": "", "log": None}
    sys.stderr.flush()
    saved = os.dup(2)
    read_end, write_end = os.pipe()
    chunks: list[bytes] = []
    reader = threading.Thread(target=_collect, args=(read_end, chunks), daemon=True)
    reader.start()
    stream = open(write_end, "w")
    os.dup2(write_end, 2)
    failed = False
    try:
        with _python_output_into(stream):
            try:
                yield captured
            except BaseException:
                failed = True
                _wait_for_quiet(chunks, stream)
                raise
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        stream.close()  # the pipe's last writer: the reader sees its end
        reader.join(timeout=5)
        captured["text"] = b"".join(chunks).decode(errors="replace")
        captured["log"] = _pass_on(captured["text"], log_path if failed else None)


def _collect(read_end: int, chunks: list[bytes]) -> None:
    """Append everything read from ``read_end`` to ``chunks`` until every writer is closed."""
    while data := os.read(read_end, 1 << 16):
        chunks.append(data)
    os.close(read_end)


@contextlib.contextmanager
def _python_output_into(stream: TextIO) -> Iterator[None]:
    """Within the block, what Python itself reports besides plain stderr writes (the root
    logger's records, which orbax's and asyncio's loggers reach; unraisable exceptions;
    warnings) goes to ``stream`` instead of wherever it went (pytest, for one, collects it)."""
    root = logging.getLogger()
    handlers, hook = root.handlers[:], sys.unraisablehook
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter("%(levelname)s:%(name)s:%(message)s"))
    root.handlers = [handler]

    def unraisable(info) -> None:
        stream.write(f"{info.err_msg or 'Exception ignored in'}: {info.object!r}\n")
        traceback.print_exception(info.exc_type, info.exc_value, info.exc_traceback, file=stream)

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        stream.write(warnings.formatwarning(message, category, filename, lineno, line))

    sys.unraisablehook = unraisable
    try:
        with warnings.catch_warnings():
            warnings.showwarning = show
            yield
    finally:
        root.handlers, sys.unraisablehook = handlers, hook
        stream.flush()


def _wait_for_quiet(
    chunks: list[bytes], stream: TextIO, quiet_s: float = 0.5, most_s: float = 5.0
) -> None:
    """After a failed write, the writer's other in-flight fragments still finish on native
    threads and print about the closed event loop; wait until ``chunks`` stops growing for
    ``quiet_s`` (at most ``most_s``) so that those lines are kept too. Collecting garbage
    meanwhile makes asyncio report its abandoned tasks now rather than at exit."""
    size, last_change, start = -1, time.monotonic(), time.monotonic()
    while time.monotonic() - start < most_s:
        gc.collect()
        stream.flush()
        now = len(chunks)
        if now != size:
            size, last_change = now, time.monotonic()
        elif time.monotonic() - last_change >= quiet_s:
            return
        time.sleep(0.05)


def _pass_on(text: str, log_path: Path | None) -> Path | None:
    """Show ``text`` on stderr, or keep it in ``log_path`` (in the system's temporary directory
    when that disk is the one that is full; on stderr after all when neither can take it, a
    file-size limit for one); returns where it was kept, None if nowhere."""
    kept = _keep(text, log_path) if text and log_path is not None else None
    if text and (kept is None or os.environ.get("AUTOSAFE_VERBOSE") == "1"):
        sys.stderr.write(text)
        sys.stderr.flush()
    return kept


def _keep(text: str, log_path: Path) -> Path | None:
    """Write ``text`` whole to ``log_path``, else to a new file in the temporary directory;
    returns the file that holds it, None if neither write went through."""
    try:
        log_path.write_text(text)
        return log_path
    except OSError:
        pass
    try:
        fd, name = tempfile.mkstemp(prefix=f"{log_path.stem}-", suffix=".log")
        with os.fdopen(fd, "w") as spare:
            spare.write(text)
        return Path(name)
    except OSError:
        return None


__all__ = [
    "FULL_ERRNOS",
    "DiskFullError",
    "SPACE_MARGIN_BYTES",
    "full_disk_cause",
    "directory_bytes",
    "held_stderr",
    "require_space",
]
