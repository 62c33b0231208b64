"""AutoSafe in JAX: the safe policy (SEM, ERA, SCM), SAC, and the jitted training loop.

Public entry points: ``load_policy`` / ``make_policy`` (inference, no trainer needed),
``make_train`` (pure training functions), ``runner.run`` (host loop with checkpoints).

The names below are imported on first use, so that a submodule without JAX (``storage``, the
file helpers ``lmi`` writes envelopes with) can be imported on its own.
"""

from __future__ import annotations

import importlib
from typing import Any

_HOMES = {
    "LoadedPolicy": "autosafe_jax.inference",
    "load_policy": "autosafe_jax.inference",
    "make_policy": "autosafe_jax.inference",
    "TrainConfig": "autosafe_jax.config",
    "paper_config": "autosafe_jax.config",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'autosafe_jax' has no attribute {name!r}")
    return getattr(importlib.import_module(_HOMES[name]), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOMES))
