"""Offline synthesis of the safety envelope and safe gain (paper App. A, eqs. 16-20).

Variables ``Q = P^-1`` (n x n, symmetric) and ``R = K Q`` (m x n); maximise ``log det Q`` s.t.

* continuous (``de/dt = A e + B u``):
  ``A Q + Q A' + B R + R' B' + 2 (decay_rate + eps) Q <= 0`` with ``eps = lyap_margin / dt``;
* discrete (``e+ = A e + B u``): ``V(e+) <= (1 - decay_rate - eps) V(e)`` for ``u = K e``, by
  Schur complement ``[[(1 - decay_rate - eps) Q, (A Q + B R)'], [A Q + B R, Q]] >= 0`` with
  ``eps = lyap_margin`` (multiply the Schur condition left and right by ``P = Q^-1``);
* every state row, normalised to rhs 1 after tightening to ``shrink * rhs``: ``a' Q a <= 1``;
* every action row, normalised to rhs 1: ``[[1, b' R], [R' b, Q]] >= 0`` (i.e. ``b'KQK'b <= 1``).

The LMI is solved in scaled coordinates ``e = Ds e_hat``, ``u = Du u_hat`` (see
:func:`default_scales`) and mapped back. The margin ``eps`` (a tiny extra decay rate, ``-eps Q``
rather than ``-eps I`` so it is invariant under the scaling) makes the Lyapunov inequality strict
for the independent check in :mod:`lmi.verify`. cvxpy is imported only inside :func:`solve`.
"""

from __future__ import annotations

import time as _time
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from lmi.envelope import Envelope, row_label, symmetric_inverse
from lmi.model import LinearModel
from lmi.verify import VerificationError, verify

PREFERRED_SOLVERS = ("CLARABEL", "SCS")
# SCS is a first-order method: at its default tolerance its "optimal" answers fail the check.
SCS_OPTIONS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000}


class ModelError(ValueError):
    """The linear model cannot give an envelope (shapes, values, controllability, bounds)."""


class SolveError(RuntimeError):
    """The solver did not return a usable solution."""


class InfeasibleError(SolveError):
    """The LMI is infeasible or unbounded; the message names the solver status."""


class SolverUnavailableError(SolveError):
    """The requested conic solver is not installed; the message lists the installed ones."""


# ---------------------------------------------------------------------------- model checks


def _as_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ModelError(f"{name}: got shape {arr.shape}, expected {shape}")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        idx = tuple(int(i) for i in bad[0])
        raise ModelError(f"{name}: non-finite entry {arr[idx]} at index {idx}")
    return arr


def _check_shapes(model: LinearModel) -> None:
    A = np.asarray(model.A)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise ModelError(f"A: got shape {A.shape}, expected a square (n, n) matrix")
    B = np.asarray(model.B)
    n = A.shape[0]
    if B.ndim != 2 or B.shape[0] != n or B.shape[1] == 0:
        raise ModelError(f"B: got shape {B.shape}, expected ({n}, m) with m >= 1")
    m = B.shape[1]
    n_s = np.shape(model.state_rhs)[0] if np.ndim(model.state_rhs) == 1 else -1
    n_a = np.shape(model.action_rhs)[0] if np.ndim(model.action_rhs) == 1 else -1
    if n_s < 1:
        raise ModelError(f"state_rhs: got shape {np.shape(model.state_rhs)}, expected (n_s,)")
    if n_a < 0:
        raise ModelError(f"action_rhs: got shape {np.shape(model.action_rhs)}, expected (n_a,)")
    expected = {
        "A": (n, n),
        "B": (n, m),
        "s_star": (n,),
        "a_star": (m,),
        "state_rows": (n_s, n),
        "state_rhs": (n_s,),
        "action_rows": (n_a, m),
        "action_rhs": (n_a,),
    }
    if model.state_scale is not None:
        expected["state_scale"] = (n,)
    if model.action_scale is not None:
        expected["action_scale"] = (m,)
    if model.offset is not None:
        expected["offset"] = (n,)
    for name, shape in expected.items():
        _as_array(name, getattr(model, name), shape)
    for name, scale in (("state_scale", model.state_scale), ("action_scale", model.action_scale)):
        if scale is not None and not np.all(np.asarray(scale) > 0):
            raise ModelError(f"{name}: every entry must be > 0, got {np.asarray(scale)}")
    if len(model.state_names) != n:
        raise ModelError(f"state_names: got {len(model.state_names)} names, expected {n}")
    if len(model.action_names) != m:
        raise ModelError(f"action_names: got {len(model.action_names)} names, expected {m}")


