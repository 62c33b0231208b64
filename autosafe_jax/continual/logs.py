"""The JSONL event logs the plant, actor and learner write (one JSON object per line)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any


class Log:
    """JSONL rows with a wall-clock ``time``, flushed per line (a killed actor loses none)."""

    def __init__(self, path: str | Path) -> None:
        self.file = Path(path).open("a", buffering=1)

    def __call__(self, event: str, **row: Any) -> None:
        self.file.write(json.dumps({"time": time.time(), "event": event, **row}) + "\n")
