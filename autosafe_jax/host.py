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