def _check_scalars(model: LinearModel) -> None:
    if model.time not in ("continuous", "discrete"):
        raise ModelError(f"time: got {model.time!r}, expected 'continuous' or 'discrete'")
    if not (np.isfinite(model.dt) and model.dt > 0):
        raise ModelError(f"dt: got {model.dt}, expected a finite period > 0")
    if not (np.isfinite(model.shrink) and 0 < model.shrink <= 1):
        raise ModelError(f"shrink: got {model.shrink}, expected a value in (0, 1]")
    if not (np.isfinite(model.decay_rate) and model.decay_rate >= 0):
        raise ModelError(f"decay_rate: got {model.decay_rate}, expected >= 0")
    if model.time == "discrete" and model.decay_rate >= 1:
        raise ModelError(f"decay_rate: got {model.decay_rate}, expected < 1 for a discrete model")
    if model.time != "discrete" and model.offset is not None and np.any(model.offset):
        raise ModelError("offset: a constant drift is supported for discrete-time models only")
    n_s = len(model.state_rhs)
    if model.safety_rows_count is not None and not 0 <= model.safety_rows_count <= n_s:
        raise ModelError(f"safety_rows_count: got {model.safety_rows_count}, expected 0..{n_s}")


def _check_rows(kind: str, rows: np.ndarray, rhs: np.ndarray, names: tuple[str, ...]) -> None:
    for k, (row, b) in enumerate(zip(rows, rhs, strict=True)):
        if not np.any(row):
            raise ModelError(f"{kind} row {k} is all zeros")
        if not b > 0:
            raise ModelError(
                f"{kind} row {k} ({row_label(row, b, names)}) has rhs {b:g} <= 0: it excludes "
                "(or touches) the equilibrium e = 0; move s_star/a_star inside the constraints"
            )


def _check_bounded(rows: np.ndarray, rhs: np.ndarray, names: tuple[str, ...]) -> None:
    """The state rows must span R^n, else the ellipsoid is unbounded along their null space."""
    normed = rows / rhs[:, None]
    normed = normed / np.linalg.norm(normed, axis=1, keepdims=True)
    _, sv, vt = np.linalg.svd(normed)
    n = rows.shape[1]
    tol = max(normed.shape) * np.finfo(float).eps * (sv[0] if sv.size else 1.0) * 10
    rank = int(np.sum(sv > tol))
    if rank == n:
        return
    free = vt[rank:]
    parts = []
    for v in free:
        i = int(np.argmax(np.abs(v)))
        if abs(v[i]) > 0.999:
            parts.append(f"coordinate {names[i]!r}")
        else:
            terms = " + ".join(f"{v[j]:.3g}*{names[j]}" for j in np.flatnonzero(np.abs(v) > 1e-6))
            parts.append(f"direction ({terms})")
    raise ModelError(
        f"state rows have rank {rank} < n = {n}, so the envelope is unbounded along "
        f"{', '.join(parts)}; add a loose bound row for it (e.g. with lmi.model.box_rows)"
    )


def _check_controllable(A: np.ndarray, B: np.ndarray) -> None:
    """Rank of ``[B, AB, ..., A^(n-1) B]``; each column is normalised so powers of A don't swamp."""
    n = A.shape[0]
    blocks, blk = [], B
    for _ in range(n):
        norms = np.linalg.norm(blk, axis=0)
        blocks.append(blk / np.where(norms > 0, norms, 1.0))
        blk = A @ blk
    C = np.concatenate(blocks, axis=1)
    sv = np.linalg.svd(C, compute_uv=False)
    rank = int(np.sum(sv > 1e-9 * sv[0])) if sv[0] > 0 else 0
    if rank < n:
        raise ModelError(
            f"(A, B) is not controllable: the controllability matrix has rank {rank} < n = {n}"
        )


