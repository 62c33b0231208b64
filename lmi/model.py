"""The linear model a safety envelope is solved for.

A task's model lives in ``lmi/models/<task>.py`` as a function ``model() -> LinearModel``.
Everything here is float64 numpy; nothing in ``lmi`` is imported by jitted code.

Coordinates: the envelope state is ``e = s - s_star`` and the envelope action is
``u = a - a_star``. Constraints are written in those coordinates, ``state_rows @ e <= state_rhs``
and ``action_rows @ u <= action_rhs``; the solver normalises every row to right-hand side 1
(so each right-hand side must be > 0, i.e. the equilibrium strictly satisfies it).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np


@dataclasses.dataclass(frozen=True)
class LinearModel:
    """A linearisation ``de/dt = A e + B u`` (or ``e+ = A e + B u``) with polytopic limits.

    Attributes:
      name: task name, also the artifact's file stem.
      A: (n, n) state matrix (continuous time unless ``time == "discrete"``).
      B: (n, m) input matrix.
      s_star: (n,) equilibrium in the environment's state coordinates.
      a_star: (m,) equilibrium action in the environment's action units.
      state_rows, state_rhs: (n_s, n), (n_s,) constraints ``state_rows @ e <= state_rhs``. They must
        bound every coordinate (add loose rows for velocities the task does not constrain).
      action_rows, action_rhs: (n_a, m), (n_a,) constraints ``action_rows @ u <= action_rhs``.
      dt: control period in seconds (used by the discrete variant and stored in the artifact).
      state_names, action_names: labels for reports.
      time: "continuous" (App. A, eqs. 16-20) or "discrete" (``A``, ``B`` already discretised).
      decay_rate: margin ``alpha >= 0``: continuous ``A_cl Q + Q A_cl' + 2 alpha Q <= 0``;
        discrete ``V(e+) <= (1 - alpha) V(e)`` (with ``0 <= alpha < 1``).
      shrink: factor in (0, 1]: the state rows are tightened to ``shrink * state_rhs`` so the
        envelope sits inside the safety set with room for model mismatch (paper section 5.1).
      state_scale, action_scale: (n,), (m,) typical magnitudes used to condition the LMI
        (the solver works in ``e / state_scale``, ``u / action_scale``); ``None`` derives them
        from the constraint rows.
      safety_rows_count: how many of the first state rows are the task's real safety constraints
        (the rest are loose conditioning bounds); reports and tests use it.
      notes: free text that ends up in the human-readable report.
      offset: (n,) constant drift of a plant whose equilibrium input is not ``a_star``
        (discrete time only): ``e+ = A e + B u + offset``. ``None`` (the nominal model) is no
        drift. A vertex of an uncertain range has one where the parameters move the
        equilibrium (a heavier quadrotor needs more than the model's hover thrust); the envelope
        must then stay invariant under it (``lmi.verify.offset_invariance``).
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    s_star: np.ndarray
    a_star: np.ndarray
    state_rows: np.ndarray
    state_rhs: np.ndarray
    action_rows: np.ndarray
    action_rhs: np.ndarray
    dt: float
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    time: Literal["continuous", "discrete"] = "continuous"
    decay_rate: float = 0.0
    shrink: float = 1.0
    state_scale: np.ndarray | None = None
    action_scale: np.ndarray | None = None
    safety_rows_count: int | None = None
    notes: str = ""
    offset: np.ndarray | None = None

    @property
    def n(self) -> int:
        """State dimension."""
        return int(np.shape(self.A)[0])

    @property
    def m(self) -> int:
        """Action dimension."""
        return int(np.shape(self.B)[1])


def box_rows(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows for ``lower <= x <= upper`` (elementwise, shape (k,)), as ``(rows (2k, k), rhs (2k,))``.

    Use ``np.inf`` for a side that is not bounded; that row is dropped.
    """
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    k = lower.shape[0]
    eye = np.eye(k)
    rows = np.concatenate([eye, -eye])
    rhs = np.concatenate([upper, -lower])
    keep = np.isfinite(rhs)
    return rows[keep], rhs[keep]
