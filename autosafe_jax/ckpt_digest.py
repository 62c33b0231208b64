"""Content digests of checkpoints, and the choice of the newest checkpoint that verifies.

After a checkpoint is written, ``write_digest`` records the SHA-256 of every file in its step
directory (``<checkpoints>/<step>/digest.json``: the array files orbax wrote hold every leaf of
the state, the policy and the metadata). Before a checkpoint is used, ``verify_digest`` checks
the files against it, so flipped bytes, a truncated or missing file, or a cut metadata file are
found before they reach training. ``usable_steps`` lists the steps newest first, each as a
``Verdict``: whether it may be used, and what is wrong with it, if anything.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import NamedTuple

DIGEST_NAME = "digest.json"
UNVERIFIED = "unverified: it has no digest.json (written before checkpoint digests)"


class Verdict(NamedTuple):
    """One checkpoint step: ``usable`` when its files match their digest or it predates
    digests (then ``problem`` is ``UNVERIFIED``); ``problem`` None when it verified."""

    step: int
    usable: bool
    problem: str | None


def file_digests(step_dir: Path) -> dict[str, str]:
    """SHA-256 (hex) of every file under ``step_dir`` except the digest itself, by path."""
    digests = {}
    for path in sorted(p for p in step_dir.rglob("*") if p.is_file()):
        relative = path.relative_to(step_dir).as_posix()
        if relative == DIGEST_NAME:
            continue
        sha = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                sha.update(block)
        digests[relative] = sha.hexdigest()
    return digests


def write_digest(step_dir: Path) -> None:
    """Record ``step_dir``'s file digests (call once its checkpoint is completely written)."""
    text = json.dumps({"files": file_digests(step_dir)}, indent=1, sort_keys=True)
    temporary = step_dir / f"{DIGEST_NAME}.tmp"
    temporary.write_text(text)
    temporary.replace(step_dir / DIGEST_NAME)


def verify_digest(step_dir: Path) -> str | None:
    """None if ``step_dir`` matches its digest; else what is wrong, in a few words. A checkpoint
    written before digests existed (no ``digest.json``) is reported as unverified."""
    try:
        recorded = json.loads((step_dir / DIGEST_NAME).read_text())["files"]
    except FileNotFoundError:
        return UNVERIFIED
    except (OSError, ValueError, KeyError, TypeError) as error:
        return f"its digest.json is damaged ({error})"
    found = file_digests(step_dir)
    missing = sorted(set(recorded) - set(found))
    if missing:
        return f"{len(missing)} file(s) missing, e.g. {missing[0]}"
    changed = sorted(name for name in recorded if found[name] != recorded[name])
    if changed:
        return f"{len(changed)} file(s) do not match their digest, e.g. {changed[0]}"
    return None


def usable_steps(directory: Path, steps: list[int]) -> list[Verdict]:
    """``steps`` newest first, each with the ``Verdict`` of ``verify_digest`` on
    ``directory/<step>``."""
    verdicts = []
    for step in sorted(steps, reverse=True):
        problem = verify_digest(directory / str(step))
        verdicts.append(Verdict(step, problem in (None, UNVERIFIED), problem))
    return verdicts


__all__ = [
    "DIGEST_NAME",
    "UNVERIFIED",
    "Verdict",
    "file_digests",
    "usable_steps",
    "verify_digest",
    "write_digest",
]