def check_model(model: LinearModel) -> None:
    """Raise :class:`ModelError` with a specific message unless ``model`` can be solved.

    Checks shapes and finiteness of every array, ``dt > 0``, ``shrink`` in (0, 1],
    ``decay_rate >= 0`` (``< 1`` if discrete), every rhs > 0 (the equilibrium is strictly
    inside), the state rows bound every direction, and ``(A, B)`` is controllable.
    """
    _check_shapes(model)
    _check_scalars(model)
    state_rows = np.asarray(model.state_rows, np.float64)
    state_rhs = np.asarray(model.state_rhs, np.float64)
    action_rows = np.asarray(model.action_rows, np.float64)
    action_rhs = np.asarray(model.action_rhs, np.float64)
    _check_rows("state", state_rows, state_rhs, model.state_names)
    _check_rows("action", action_rows, action_rhs, model.action_names)
    _check_bounded(state_rows, state_rhs, model.state_names)
    Ds, Du = default_scales(model)
    A = np.asarray(model.A, np.float64)
    B = np.asarray(model.B, np.float64)
    _check_controllable(A * Ds[None, :] / Ds[:, None], B * Du[None, :] / Ds[:, None])


# ---------------------------------------------------------------------------- scaling


def _box_half_extents(rows: np.ndarray) -> np.ndarray:
    """Half-extents of the bounding box of ``{x : |rows @ x| <= 1}`` (inf where unbounded)."""
    from scipy.optimize import linprog

    k = rows.shape[1]
    if rows.shape[0] == 0:
        return np.full(k, np.inf)
    A_ub = np.concatenate([rows, -rows])
    b_ub = np.ones(A_ub.shape[0])
    out = np.empty(k)
    for i in range(k):
        c = np.zeros(k)
        c[i] = -1.0
        res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * k, method="highs")
        out[i] = -res.fun if res.status == 0 else np.inf
    return out


def default_scales(model: LinearModel) -> tuple[np.ndarray, np.ndarray]:
    """``(state_scale (n,), action_scale (m,))`` used to condition the LMI.

    Unless the model gives them: for each coordinate, the half-extent of the bounding box of the
    symmetrised constraint polytope ``{x : |row_k @ x| <= rhs_k}`` (for box rows that is the bound
    itself; state rows are taken after ``shrink``). An action coordinate the action rows do not
    bound falls back to ``1 / max_k |row_k,i / rhs_k|`` if some row touches it, else 1.
    """
    rows = np.asarray(model.state_rows, np.float64)
    rhs = np.asarray(model.state_rhs, np.float64) * model.shrink
    if model.state_scale is not None:
        ds = np.asarray(model.state_scale, np.float64)
    else:
        ds = _box_half_extents(rows / rhs[:, None])
    if model.action_scale is not None:
        du = np.asarray(model.action_scale, np.float64)
    else:
        arows = np.asarray(model.action_rows, np.float64)
        normed = arows / np.asarray(model.action_rhs, np.float64)[:, None]
        du = _box_half_extents(normed)
        colmax = np.max(np.abs(normed), axis=0, initial=0.0)
        fallback = np.where(colmax > 0, 1.0 / np.where(colmax > 0, colmax, 1.0), 1.0)
        du = np.where(np.isfinite(du) & (du > 0), du, fallback)
    if not np.all(np.isfinite(ds) & (ds > 0)):
        raise ModelError(f"state_scale: could not derive a finite scale from the rows ({ds})")
    return ds, du


# ---------------------------------------------------------------------------- solve


def _pick_solver(solver: str) -> tuple[str, list[str]]:
    import cvxpy as cp

    installed = list(cp.installed_solvers())
    solver = solver.upper()
    if solver in installed:
        return solver, installed
    if solver == "CLARABEL" and "SCS" in installed:
        return "SCS", installed
    raise SolverUnavailableError(
        f"solver {solver!r} is not installed; installed solvers: {', '.join(installed)}"
    )


