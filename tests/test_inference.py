"""Loading a trained policy in a plain process, whatever device count trained it, and the
README's notebook snippets run as written."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parent.parent

TRAIN_ON_TWO = """
import jax
jax.config.update("jax_num_cpu_devices", 2)
from autosafe_jax.config import smoke_config
from autosafe_jax.runner import run
run(smoke_config("cartpole", "autosafe", seeds=3), {run_dir!r}, log=lambda _: None)
"""

LOAD_AND_ACT = """
import json, jax, jax.numpy as jnp
from autosafe_jax import load_policy
policy = load_policy({run_dir!r}, seed_index=2)
state = policy.env.reset(jax.random.PRNGKey(0))
action, extras = policy(state.obs, state.safety_state, jax.random.PRNGKey(1), True)
print(json.dumps({{"devices": jax.device_count(), "action": action.tolist(),
                  "lam": float(extras["lam"])}}))
"""


def _python(code: str) -> str:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one host device
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_policy_saved_on_two_devices_loads_in_a_one_device_process(tmp_path):
    run_dir = str(tmp_path / "run")
    _python(TRAIN_ON_TWO.format(run_dir=run_dir))
    meta = json.loads((tmp_path / "run" / "done.json").read_text())
    assert meta["devices"] == 2
    loaded = json.loads(_python(LOAD_AND_ACT.format(run_dir=run_dir)).splitlines()[-1])
    assert loaded["devices"] == 1
    two = json.loads(
        _python(
            'import jax\njax.config.update("jax_num_cpu_devices", 2)\n'
            + LOAD_AND_ACT.format(run_dir=run_dir)
        ).splitlines()[-1]
    )
    assert two["devices"] == 2
    assert loaded["action"] == two["action"] and loaded["lam"] == two["lam"]


def readme_python_blocks() -> list[str]:
    """The README's ```python blocks, in order."""
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_snippets_run_as_written(tmp_path):
    """Every Python block of the README, executed literally in order in one fresh process,
    from a directory holding the run the first one loads (``runs/cartpole/autosafe``)."""
    blocks = readme_python_blocks()
    assert len(blocks) >= 2
    _python(
        TRAIN_ON_TWO.replace(", seeds=3", "").format(
            run_dir=str(tmp_path / "runs" / "cartpole" / "autosafe")
        )
    )
    script = tmp_path / "readme_snippets.py"
    script.write_text("\n".join(blocks))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = str(ROOT)
    done = subprocess.run(
        [sys.executable, str(script)], env=env, cwd=tmp_path, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-3000:]
