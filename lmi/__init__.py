"""Offline LMI synthesis of AutoSafe safety envelopes (paper App. A) and their numpy artifacts.

``load_envelope(task)`` gives the :class:`Envelope` (``P``, ``K``, ``s_star``, ``a_star``, the
constraint rows) that training uses; ``solve(model)`` and ``verify(envelope)`` regenerate and check
it. Importing this package does not import cvxpy (only :func:`solve` does, when called).
"""

from lmi.envelope import (
    Envelope,
    EnvelopeError,
    EnvelopeMissingError,
    load_envelope,
    load_report,
    save_envelope,
)
from lmi.model import LinearModel, box_rows
from lmi.solve import (
    InfeasibleError,
    ModelError,
    SolveError,
    SolverUnavailableError,
    check_model,
    solve,
)
from lmi.verify import VerificationError, verify

__all__ = [
    "Envelope",
    "EnvelopeError",
    "EnvelopeMissingError",
    "InfeasibleError",
    "LinearModel",
    "ModelError",
    "SolveError",
    "SolverUnavailableError",
    "VerificationError",
    "box_rows",
    "check_model",
    "load_envelope",
    "load_report",
    "save_envelope",
    "solve",
    "verify",
]
