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


# The test files that take longest, longest first (their summed durations in one make test run
# on a 2-core AVX2 EPYC, 2026-12-25: 390 s down to 30 s). make test hands whole files to its two
# workers in collection order (--no-loadscope-reorder), so these go first and the short files
# fill in at the end: both workers then finish together, instead of one running a long file
# alone while the other waits (pytest-xdist's own order puts files with few tests last).
LONGEST_FIRST = (
    "test_train.py",
    "test_env_quadruped.py",
    "test_cluster.py",
    "test_methods.py",
    "test_faults.py",
    "test_grid.py",
    "test_deploy.py",
    "test_inference.py",
    "test_continual.py",
    "test_brax_api.py",
    "test_adding_a_task.py",
    "test_report.py",
    "test_cbf_numpy.py",
    "test_gpu_path.py",
    "test_envs_common.py",
    "test_randomise.py",
    "test_precision.py",
    "test_notebook.py",
    "test_bench.py",
    "test_policy.py",
)


def longest_first(items: list) -> None:
    """Reorder ``items`` in place by ``LONGEST_FIRST`` (the other files after them, in their
    own order), keeping each file's tests in their order."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_collection_modifyitems(config, items):
    """Order the files ``longest_first``; skip the ``slow`` tests unless the ``-m`` expression
    names them or AUTOSAFE_SLOW is set."""
    longest_first(items)
    if "slow" in (config.getoption("-m") or "") or os.environ.get("AUTOSAFE_SLOW"):
        return
    skip = pytest.mark.skip(reason="slow: run with `-m slow` or AUTOSAFE_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
