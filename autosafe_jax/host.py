"""The machine a run or a measurement comes from: the CPU's model and a fingerprint of its kind
(compiled executables and bit-for-bit numbers hold only on the same kind). Imports no jax, so a
benchmark's parent process can ask without starting a runtime."""

from __future__ import annotations

import hashlib
import platform
from pathlib import Path


def cpu_model() -> str:
    """This CPU's model name (``/proc/cpuinfo``'s first ``model name`` on Linux, ``platform``'s
    processor or machine elsewhere), e.g. ``'AMD EPYC'``."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def host_fingerprint() -> str:
    """A short hash of this CPU's model and instruction-set flags (``/proc/cpuinfo`` on Linux,
    ``platform`` elsewhere): compiled CPU executables are only valid on matching hosts."""
    text = f"{platform.machine()} {platform.processor()}"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        lines = cpuinfo.read_text().splitlines()
        keep = [ln for ln in lines if ln.startswith(("model name", "flags"))][:2]
        text += " ".join(keep)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


# The instruction-set extensions that decide how fast XLA's CPU matmuls can be (FMA width,
# AVX-512, bfloat16 dot products, AMX tiles): what a benchmark's figures depend on.
MATRIX_FLAGS = (
    "avx2",
    "fma",
    "avx512f",
    "avx512_bf16",
    "avx512_vnni",
    "avx_vnni",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
)


def matrix_flags(cpuinfo: str) -> list[str]:
    """The ``MATRIX_FLAGS`` that ``cpuinfo`` (the text of ``/proc/cpuinfo``) lists on its first
    ``flags`` line, in ``MATRIX_FLAGS``' order; empty without such a line."""
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            present = set(line.split(":", 1)[1].split())
            return [flag for flag in MATRIX_FLAGS if flag in present]
    return []


def cpu_matrix_flags() -> list[str]:
    """This CPU's ``matrix_flags`` (empty where ``/proc/cpuinfo`` does not exist)."""
    cpuinfo = Path("/proc/cpuinfo")
    return matrix_flags(cpuinfo.read_text()) if cpuinfo.exists() else []


# The flags of a CPU that multiplies bfloat16 operands natively. Without one, bfloat16
# products are slower than float32 ones (docs/performance.md, "bfloat16 products").
BFLOAT16_FLAGS = ("avx512_bf16", "amx_bf16")


def fast_bfloat16(flags: list[str] | None = None) -> bool:
    """Whether a CPU with the matrix ``flags`` (default: this CPU's ``cpu_matrix_flags``) has
    one of ``BFLOAT16_FLAGS``, i.e. whether ``matmul_dtype`` bfloat16 can speed training up."""
    flags = cpu_matrix_flags() if flags is None else flags
    return any(flag in flags for flag in BFLOAT16_FLAGS)


def parse_cpus(text: str) -> set[int]:
    """CPU core numbers from ``text``: comma-separated cores or ranges (``"0"``, ``"0,2"``,
    ``"0-3"``); a one-line error naming ``text`` otherwise."""
    cores: set[int] = set()
    try:
        for part in text.split(","):
            first, _, last = part.strip().partition("-")
            cores.update(range(int(first), int(last or first) + 1))
    except ValueError:
        raise SystemExit(
            f"error: --cpus {text!r} is not a list of CPU cores; expected e.g. 0 or 0,1 or 0-3"
        ) from None
    if not cores:
        raise SystemExit(f"error: --cpus {text!r} names no core; expected e.g. 0 or 0,1 or 0-3")
    return cores


def pin_to_cpus(text: str) -> set[int]:
    """Keep this process on the CPU cores of ``text`` (``parse_cpus``): every thread it has now
    and, as threads inherit it, every one it starts. Call it before JAX starts its runtime, so
    XLA's thread pool sees only those cores. Where numbers are concerned this changes nothing
    (tested: a pinned sweep repeats an unpinned one); it keeps two sweeps that share a
    machine from interrupting each other's threads. Returns the cores."""
    import os

    cores = parse_cpus(text)
    if not hasattr(os, "sched_setaffinity"):
        raise SystemExit(f"error: --cpus {text!r} needs Linux (os.sched_setaffinity)")
    allowed = os.sched_getaffinity(0)
    if not cores <= allowed:
        raise SystemExit(
            f"error: --cpus {text!r} names core(s) {sorted(cores - allowed)} this process may "
            f"not use; expected a subset of {sorted(allowed)}"
        )
    tasks = Path("/proc/self/task")
    threads = [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [0]
    for thread in threads:
        try:
            os.sched_setaffinity(thread, cores)
        except ProcessLookupError:  # the thread ended since it was listed
            continue
    return cores


def split_cpus(parts: int) -> list[str] | None:
    """This process's CPU cores cut into ``parts`` equal consecutive shares, each as a
    ``--cpus`` value (``["0", "1"]`` for two on two cores); None where there are fewer cores
    than parts, or no way to know them (then nothing is pinned)."""
    import os

    if not hasattr(os, "sched_getaffinity"):
        return None
    cores = sorted(os.sched_getaffinity(0))
    if parts < 1 or len(cores) < parts:
        return None
    share = len(cores) // parts
    return [",".join(map(str, cores[i * share : (i + 1) * share])) for i in range(parts)]
