"""Independent float64 numpy check of an envelope (no cvxpy): the solver's word is not trusted."""

from __future__ import annotations

import numpy as np

from lmi.envelope import Envelope, row_label, symmetric_inverse
from lmi.model import LinearModel


class VerificationError(ValueError):
    """An envelope fails a check; the message names the check, the row and the value."""


def _generalized_max_eig(M: np.ndarray, P: np.ndarray) -> float:
    """Largest ``lam`` with ``M v = lam P v`` (M symmetric, P SPD), i.e. ``max v'Mv / v'Pv``."""
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    S = Li @ M @ Li.T
    return float(np.linalg.eigvalsh(0.5 * (S + S.T)).max())


def _system(envelope: Envelope, model: LinearModel | None) -> tuple[np.ndarray, np.ndarray]:
    if model is not None:
        return np.asarray(model.A, np.float64), np.asarray(model.B, np.float64)
    if envelope.A is not None and envelope.B is not None:
        return envelope.A, envelope.B
    from lmi.models import load_model

    model = load_model(envelope.task)
    return np.asarray(model.A, np.float64), np.asarray(model.B, np.float64)


def verify(envelope: Envelope, model: LinearModel | None = None, tol: float = 1e-6) -> dict:
    """Check the envelope; return its margins or raise :class:`VerificationError`.

    Uses ``model.A`` (n, n) / ``model.B`` (n, m) when given, else the envelope's own ``A``/``B``,
    else the task's current model. Checks, with ``Q = P^-1`` and ``A_cl = A + B K``:

    * ``P`` symmetric, ``min eig P > 0``;
    * continuous: ``max eig(A_cl' P + P A_cl) < 0`` and ``dV/dt <= -2 decay_rate V``;
      discrete: ``max eig(A_cl' P A_cl - (1 - decay_rate) P) < 0``;
    * every state row, normalised to rhs ``shrink * rhs_k``: ``a_k' Q a_k <= 1 + tol``;
    * every action row, normalised to rhs 1: ``b_j' K Q K' b_j <= 1 + tol``;
    * a model with a drift ``offset`` (its equilibrium input is not ``a_star``): the envelope
      stays invariant under it (:func:`offset_invariance`; ``offset_margin`` in the result).

    The returned dict holds floats/lists only (JSON-able); ``lyapunov_rate`` is
    ``max dV/dt / V`` (continuous) or ``max V(e+) / V(e)`` (discrete) over ``e != 0``.
    """
    P = np.asarray(envelope.P, np.float64)
    K = np.asarray(envelope.K, np.float64)
    A, B = _system(envelope, model)
    P, p_eigs = _checked_p(P)
    Q = symmetric_inverse(P)
    lyap_max, rate = _checked_lyapunov(envelope, A + B @ K, P, tol)
    state_vals, action_vals = _checked_rows(envelope, K, Q, tol)
    drift = _drift_margins(envelope, model, A, B, tol)
    return {
        **drift,
        "tol": tol,
        "p_min_eig": float(p_eigs.min()),
        "p_max_eig": float(p_eigs.max()),
        "lyapunov_max_eig": lyap_max,
        "lyapunov_rate": rate,
        "state_rows_max": max(state_vals, default=0.0),
        "action_rows_max": max(action_vals, default=0.0),
        "state_rows": state_vals,
        "action_rows": action_vals,
    }


