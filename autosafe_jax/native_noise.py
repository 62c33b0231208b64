"""Known-harmless native log lines dropped from this process's stderr; everything else passes.

Loading an executable from jax's persistent compilation cache makes XLA:CPU log, for each
executable, that the "target machine feature +prefer-no-gather (+prefer-no-scatter) is not
supported on the host machine ... could lead to SIGILL", plus a PjRt note that executable
versions are not tracked. The two features are LLVM tuning preferences, not instructions
(openxla/xla#44565, jax-ml/jax#38445): the cache was written on this very kind of CPU
(``runner.enable_compile_cache`` keys it by ``host_fingerprint``), so nothing can fault. Those
lines come from C++ straight to file descriptor 2, so Python's ``warnings`` filters cannot reach
them: ``drop_native_noise`` routes fd 2 through a pipe whose reader thread drops exactly those
lines and forwards every other byte at once, in order. A mismatch in a real instruction-set
feature (say +avx512f, from a cache copied off another CPU) still shows. ``AUTOSAFE_VERBOSE=1``
(the CLIs' ``--verbose``) leaves stderr untouched.
"""

from __future__ import annotations

import atexit
import faulthandler
import os
import re
import select
import sys
import threading

HARMLESS_NATIVE_LINE = re.compile(
    rb"cpu_aot_loader\.cc:\d+\] Loading XLA:CPU AOT result\. Target machine feature "
    rb"\+prefer-no-(gather|scatter) is not +supported on the host machine"
    rb"|pjrt_executable\.cc:\d+\] Assume version compatibility\. PjRt-IFRT does not track XLA "
    rb"executable versions\."
)
_STATE: dict = {"thread": None}


def drop_native_noise() -> bool:
    """Route file descriptor 2 through the filter (once per process; not when
    ``AUTOSAFE_VERBOSE=1``). Returns whether the filter is installed. Fatal-error tracebacks
    (``faulthandler``) go straight to the original stderr, so a crash is never swallowed; the
    filter drains and restores stderr at exit."""
    if _STATE["thread"] is not None:
        return True
    if os.environ.get("AUTOSAFE_VERBOSE") == "1":
        return False
    sys.stderr.flush()
    original = os.dup(2)
    read_end, write_end = os.pipe()
    os.dup2(write_end, 2)
    os.close(write_end)
    faulthandler.enable(file=os.fdopen(os.dup(original), "w"), all_threads=True)
    thread = threading.Thread(
        target=_forward, args=(read_end, original), name="native-noise-filter", daemon=True
    )
    thread.start()
    _STATE.update(thread=thread, original=original)
    atexit.register(_restore)
    return True


def keep_line(line: bytes) -> bool:
    """Whether one stderr line (bytes, newline included or not) is passed on."""
    return HARMLESS_NATIVE_LINE.search(line) is None


def _forward(read_end: int, original: int) -> None:
    """Copy ``read_end`` to ``original`` line by line without the harmless lines; a line
    still unfinished after 0.1 s without more output (a prompt) is passed on as it is."""
    pending = b""
    while True:
        ready, _, _ = select.select([read_end], [], [], 0.1)
        if not ready:
            if pending:
                _write_all(original, pending)
                pending = b""
            continue
        data = os.read(read_end, 1 << 16)
        if not data:
            break
        *lines, pending = (pending + data).split(b"\n")
        kept = b"".join(line + b"\n" for line in lines if keep_line(line))
        if kept:
            _write_all(original, kept)
    if pending and keep_line(pending):
        _write_all(original, pending)
    os.close(read_end)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _restore() -> None:
    """At exit: point fd 2 back at the original stderr (closing the pipe's last writer) and
    let the reader pass on what is left."""
    sys.stderr.flush()
    os.dup2(_STATE["original"], 2)
    _STATE["thread"].join(timeout=5)


__all__ = ["HARMLESS_NATIVE_LINE", "drop_native_noise", "keep_line"]
