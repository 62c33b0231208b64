"""The test session's one persistent compilation cache: a program that several tests compile
(the same smoke configuration, trained again to check a resume or a fault) is compiled once.
Set at import, before any test module compiles; shared by the session's workers and, through
``AUTOSAFE_COMPILE_CACHE``, by every sweep a test starts in a process of its own that names no
cache; removed when the session ends."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import pytest

from autosafe_jax.runner import enable_compile_cache

# The controlling process makes it; pytest-xdist's workers, started after this import, inherit
# the variable and share the directory, so a program compiled on one worker loads on the other.
_VARIABLE = "AUTOSAFE_TEST_JAX_CACHE"
if _VARIABLE not in os.environ:
    os.environ[_VARIABLE] = tempfile.mkdtemp(prefix="autosafe-test-jax-cache-")
    atexit.register(shutil.rmtree, os.environ[_VARIABLE], ignore_errors=True)
enable_compile_cache(os.environ[_VARIABLE])
os.environ.setdefault("AUTOSAFE_COMPILE_CACHE", os.environ[_VARIABLE])


def pytest_configure(config):
    """Register ``slow``: tests that the default run skips (``-m slow`` or AUTOSAFE_SLOW=1)."""
    config.addinivalue_line(
        "markers", "slow: long test, skipped unless `-m slow` (or AUTOSAFE_SLOW=1) asks for it"
    )


def pytest_collection_modifyitems(config, items):
    """Skip the ``slow`` tests unless the ``-m`` expression names them or AUTOSAFE_SLOW is set."""
    if "slow" in (config.getoption("-m") or "") or os.environ.get("AUTOSAFE_SLOW"):
        return
    skip = pytest.mark.skip(reason="slow: run with `-m slow` or AUTOSAFE_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