def _lmi_problem(systems, state_a, action_b, time, decay_rate, lyap_margin, dt, offset_lambda=None):
    """cvxpy problem in scaled coordinates: one Lyapunov LMI per ``(A, B, offset)`` of
    ``systems`` (the nominal model, then any vertices of an uncertain range) on the shared
    ``Q``, ``R``, and for a system with a drift ``offset`` its invariance LMI at the multiplier
    ``offset_lambda`` (:func:`_drift_constraint`); returns ``(problem, Q, R)``."""
    import cvxpy as cp

    n, m = systems[0][1].shape
    Q = cp.Variable((n, n), symmetric=True, name="Q")
    R = cp.Variable((m, n), name="R")
    cons = [
        _lyapunov_constraint(A, B, Q, R, time, decay_rate, lyap_margin, dt) for A, B, _ in systems
    ]
    cons += [
        _drift_constraint(A, B, w, Q, R, offset_lambda) for A, B, w in systems if w is not None
    ]
    for a in state_a:
        cons.append(a @ Q @ a <= 1)
    for b in action_b:
        bR = b[None, :] @ R
        M = cp.bmat([[np.ones((1, 1)), bR], [bR.T, Q]])
        cons.append(0.5 * (M + M.T) >> 0)
    return cp.Problem(cp.Maximize(cp.log_det(Q)), cons), Q, R


def _drift_constraint(A, B, w, Q, R, lam):
    """``{e'Q^-1 e <= 1}`` invariant under ``e+ = (A + B K) e + w`` (discrete): by the S-lemma
    with multiplier ``lam``, ``[[lam Q, 0, Y'], [0, 1 - lam, w'], [Y, w, Q]] >= 0``,
    ``Y = A Q + B R`` (affine in ``(A, B, w)``, so it holds between the vertices too)."""
    import cvxpy as cp

    n = Q.shape[0]
    Y = A @ Q + B @ R
    col = w.reshape(n, 1)
    M = cp.bmat(
        [
            [lam * Q, np.zeros((n, 1)), Y.T],
            [np.zeros((1, n)), np.full((1, 1), 1.0 - lam), col.T],
            [Y, col, Q],
        ]
    )
    return 0.5 * (M + M.T) >> 0


def _lyapunov_constraint(A, B, Q, R, time, decay_rate, lyap_margin, dt):
    """The decrease condition of ``V = e'Q^-1 e`` under ``u = R Q^-1 e`` for one ``(A, B)``."""
    import cvxpy as cp

    if time == "continuous":
        # The strictness margin is an extra decay rate lyap_margin / dt (V loses a fraction
        # >= 2 lyap_margin per control period): -eps Q, unlike -eps I, is invariant under the
        # scaling, so loose bounds (tiny Q entries in scaled units) are not penalised.
        rate = decay_rate + lyap_margin / dt
        L = A @ Q + B @ R + rate * Q  # L + L' = AQ + QA' + BR + R'B' + 2 rate Q
        return L + L.T << 0
    Y = A @ Q + B @ R
    M = cp.bmat([[(1 - decay_rate - lyap_margin) * Q, Y.T], [Y, Q]])
    return 0.5 * (M + M.T) >> 0


def _status_error(status: str | None, task: str) -> SolveError | None:
    """The error a non-optimal solver status maps to (``None`` for optimal / optimal_inaccurate)."""
    if status in ("optimal", "optimal_inaccurate"):
        return None
    if status and ("infeasible" in status or "unbounded" in status):
        return InfeasibleError(
            f"the envelope LMI for {task!r} has no solution (solver status {status!r}); "
            "check the constraints, the action limits and decay_rate"
        )
    return SolveError(f"solver returned status {status!r} for {task!r}")