def _checked_p(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P (n, n) symmetrised and its eigenvalues; ``VerificationError`` unless it is symmetric
    and positive definite."""
    asym = float(np.max(np.abs(P - P.T)))
    if asym > 1e-9 * max(1.0, float(np.max(np.abs(P)))):
        raise VerificationError(f"P symmetric: max |P - P'| = {asym:.3g}")
    P = 0.5 * (P + P.T)
    p_eigs = np.linalg.eigvalsh(P)
    if not p_eigs.min() > 0:
        raise VerificationError(f"P positive definite: min eigenvalue {p_eigs.min():.6g} <= 0")
    return P, p_eigs


def _checked_lyapunov(
    envelope: Envelope, A_cl: np.ndarray, P: np.ndarray, tol: float
) -> tuple[float, float]:
    """(max eigenvalue of the Lyapunov matrix, the rate of ``verify``'s docstring) of the closed
    loop A_cl (n, n); ``VerificationError`` unless V decreases (at the decay rate)."""
    alpha = float(envelope.decay_rate)
    if envelope.time == "continuous":
        M = A_cl.T @ P + P @ A_cl
        lyap_max = float(np.linalg.eigvalsh(0.5 * (M + M.T)).max())
        rate = _generalized_max_eig(M, P)
        if not lyap_max < 0:
            raise VerificationError(
                f"Lyapunov derivative: max eig(A_cl'P + P A_cl) = {lyap_max:.6g} is not < 0"
            )
        if alpha > 0 and rate > -2 * alpha + tol * max(1.0, 2 * alpha):
            raise VerificationError(
                f"decay rate: max (dV/dt)/V = {rate:.6g} > -2*decay_rate = {-2 * alpha:.6g}"
            )
        return lyap_max, rate
    if envelope.time == "discrete":
        M = A_cl.T @ P @ A_cl - (1 - alpha) * P
        lyap_max = float(np.linalg.eigvalsh(0.5 * (M + M.T)).max())
        rate = _generalized_max_eig(A_cl.T @ P @ A_cl, P)
        if not lyap_max < 0:
            raise VerificationError(
                f"Lyapunov decrease: max eig(A_cl'P A_cl - (1 - {alpha:g}) P) = {lyap_max:.6g} "
                "is not < 0"
            )
        return lyap_max, rate
    raise VerificationError(f"unknown time {envelope.time!r}")


def _checked_rows(
    envelope: Envelope, K: np.ndarray, Q: np.ndarray, tol: float
) -> tuple[list[float], list[float]]:
    """Each state row's ``a'Qa`` and each action row's ``b'KQK'b`` (normalised rows);
    ``VerificationError`` naming the first above ``1 + tol``."""
    state_vals = []
    for k, (row, rhs) in enumerate(zip(envelope.state_rows, envelope.state_rhs, strict=True)):
        a = row / (envelope.shrink * rhs)
        val = float(a @ Q @ a)
        state_vals.append(val)
        if not val <= 1 + tol:
            label = row_label(row, rhs, envelope.state_names)
            raise VerificationError(
                f"state row {k} ({label}, shrunk by {envelope.shrink:g}): "
                f"a'Qa = {val:.6g} > 1 + {tol:g}"
            )
    action_vals = []
    KQK = K @ Q @ K.T
    for j, (row, rhs) in enumerate(zip(envelope.action_rows, envelope.action_rhs, strict=True)):
        b = row / rhs
        val = float(b @ KQK @ b)
        action_vals.append(val)
        if not val <= 1 + tol:
            label = row_label(row, rhs, envelope.action_names)
            raise VerificationError(f"action row {j} ({label}): b'KQK'b = {val:.6g} > 1 + {tol:g}")
    return state_vals, action_vals


def _drift_margins(envelope: Envelope, model, A: np.ndarray, B: np.ndarray, tol: float) -> dict:
    """:func:`offset_invariance` of a model with a non-zero ``offset`` (discrete time only),
    else nothing (``{}``)."""
    offset = None if model is None else getattr(model, "offset", None)
    if offset is None or not np.any(np.asarray(offset)):
        return {}
    if envelope.time != "discrete":
        raise VerificationError("offset: a constant drift is checked for discrete models only")
    return offset_invariance(envelope, A, B, np.asarray(offset, np.float64), tol)


def check_matches(envelope: Envelope, model: LinearModel, rtol: float = 1e-9) -> None:
    """Raise :class:`VerificationError` if the artifact was solved for different model data.

    Compares ``s_star``, ``a_star``, the constraint rows/rhs, ``A``/``B`` (when stored), ``dt``,
    ``time``, ``shrink`` and ``decay_rate``.
    """
    stale = f"; the artifact is stale: re-run `python -m lmi solve {envelope.task}`"
    names = ["s_star", "a_star", "state_rows", "state_rhs", "action_rows", "action_rhs"]
    names += [k for k in ("A", "B") if getattr(envelope, k) is not None]
    for name in names:
        got = np.asarray(getattr(envelope, name), np.float64)
        want = np.asarray(getattr(model, name), np.float64)
        if got.shape != want.shape:
            raise VerificationError(
                f"{name}: artifact shape {got.shape} != model shape {want.shape}{stale}"
            )
        if not np.allclose(got, want, rtol=rtol, atol=rtol):
            diff = float(np.max(np.abs(got - want)))
            raise VerificationError(f"{name}: artifact differs from the model by {diff:.3g}{stale}")
    for name in ("dt", "shrink", "decay_rate"):
        got, want = float(getattr(envelope, name)), float(getattr(model, name))
        if not np.isclose(got, want, rtol=rtol, atol=0.0):
            raise VerificationError(f"{name}: artifact {got:g} != model {want:g}{stale}")
    if envelope.time != model.time:
        raise VerificationError(f"time: artifact {envelope.time!r} != model {model.time!r}{stale}")


def offset_invariance(
    envelope: Envelope, A: np.ndarray, B: np.ndarray, offset: np.ndarray, tol: float = 1e-6
) -> dict:
    """Does ``{e'Pe <= 1}`` stay invariant under ``e+ = (A + B K) e + offset`` (discrete time)?

    A plant whose equilibrium input differs from the envelope's ``a_star`` (a quadrotor heavier
    than the model: its hover thrust is larger) sees the safe loop with a constant drift
    ``offset`` (n,). With ``Q = L L'`` and ``v = L^-1 e``, the question is whether
    ``max_{|v| <= 1} |G v + c|^2 <= 1`` for ``G = L^-1 A_cl L``, ``c = L^-1 offset``; by the
    S-lemma (exact for one quadratic constraint) it holds iff some ``lam`` in [0, 1] makes
    ``M(lam) = [[lam I - G'G, -G'c], [-c'G, 1 - lam - c'c]]`` positive semidefinite. The least
    eigenvalue of ``M`` is concave in ``lam``: golden-section search finds its best value.

    Returns ``{"offset_margin": max_lam min eig M(lam), "offset_lambda": that lam}``; raises
    :class:`VerificationError` when the margin is below ``-tol`` (the drift pushes states out).
    """
    L = np.linalg.cholesky(symmetric_inverse(np.asarray(envelope.P, np.float64)))
    G = np.linalg.solve(L, (A + B @ envelope.K) @ L)
    c = np.linalg.solve(L, np.asarray(offset, np.float64))
    GtG, Gtc = G.T @ G, G.T @ c
    n = G.shape[0]

    def least(lam: float) -> float:
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = lam * np.eye(n) - GtG
        M[:n, n] = M[n, :n] = -Gtc
        M[n, n] = 1.0 - lam - c @ c
        return float(np.linalg.eigvalsh(M)[0])

    low, high = 0.0, 1.0
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    for _ in range(80):
        a, b = high - ratio * (high - low), low + ratio * (high - low)
        low, high = (low, b) if least(a) >= least(b) else (a, high)
    lam = 0.5 * (low + high)
    margin = least(lam)
    if not margin >= -tol:
        raise VerificationError(
            f"offset invariance: the drift {np.round(offset, 6).tolist()} leaves the envelope "
            f"(best S-lemma margin {margin:.3g} < -{tol:g})"
        )
    return {"offset_margin": margin, "offset_lambda": lam}
