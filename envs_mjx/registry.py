"""Task registry: ``make(name, **overrides)`` and ``names()``."""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

from envs_mjx.base import SafeEnv

# name -> "module:Class"; imported lazily so that one task's import cost is not paid by all.
_TASKS: dict[str, str] = {}


def register(name: str, target: str) -> None:
    """Register task ``name`` implemented by ``target`` ("package.module:ClassName")."""
    _TASKS[name] = target


def names() -> list[str]:
    """Names of every registered task, sorted."""
    return sorted(_TASKS)


def env_class(name: str) -> type[SafeEnv]:
    """The ``SafeEnv`` subclass registered as ``name``; unknown names raise a ``ValueError``."""
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(names())}")
    module, cls = _TASKS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make(name: str, **overrides: Any) -> SafeEnv:
    """Build task ``name`` with its default params, replacing the fields named in ``overrides``.

    An override that is not a field of the task's params raises a ``ValueError`` listing them.
    """
    cls = env_class(name)
    fields = [f.name for f in dataclasses.fields(cls.params_type)]
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(
            f"unknown override(s) {unknown} for task {name!r}; valid: {', '.join(fields)}"
        )
    return cls(cls.params_type(**overrides))


register("cartpole", "envs_mjx.cartpole:CartPole")
register("glucose", "envs_mjx.glucose:Glucose")
register("quadrotor", "envs_mjx.quadrotor:Quadrotor")
register("quadruped", "envs_mjx.quadruped:Quadruped")
