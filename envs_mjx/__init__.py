"""Pure-JAX safe-RL tasks in the Brax Env API, each paired with a verified safety envelope.

import envs_mjx
env = envs_mjx.make("cartpole", x_goal=0.2)
state = env.reset(jax.random.key(0))

Importing this package imports ``mujoco.mjx`` first with its two known-harmless notices
("Failed to import warp" / "mujoco_warp": the optional GPU backend, never used here) filtered
out of stdout; every other line it prints still shows. ``AUTOSAFE_VERBOSE=1`` (or the sweep's
``--verbose``) shows them too.

Brax, MuJoCo and MJX are needed by the quadruped only: without them (an image with another jax
and none of the three) the pure-JAX ODE tasks (cart-pole, glucose, quadrotor) run on stand-ins
for Brax's ``Env``/``Wrapper``/``Base`` (``envs_mjx.brax_compat``), and ``make("quadruped")``
says in one line which package is missing.
"""

import contextlib
import io
import os
import re
from typing import Any

HARMLESS_IMPORT_NOTICE = re.compile(r"^Failed to import (mujoco_)?warp: ")


def import_mjx_quietly() -> None:
    """Import ``mujoco.mjx`` (which brax imports too) without its missing-warp notices, unless
    ``AUTOSAFE_VERBOSE`` is set; a no-op once it is imported or where it is not installed."""
    import sys

    if "mujoco.mjx" in sys.modules or os.environ.get("AUTOSAFE_VERBOSE"):
        with contextlib.suppress(ModuleNotFoundError):  # only the quadruped needs it
            import mujoco.mjx  # noqa: F401
        return
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            import mujoco.mjx  # noqa: F401
    except ModuleNotFoundError:
        pass  # not installed: only the quadruped needs it (``make`` names it)
    for line in captured.getvalue().splitlines():
        if not HARMLESS_IMPORT_NOTICE.match(line):
            print(line)


import_mjx_quietly()

from envs_mjx import registry  # noqa: E402
from envs_mjx.base import AutoResetWrapper, EnvState, SafeEnv  # noqa: E402
from envs_mjx.ode_task import OdeTask  # noqa: E402
from envs_mjx.registry import names, register  # noqa: E402

# Top-level modules a task may need beyond jax/flax (the quadruped: MJX and qpax), and what to
# install for each.
OPTIONAL_PACKAGES = {
    "mujoco": "mujoco and mujoco-mjx",
    "brax": "brax",
    "qpax": "qpax",
}


def make(name: str, **overrides: Any) -> SafeEnv:
    """``envs_mjx.registry.make``: task ``name`` with its default params, the fields named in
    ``overrides`` replaced. A task whose optional package is not installed (the quadruped
    without mujoco / mujoco-mjx / qpax) raises a one-line ``ModuleNotFoundError`` naming it."""
    try:
        return registry.make(name, **overrides)
    except ModuleNotFoundError as error:
        root = (error.name or "").split(".")[0]
        if root not in OPTIONAL_PACKAGES:
            raise
        message = (
            f"task {name!r} cannot run here: no module {error.name!r} (install "
            f"{OPTIONAL_PACKAGES[root]} at the versions pinned in pyproject.toml, or use a "
            "pure-JAX task: cartpole, glucose, quadrotor)"
        )
        raise ModuleNotFoundError(message, name=error.name) from None


__all__ = ["AutoResetWrapper", "EnvState", "OdeTask", "SafeEnv", "make", "names", "register"]
