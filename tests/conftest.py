"""The test session's one persistent compilation cache: a program that several tests compile
(the same smoke configuration, trained again to check a resume or a fault) is compiled once.
Set at import, before any test module compiles; removed when the session ends."""

from __future__ import annotations

import atexit
import shutil
import tempfile

from autosafe_jax.runner import enable_compile_cache

_CACHE = tempfile.mkdtemp(prefix="autosafe-test-jax-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
enable_compile_cache(_CACHE)