def accept_solution(status: str, envelope: Envelope, model: LinearModel, tol: float = 1e-6) -> dict:
    """Apply the status policy; return the verification margins or raise.

    ``optimal``: must pass :func:`lmi.verify.verify` at ``tol``. ``optimal_inaccurate``: accepted
    only if it passes with margin, i.e. at tolerance 0 (no row exceeded at all, Lyapunov
    inequality strict). Infeasible/unbounded: :class:`InfeasibleError`; anything else:
    :class:`SolveError`.
    """
    err = _status_error(status, model.name)
    if err is not None:
        raise err
    if status == "optimal":
        return verify(envelope, model, tol=tol)
    try:
        return verify(envelope, model, tol=0.0)
    except VerificationError as exc:
        raise VerificationError(
            f"solver status 'optimal_inaccurate' and the independent check failed: {exc}"
        ) from exc


def solve(
    model: LinearModel,
    solver: str = "CLARABEL",
    lyap_margin: float = 1e-6,
    tol: float = 1e-6,
    solver_options: dict | None = None,
    verbose: bool = False,
    vertices: Sequence[LinearModel] = (),
    offset_lambda: float | None = None,
) -> tuple[Envelope, dict]:
    """Solve the envelope LMI for ``model`` (A (n, n), B (n, m)) and verify it independently.

    ``vertices``: models of the same task at the corners of an uncertain parameter range
    (``lmi.robust.vertex_models``); the envelope then satisfies the decrease condition of every
    one of them as well as the nominal's (a robust, polytopic envelope; the rows are the
    nominal's) and is verified at each. ``solver``: "CLARABEL" (default; falls back to SCS only
    when Clarabel is not installed) or "SCS" (run with ``SCS_OPTIONS`` unless ``solver_options``
    overrides them). Returns the :class:`Envelope` and a JSON-able report. Raises
    :class:`ModelError`, :class:`SolverUnavailableError`, :class:`InfeasibleError`,
    :class:`SolveError` or :class:`lmi.verify.VerificationError`.

    A vertex with a drift (``offset``: its equilibrium input is not ``a_star``) adds the
    invariance LMI of :func:`_drift_constraint` at the S-lemma multiplier ``offset_lambda``;
    left ``None``, each of ``OFFSET_LAMBDAS`` is tried and the largest verified envelope kept
    (the report's ``offset_lambda``).
    """
    check_model(model)
    for index, vertex in enumerate(vertices):
        check_vertex(model, vertex, index)
    options = SolveOptions(solver, lyap_margin, tol, solver_options, verbose)
    drifts = any(drift_of(m) is not None for m in (model, *vertices))
    if drifts and offset_lambda is None:
        return _best_multiplier(model, vertices, options)
    diagnose = lambda: _vertex_diagnosis(model, vertices, solver, lyap_margin)  # noqa: E731
    return _solve_fixed(model, vertices, options, offset_lambda, diagnose)


class SolveOptions(NamedTuple):
    """How :func:`solve` runs: the solver's name, the strictness margin, the check's tolerance,
    extra solver options and verbosity."""

    solver: str
    lyap_margin: float
    tol: float
    solver_options: dict | None
    verbose: bool


def _solve_fixed(model, vertices, options: SolveOptions, offset_lambda, diagnose):
    """:func:`solve` at one drift multiplier ``offset_lambda`` (unused without drifts);
    ``diagnose()`` is the message of an infeasible robust LMI."""
    used, _ = _pick_solver(options.solver)
    ds, du = default_scales(model)
    state_a, action_b = _scaled_rows(model, ds, du)
    systems = [_scaled_system(m, ds, du) for m in (model, *vertices)]
    problem, Qv, Rv = _lmi_problem(
        systems,
        state_a,
        action_b,
        model.time,
        model.decay_rate,
        options.lyap_margin,
        model.dt,
        offset_lambda,
    )
    opts = dict(SCS_OPTIONS) if used == "SCS" else {}
    opts.update(options.solver_options or {})
    wall = _run_solver(problem, used, model.name, options.verbose, opts)
    status = problem.status
    if Qv.value is None or Rv.value is None:
        raise _no_solution_error(status, model.name, used, vertices, diagnose)
    envelope = _envelope_from(model, Qv.value, Rv.value, ds, du)
    try:
        margins = accept_solution(status, envelope, model, options.tol)
    except VerificationError as error:
        if not vertices:
            raise
        # An inaccurate answer that fails the check: the shared LMI is (near) infeasible.
        raise InfeasibleError(diagnose()) from error
    scales = (ds, du)
    report = _solve_report(
        problem, envelope, margins, used, wall, scales, options.lyap_margin, model
    )
    if vertices:
        report["vertices"] = [
            verify_at_vertex(envelope, v, i, options.tol) for i, v in enumerate(vertices)
        ]
    if offset_lambda is not None:
        report["offset_lambda"] = float(offset_lambda)
    return envelope, report


