"""One linear model per task: ``lmi/models/<task>.py`` defines ``model() -> LinearModel``."""

from __future__ import annotations

import importlib
import pkgutil

from lmi.model import LinearModel


def model_names() -> list[str]:
    """Names of the tasks that ship a linear model, sorted."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def load_model(task: str) -> LinearModel:
    """The linear model of ``task``; an unknown task raises a ``ValueError`` naming the known."""
    known = model_names()
    if task not in known:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(known)}")
    return importlib.import_module(f"lmi.models.{task}").model()
