"""docs/adding-a-task.md's worked example, run as written: a task defined in user code only
(environment, linear model, envelope solved by lmi, registry entry) trains with AutoSafe and
SAC, its policy loads, and a task without an envelope trains SAC and refuses AutoSafe."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

GUIDE = Path(__file__).parent.parent / "docs" / "adding-a-task.md"


def guide_code() -> str:
    """Every ```python block of the guide, in order, as one script."""
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), flags=re.S)
    assert len(blocks) >= 5, "the guide lost its code blocks"
    return "\n".join(blocks)


def test_the_guides_user_task_trains_loads_and_refuses_what_it_cannot(tmp_path):
    script = tmp_path / "guide.py"
    script.write_text(guide_code())
    done = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = done.stdout
    # AutoSafe on the rail never leaves |x| <= 1 in its evaluation.
    autosafe = re.search(r"^autosafe evaluation return (\S+) violations (\S+)$", out, re.M)
    assert autosafe and float(autosafe.group(2)) == 0.0, out
    assert re.search(r"^sac evaluation return -?\d", out, re.M), out
    assert (tmp_path / "runs/rail/autosafe/done.json").exists()
    assert (tmp_path / "runs/rail-free/sac/done.json").exists()
    loaded = re.search(r"^x after 100 steps: (\S+) lam: (\S+) violated: (\w+)$", out, re.M)
    assert loaded and loaded.group(3) == "False" and abs(float(loaded.group(1))) <= 1.0, out
    assert 0.0 <= float(loaded.group(2)) <= 1.0
    assert "method 'autosafe' needs a safety envelope, and task 'rail-free' has none" in out
    assert not (tmp_path / "runs/rail-free/autosafe/checkpoints").exists()