# S-lemma multipliers tried for a drift's invariance LMI (V(e+) <= lam V(e) + (1 - lam) on the
# envelope): close to 1 because the safe loop's slowest modes decay by < 1 % a control step.
OFFSET_LAMBDAS = (0.98, 0.99, 0.995, 0.998)


def _best_multiplier(model, vertices, options: SolveOptions) -> tuple[Envelope, dict]:
    """:func:`_solve_fixed` at each multiplier of ``OFFSET_LAMBDAS``; the verified envelope of
    largest ``log det Q``, or an ``InfeasibleError`` naming the vertex that breaks the range."""
    _pick_solver(options.solver)  # an uninstalled solver is its own error, not infeasibility
    best = None
    for lam in OFFSET_LAMBDAS:
        try:
            found = _solve_fixed(model, vertices, options, lam, lambda: "infeasible")
        except (SolveError, VerificationError):  # infeasible, or numerically so, at this lam
            continue
        if best is None or found[1]["objective_log_det_Q"] > best[1]["objective_log_det_Q"]:
            best = found
    if best is None:
        why = _vertex_diagnosis(model, vertices, options.solver, options.lyap_margin)
        raise InfeasibleError(f"{why} (drift multipliers tried: {OFFSET_LAMBDAS})")
    return best


def _solve_report(problem, envelope, margins, used, wall, scales, lyap_margin, model) -> dict:
    """The JSON-able report of a verified solve: the solver's own time where it gives one,
    else the wall time around it (``wall``)."""
    stats = problem.solver_stats
    solve_time = stats.solve_time if stats is not None and stats.solve_time else wall
    return build_report(
        envelope,
        margins,
        solver=used,
        status=problem.status,
        solve_time_s=float(solve_time),
        objective=float(np.linalg.slogdet(envelope.Q)[1]),
        scales=scales,
        lyap_margin=lyap_margin,
        notes=model.notes,
    )


def _no_solution_error(status, task: str, used: str, vertices, diagnose) -> SolveError:
    """The error for a solve that returned no (Q, R): the status's, with the vertices' diagnosis
    (``diagnose()``) for an infeasible robust LMI."""
    error = _status_error(status, task) or SolveError(
        f"{used} returned status {status!r} but no solution"
    )
    if vertices and isinstance(error, InfeasibleError):
        return InfeasibleError(diagnose())
    return error


def _scaled_system(model: LinearModel, ds: np.ndarray, du: np.ndarray) -> tuple:
    """``(A_hat, B_hat, offset_hat)`` of ``model`` in the scaled coordinates
    ``e = Ds e_hat, u = Du u_hat`` (``offset_hat`` is ``None`` when the model has no drift)."""
    A = np.asarray(model.A, np.float64)
    B = np.asarray(model.B, np.float64)
    w = drift_of(model)
    return (
        A * ds[None, :] / ds[:, None],
        B * du[None, :] / ds[:, None],
        None if w is None else w / ds,
    )


def drift_of(model: LinearModel) -> np.ndarray | None:
    """The model's ``offset`` (n,) as float64, or ``None`` when it has none (or all zeros)."""
    if model.offset is None or not np.any(np.asarray(model.offset)):
        return None
    return np.asarray(model.offset, np.float64)


