"""How long each sitting of a run took, kept across stops so that ``done.json`` covers them all.

A run trained in several sittings (stopped and resumed) compiles once per sitting and trains
some of its chunks in each. ``timings.json`` in the run directory holds one record per sitting:
what getting the program took (``compile_s``: a compile, or a load from the compile cache), the
program's seed-steps per chunk, its device count and name, and the seconds of every chunk it
kept. ``done.json`` is summarised from all of them (``done_summary``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from autosafe_jax.storage import write_atomic

TIMINGS_NAME = "timings.json"
RECORD_KEYS = ("compile_s", "seed_steps_per_chunk", "devices", "chunk_s")


def read_sittings(run_dir: Path) -> list[dict]:
    """The sitting records of ``run_dir`` (empty when it has no ``timings.json``); a file that
    does not parse raises ``ValueError`` naming it."""
    path = Path(run_dir) / TIMINGS_NAME
    if not path.exists():
        return []
    try:
        sittings = json.loads(path.read_text(errors="replace"))["sittings"]
        if not isinstance(sittings, list):
            raise TypeError(f"'sittings' is a {type(sittings).__name__}")
        for record in sittings:
            if not set(RECORD_KEYS) <= set(record) or not isinstance(record["chunk_s"], dict):
                raise TypeError(f"a sitting lacks one of {RECORD_KEYS}: {record}")
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path} is not a timings file this code wrote ({error})") from None
    return sittings


def begin_sitting(
    run_dir: Path,
    compile_s: float,
    seed_steps_per_chunk: int,
    devices: int,
    log: Callable[[str], None],
    program: str | None = None,
) -> int:
    """Add a sitting's record to ``run_dir``'s ``timings.json`` and return its index. A damaged
    file is moved aside to ``timings.json.damaged`` and said so in ``log`` (only timings are
    lost: the run itself lives in its checkpoints)."""
    try:
        sittings = read_sittings(run_dir)
    except ValueError as error:
        damaged = Path(run_dir) / f"{TIMINGS_NAME}.damaged"
        (Path(run_dir) / TIMINGS_NAME).replace(damaged)
        log(f"{error}; moved to {damaged}, and the timings start again at this sitting")
        sittings = []
    record = {
        "compile_s": compile_s,
        "seed_steps_per_chunk": seed_steps_per_chunk,
        "devices": devices,
        "chunk_s": {},
    }
    if program is not None:
        record["program"] = program
    sittings.append(record)
    _write(run_dir, sittings)
    return len(sittings) - 1


def note_chunk(run_dir: Path, sitting: int, chunk: int, seconds: float) -> None:
    """Record that sitting ``sitting`` of ``run_dir`` kept ``chunk`` after ``seconds``."""
    sittings = read_sittings(run_dir)
    sittings[sitting]["chunk_s"][str(chunk)] = seconds
    _write(run_dir, sittings)


def _write(run_dir: Path, sittings: list[dict]) -> None:
    write_atomic(Path(run_dir) / TIMINGS_NAME, json.dumps({"sittings": sittings}, indent=1) + "\n")


def done_summary(sittings: list[dict]) -> dict:
    """The timing part of ``done.json`` over every sitting: ``compile_s`` of the first (later
    sittings usually load the program from the compile cache), ``mean_chunk_s`` and
    ``seed_steps_per_s`` over every timed chunk (total seed-steps over total seconds, so
    sittings with other programs or device counts count by their work), ``median_seed_steps_per_s``
    at the median chunk rate, ``chunks_timed``, ``devices`` and ``program`` of the last sitting,
    and ``sittings``: each one's compile time, chunks and rate."""
    seconds = [s for r in sittings for s in r["chunk_s"].values()]
    steps = [r["seed_steps_per_chunk"] for r in sittings for _ in r["chunk_s"]]
    rates = [n / s for n, s in zip(steps, seconds, strict=True)]
    summary = {
        "compile_s": sittings[0]["compile_s"] if sittings else None,
        "mean_chunk_s": float(np.mean(seconds)) if seconds else None,
        "seed_steps_per_s": sum(steps) / sum(seconds) if seconds else None,
        "median_seed_steps_per_s": float(np.median(rates)) if rates else None,
        "chunks_timed": len(seconds),
        "devices": sittings[-1]["devices"] if sittings else None,
    }
    if sittings and "program" in sittings[-1]:
        summary["program"] = sittings[-1]["program"]
    summary["sittings"] = [_sitting_summary(r) for r in sittings]
    return summary


def _sitting_summary(record: dict) -> dict:
    chunks = sorted(int(c) for c in record["chunk_s"])
    total = sum(record["chunk_s"].values())
    out = {
        "compile_s": record["compile_s"],
        "chunks": [chunks[0], chunks[-1]] if chunks else [],
        "seed_steps_per_s": record["seed_steps_per_chunk"] * len(chunks) / total if total else None,
        "devices": record["devices"],
    }
    if "program" in record:
        out["program"] = record["program"]
    return out


__all__ = ["TIMINGS_NAME", "begin_sitting", "done_summary", "note_chunk", "read_sittings"]
