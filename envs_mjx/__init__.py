"""Pure-JAX safe-RL tasks in the Brax Env API, each paired with a verified safety envelope.

import envs_mjx
env = envs_mjx.make("cartpole", x_goal=0.2)
state = env.reset(jax.random.key(0))

Importing this package imports ``mujoco.mjx`` first with its two known-harmless notices
("Failed to import warp" / "mujoco_warp": the optional GPU backend, never used here) filtered
out of stdout; every other line it prints still shows. ``AUTOSAFE_VERBOSE=1`` (or the sweep's
``--verbose``) shows them too.
"""

import contextlib
import io
import os
import re

HARMLESS_IMPORT_NOTICE = re.compile(r"^Failed to import (mujoco_)?warp: ")


def import_mjx_quietly() -> None:
    """Import ``mujoco.mjx`` (which brax imports too) without its missing-warp notices, unless
    ``AUTOSAFE_VERBOSE`` is set; a no-op once it is imported."""
    import sys

    if "mujoco.mjx" in sys.modules or os.environ.get("AUTOSAFE_VERBOSE"):
        import mujoco.mjx  # noqa: F401

        return
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        import mujoco.mjx  # noqa: F401
    for line in captured.getvalue().splitlines():
        if not HARMLESS_IMPORT_NOTICE.match(line):
            print(line)


import_mjx_quietly()

from envs_mjx.base import AutoResetWrapper, EnvState, SafeEnv  # noqa: E402
from envs_mjx.ode_task import OdeTask  # noqa: E402
from envs_mjx.registry import make, names, register  # noqa: E402

__all__ = ["AutoResetWrapper", "EnvState", "OdeTask", "SafeEnv", "make", "names", "register"]