def _scaled_rows(model: LinearModel, ds: np.ndarray, du: np.ndarray) -> tuple:
    """The state rows tightened by ``shrink`` and the action rows, scaled, each with rhs 1."""
    state_rhs = np.asarray(model.state_rhs, np.float64)
    action_rhs = np.asarray(model.action_rhs, np.float64)
    state_a = np.asarray(model.state_rows, np.float64) * ds[None, :]
    action_b = np.asarray(model.action_rows, np.float64) * du[None, :]
    return state_a / (model.shrink * state_rhs[:, None]), action_b / action_rhs[:, None]


def _run_solver(problem, used: str, task: str, verbose: bool, opts: dict) -> float:
    """Solve ``problem`` with ``used``; the wall time in seconds, or a ``SolveError``."""
    import cvxpy as cp

    t0 = _time.perf_counter()
    try:
        problem.solve(solver=used, verbose=verbose, **opts)
    except cp.error.SolverError as exc:
        raise SolveError(
            f"{used} failed on {task!r} ({exc}); the LMI may be numerically infeasible "
            "(decay_rate too large for the action limits, bound rows far looser than the "
            "envelope) or badly scaled (pass state_scale/action_scale)"
        ) from exc
    return _time.perf_counter() - t0


def _envelope_from(model: LinearModel, Q_value, R_value, ds, du) -> Envelope:
    """The :class:`Envelope` of the scaled solution ``(Q_hat, R_hat)``, in model units."""
    Q_hat = 0.5 * (Q_value + Q_value.T)
    P_hat = symmetric_inverse(Q_hat)
    K_hat = R_value @ P_hat
    P = P_hat / ds[:, None] / ds[None, :]
    state_rhs = np.asarray(model.state_rhs, np.float64)
    return Envelope(
        task=model.name,
        P=0.5 * (P + P.T),
        K=du[:, None] * K_hat / ds[None, :],
        s_star=np.asarray(model.s_star, np.float64),
        a_star=np.asarray(model.a_star, np.float64),
        state_rows=np.asarray(model.state_rows, np.float64),
        state_rhs=state_rhs,
        action_rows=np.asarray(model.action_rows, np.float64),
        action_rhs=np.asarray(model.action_rhs, np.float64),
        dt=float(model.dt),
        time=model.time,
        shrink=float(model.shrink),
        decay_rate=float(model.decay_rate),
        safety_rows_count=int(
            model.safety_rows_count if model.safety_rows_count is not None else len(state_rhs)
        ),
        state_names=tuple(model.state_names),
        action_names=tuple(model.action_names),
        A=np.asarray(model.A, np.float64),
        B=np.asarray(model.B, np.float64),
    )


def check_vertex(nominal: LinearModel, vertex: LinearModel, index: int) -> None:
    """A vertex must be the nominal task with other (A, B) of the same shapes: same rows,
    equilibrium, time base and control period. One-line ``ModelError`` naming what differs."""
    check_model(vertex)
    for name in ("A", "B", "state_rows", "state_rhs", "action_rows", "action_rhs", "s_star"):
        theirs, ours = np.asarray(getattr(vertex, name)), np.asarray(getattr(nominal, name))
        if theirs.shape != ours.shape:
            raise ModelError(f"vertex {index}: {name} has shape {theirs.shape}, not {ours.shape}")
        if name not in ("A", "B") and not np.array_equal(theirs, ours):
            raise ModelError(f"vertex {index}: {name} differs from the nominal model's")
    if (vertex.time, vertex.dt) != (nominal.time, nominal.dt):
        raise ModelError(f"vertex {index}: time base {vertex.time}/{vertex.dt} differs")


def verify_at_vertex(envelope: Envelope, vertex: LinearModel, index: int, tol: float) -> dict:
    """:func:`lmi.verify.verify` of ``envelope`` under the vertex's ``(A, B)``: its margins,
    with the vertex's notes (its parameters), or a ``VerificationError`` naming the vertex."""
    try:
        margins = verify(envelope, vertex, tol=tol)
    except VerificationError as exc:
        raise VerificationError(f"vertex {index} ({vertex.notes or 'no notes'}): {exc}") from exc
    entry = {"vertex": index, "notes": vertex.notes, "lyapunov_rate": margins["lyapunov_rate"]}
    if "offset_margin" in margins:
        entry["offset_margin"] = margins["offset_margin"]
    return entry


