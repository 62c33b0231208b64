"""The actor's weight store: every verified weight message kept on disk, so a restarted actor
acts on the newest weights it ever verified. numpy only.

``DIR/v00000012.npz`` is the payload, ``DIR/v00000012.json`` its header (version, sha256, ...);
both are written atomically, the header last, and re-verified when read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from autosafe_jax.continual import wire
from autosafe_jax.storage import atomic_write


class WeightStore:
    """Verified weights in ``directory`` by version."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def save(self, header: dict[str, Any], payload: bytes) -> None:
        """Keep a verified message's payload and header (the header last: it marks it whole)."""
        stem = self.directory / f"v{int(header['version']):08d}"
        atomic_write(stem.with_suffix(".npz"), lambda f: f.write(payload))
        atomic_write(stem.with_suffix(".json"), lambda f: f.write(json.dumps(header).encode()))

    def newest(self) -> tuple[dict[str, Any], bytes, list[str]] | None:
        """``(header, payload, problems)`` of the newest version whose payload still matches its
        digest (``problems`` names the newer ones that did not); ``None`` if there is none."""
        problems = []
        for header_path in sorted(self.directory.glob("v*.json"), reverse=True):
            try:
                header = json.loads(header_path.read_text())
                payload = header_path.with_suffix(".npz").read_bytes()
                frames = [b"weights", json.dumps(header).encode(), payload]
                return (*wire.check_weights(frames), problems)
            except (OSError, ValueError) as error:
                problems.append(f"{header_path.name}: {error}")
        return None
