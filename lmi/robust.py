"""Uncertain linear models: the family of a task's model over a box of parameter values, for a
robust (polytopic) envelope, ``lmi.solve(nominal, vertices=vertex_models(...))``.

A model whose ``A`` and ``B`` depend on physical parameters (masses, frictions, patient
constants) is linearised at every corner of the declared ranges. An envelope that satisfies the
decrease condition at every corner satisfies it on the whole box when ``(A, B)`` depends affinely
on the parameters (the condition is convex in ``(A, B)``); where it does not, add interior
samples (``samples``) and check the result on a dense random sample (``sample_models``).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from lmi.model import LinearModel

# (A, B) of the model at the given parameter values, or (A, B, offset) where the parameters move
# the equilibrium (LinearModel.offset).
Linearise = Callable[..., tuple[np.ndarray, ...]]


def vertex_models(
    nominal: LinearModel, linearise: Linearise, ranges: Mapping[str, tuple[float, float]]
) -> list[LinearModel]:
    """``nominal`` with ``(A, B) = linearise(**corner)`` at each of the ``2^k`` corners of the
    ``k`` parameter ranges (``{name: (low, high)}``); each vertex's ``notes`` names its values.
    A range with ``low > high`` or a non-finite end is a ``ValueError`` naming it."""
    for name, (low, high) in ranges.items():
        if not (np.isfinite(low) and np.isfinite(high) and low <= high):
            raise ValueError(f"range of {name!r} is ({low}, {high}); expected finite low <= high")
    names = list(ranges)
    corners = itertools.product(*(ranges[name] for name in names))
    return [model_at(nominal, linearise, dict(zip(names, c, strict=True))) for c in corners]


def sample_models(
    nominal: LinearModel,
    linearise: Linearise,
    ranges: Mapping[str, tuple[float, float]],
    count: int,
    seed: int = 0,
) -> list[LinearModel]:
    """``count`` models at parameter values drawn uniformly from the box (for checking)."""
    rng = np.random.default_rng(seed)
    draws = [
        {n: float(rng.uniform(lo, hi)) for n, (lo, hi) in ranges.items()} for _ in range(count)
    ]
    return [model_at(nominal, linearise, values) for values in draws]


def model_at(
    nominal: LinearModel, linearise: Linearise, values: Mapping[str, float]
) -> LinearModel:
    """``nominal`` with the ``(A, B)`` of ``linearise(**values)``; notes name the values."""
    A, B, *drift = linearise(**values)
    notes = ", ".join(f"{name}={value:g}" for name, value in values.items())
    offset = np.asarray(drift[0], float) if drift else None
    return dataclasses.replace(
        nominal, A=np.asarray(A, float), B=np.asarray(B, float), offset=offset, notes=notes
    )


ROBUST_SUFFIX = "-robust"


def uncertainty(task: str) -> tuple[Linearise, dict[str, tuple[float, float]]]:
    """A shipped task's parameterised linearisation and declared ranges (``UNCERTAIN`` in
    ``lmi/models/<task>.py``); a task that declares none is a ``ValueError`` saying so. The
    linearisation is the module's ``robust_linearisation`` where it has one (a discrete model,
    or one whose equilibrium moves: it returns ``(A, B, offset)``), else ``linearisation``."""
    import importlib

    module = importlib.import_module(f"lmi.models.{task}")
    ranges = getattr(module, "UNCERTAIN", None)
    if not ranges:
        raise ValueError(
            f"task {task!r} declares no uncertain parameters (UNCERTAIN in lmi/models/{task}.py)"
        )
    return getattr(module, "robust_linearisation", module.linearisation), dict(ranges)


def solve_robust(task: str, solver: str = "CLARABEL") -> tuple[Any, dict]:
    """The robust envelope of a shipped task over its declared range, named
    ``<task>-robust`` (its artifact lies beside the nominal one); the report lists the range."""
    from lmi.models import load_model
    from lmi.solve import solve

    nominal = load_model(task)
    linearise, ranges = uncertainty(task)
    envelope, report = solve(
        nominal, solver=solver, vertices=vertex_models(nominal, linearise, ranges)
    )
    report = {
        **report,
        "task": task + ROBUST_SUFFIX,
        "uncertain": {k: list(v) for k, v in ranges.items()},
    }
    return dataclasses.replace(envelope, task=task + ROBUST_SUFFIX), report


def verify_robust(envelope: Any, task: str, samples: int = 200, seed: int = 0) -> dict:
    """Check a robust envelope at the nominal model, every vertex of the declared range and
    ``samples`` random draws from it; the worst Lyapunov rate (and, where the range moves the
    equilibrium, the least drift-invariance margin), or a ``VerificationError`` naming the model
    that breaks it."""
    from lmi.models import load_model
    from lmi.verify import VerificationError, verify

    nominal = load_model(task)
    linearise, ranges = uncertainty(task)
    family = [nominal, *vertex_models(nominal, linearise, ranges)]
    family += sample_models(nominal, linearise, ranges, samples, seed)
    worst, drift = -np.inf, np.inf
    for model in family:
        try:
            margins = verify(envelope, model)
        except VerificationError as exc:
            raise VerificationError(
                f"{task} at {model.notes or 'the nominal model'}: {exc}"
            ) from exc
        worst = max(worst, margins["lyapunov_rate"])
        drift = min(drift, margins.get("offset_margin", np.inf))
    summary = {"models": len(family), "worst_lyapunov_rate": float(worst)}
    if np.isfinite(drift):
        summary["least_offset_margin"] = float(drift)
    return summary