def _vertex_diagnosis(nominal, vertices, solver: str, lyap_margin: float) -> str:
    """Why a robust LMI is infeasible: the vertices that have no envelope even alone, or that
    each has one but no (P, K) serves them all."""
    alone = []
    for index, vertex in enumerate(vertices):
        try:
            solve(vertex, solver=solver, lyap_margin=lyap_margin)
        except (InfeasibleError, VerificationError):
            alone.append(f"{index} ({vertex.notes or 'no notes'})")
    if alone:
        return f"no robust envelope for {nominal.name!r}: vertex {', '.join(alone)} has none alone"
    return (
        f"no robust envelope for {nominal.name!r}: each of the {len(vertices)} vertices has an "
        "envelope alone, but no one (P, K) serves them all; narrow the range"
    )


def _orient(vecs: np.ndarray) -> np.ndarray:
    """Flip each column so its largest-magnitude entry is positive (stable, diffable reports)."""
    idx = np.argmax(np.abs(vecs), axis=0)
    signs = np.sign(vecs[idx, np.arange(vecs.shape[1])])
    return vecs * np.where(signs == 0, 1.0, signs)


def _floats(x) -> list:
    return np.asarray(x, np.float64).tolist()


def build_report(
    envelope: Envelope,
    margins: dict,
    *,
    solver: str,
    status: str,
    solve_time_s: float,
    objective: float,
    scales: tuple[np.ndarray, np.ndarray],
    lyap_margin: float,
    notes: str = "",
) -> dict:
    """JSON-able summary of a solved envelope. No timestamps: a re-solve diffs cleanly."""
    Q = envelope.Q
    q_eigs, q_vecs = np.linalg.eigh(Q)
    order = np.argsort(q_eigs)[::-1]
    q_eigs, q_vecs = q_eigs[order], _orient(q_vecs[:, order])
    A_cl = envelope.A + envelope.B @ envelope.K
    cl = np.linalg.eigvals(A_cl)
    cl = cl[np.lexsort((cl.imag, cl.real))]
    names, anames = envelope.state_names, envelope.action_names
    k_q_k = np.einsum("in,nm,im->i", envelope.K, Q, envelope.K)
    rows = [
        row_label(r, b, names) for r, b in zip(envelope.state_rows, envelope.state_rhs, strict=True)
    ]
    return {
        "task": envelope.task,
        "solver": solver,
        "status": status,
        "solve_time_s": solve_time_s,
        "objective_log_det_Q": objective,
        "time": envelope.time,
        "dt": envelope.dt,
        "shrink": envelope.shrink,
        "decay_rate": envelope.decay_rate,
        "lyap_margin": lyap_margin,
        "state_names": list(names),
        "action_names": list(anames),
        "state_scale": _floats(scales[0]),
        "action_scale": _floats(scales[1]),
        "safety_rows": rows[: envelope.safety_rows_count],
        "bound_rows": rows[envelope.safety_rows_count :],
        "action_rows": [
            row_label(r, b, anames)
            for r, b in zip(envelope.action_rows, envelope.action_rhs, strict=True)
        ],
        "K": _floats(envelope.K),
        "P": _floats(envelope.P),
        "s_star": _floats(envelope.s_star),
        "a_star": _floats(envelope.a_star),
        "verification": margins,
        "closed_loop_eigenvalues": {"real": _floats(cl.real), "imag": _floats(cl.imag)},
        "semi_axes": _floats(np.sqrt(q_eigs)),
        "semi_axis_directions": _floats(q_vecs.T),
        "half_extent": dict(zip(names, _floats(np.sqrt(np.diag(Q))), strict=True)),
        "max_abs_action": dict(
            zip(anames, _floats(np.sqrt(k_q_k) + np.abs(envelope.a_star)), strict=True)
        ),
        "notes": notes,
    }
