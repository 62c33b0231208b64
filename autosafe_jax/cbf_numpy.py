"""The CBF safety filter of ``autosafe_jax.cbf`` in plain numpy (float64), for devices without JAX.

This module imports numpy only (not jax, qpax or scipy, and nothing from ``autosafe_jax.cbf``,
which imports jax). ``cbf_filter_numpy`` has the shapes and meaning of ``cbf.cbf_filter``: each
learned action ``a_theta`` is replaced by the solution of

    min_a 0.5 ||a - a_theta||^2 + rho * sum_i max(0, G_i a - r_i)   s.t.  low <= a <= high,

with ``r = r0 + R e``, and a step is flagged infeasible when the returned action violates a row by
more than ``INFEASIBLE_TOL``. The solution is unique (the objective is 1-strongly convex).

- One action dimension (``filter_1d_numpy``): the exact closed form of ``cbf.filter_1d``. The
  objective is piecewise quadratic with breakpoints ``r_i / G_i``; on each piece it is
  ``0.5 (a - a_theta)^2 + slope * a + const``, minimised at ``clip(a_theta - slope)`` within the
  piece, and the piece with the lowest objective wins. Vectorised over the batch.
- More dimensions (``solve_penalised``): where ``clip(a_theta)`` satisfies every row it is the
  answer (it minimises both terms) and is returned as is. Elsewhere a primal-dual interior point
  (Mehrotra predictor-corrector) runs on the slack form (``cbf.filter_qp`` runs the same one in
  float32, scaled, for a fixed count): variables ``(a, t)``, ``min 0.5||a - a_theta||^2 + rho
  1't`` s.t. ``G a - t <= r``, ``t >= 0``, ``low <= a <= high``. The slacks ``t`` enter
  the Newton system through a diagonal block, which is eliminated, so each step solves one
  ``m x m`` positive definite system per batch element (batched ``np.linalg.solve``). The
  multipliers of ``G a - t <= r`` are the dual variables ``y in [0, rho]^p``. Where Mehrotra's
  corrected step does not lower the complementarity (it can cycle), a plain centred Newton step
  is taken. The iteration stops when the primal and dual residuals and the duality gap are small
  (``IPM_TOL``, relative); converged batch elements are frozen.
  Then each element is polished: the interior point's active sets (``lam > s``: rows on their
  kink, rows violated, bounds hit) define a face; its minimiser (the unconstrained step
  projected onto the kink equalities) and its multipliers (the interior point's estimate made
  exactly stationary by a least-norm correction) replace the interior point's answer only when
  they satisfy the problem's optimality conditions to ``POLISH_TOL``, so the answer is optimal
  to about that, degenerate faces included (more kink rows and bounds than action dimensions,
  repeated rows). Otherwise the interior point's answer is kept (typically within 1e-8 of the
  optimum, ~1e-6 on degenerate faces). A non-finite result falls back to ``clip(a_theta)`` as
  in ``cbf.filter_qp``.
"""

from __future__ import annotations

import numpy as np

# Both must equal autosafe_jax.cbf.PENALTY and autosafe_jax.cbf.INFEASIBLE_TOL (tests check it).
PENALTY = 1e2  # rho: weight of each unit of CBF-row violation
INFEASIBLE_TOL = 1e-3  # a row violated by more than this (in row units) -> infeasible step
IPM_TOL = 1e-12  # relative duality gap at which the interior point stops
IPM_RESIDUAL_TOL = 1e-9  # relative primal and dual residuals it also needs
IPM_STALL_GAP = 1e-14  # relative gap below which it stops whatever the residuals (round-off)
IPM_MAX_ITER = 100  # interior-point iterations at most (about 10 to 25 are typical)
POLISH_TOL = 1e-10  # relative KKT tolerance at which the polished active-set solution is kept
STEP_FRACTION = 0.99  # fraction of the step to the boundary of the positive orthant
BACKTRACKS = 30  # step halvings tried before an element is declared stuck
MIN_STEP = 1e-3  # a corrected step shorter than this is replaced by the plain Newton step
CENTRING = 0.5  # centring parameter sigma of that plain step


def filter_1d_numpy(
    a_theta: np.ndarray,
    G: np.ndarray,
    r: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    penalty: float = PENALTY,
) -> np.ndarray:
    """Exact solution of the penalised filter for one action dimension, batched.

    a_theta (B, 1), G (p, 1), r (B, p), low/high (1,) -> a (B, 1), float64.
    """
    g, x = G[:, 0], a_theta[:, 0]
    lo, hi = float(low[0]), float(high[0])
    safe_g = np.where(g == 0.0, 1.0, g)
    breaks = np.where(g == 0.0, lo, np.clip(r / safe_g, lo, hi))  # (B, p)
    ends = np.full((len(x), 1), lo), np.full((len(x), 1), hi)
    points = np.sort(np.concatenate([ends[0], breaks, ends[1]], axis=1), axis=1)
    left, right = points[:, :-1], points[:, 1:]  # (B, pieces)
    mid = 0.5 * (left + right)
    active = g * mid[..., None] - r[:, None, :] > 0.0  # (B, pieces, p)
    slope = penalty * np.sum(np.where(active, g, 0.0), axis=-1)
    candidates = np.clip(x[:, None] - slope, left, right)
    excess = np.maximum(g * candidates[..., None] - r[:, None, :], 0.0)
    values = 0.5 * (candidates - x[:, None]) ** 2 + penalty * np.sum(excess, axis=-1)
    best = np.argmin(values, axis=1)
    return np.take_along_axis(candidates, best[:, None], axis=1)


def _rows(a: np.ndarray, t: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``C (a, t)`` for the stacked inequalities ``[G a - t, -t, a, -a] <= [r, 0, high, -low]``."""
    return np.concatenate([a @ G.T - t, -t, a, -a], axis=1)


def _rows_transpose(v: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``C' v`` split into its ``a`` part (B, m) and its ``t`` part (B, p)."""
    p, m = G.shape
    v1, v2, v3, v4 = np.split(v, [p, 2 * p, 2 * p + m], axis=1)
    return v1 @ G + v3 - v4, -v1 - v2


def _residuals(state, x, G, d, penalty):
    """Dual residuals (a part, t part) and primal residual of the KKT conditions."""
    a, t, s, lam = state
    dual_a, dual_t = _rows_transpose(lam, G)
    return a - x + dual_a, penalty + dual_t, _rows(a, t, G) + s - d


def _direction(state, G, residuals, rc):
    """Newton direction ``(da, dt, ds, dlam)`` with complementarity residual ``rc`` (B, N).

    The ``t`` block of ``Q + C' W C`` is diagonal (``w1 + w2``) and is eliminated, leaving
    ``(I + diag(w3 + w4) + G' diag(w1 w2 / (w1 + w2)) G) da = rhs`` per batch element.
    """
    a, t, s, lam = state
    rd_a, rd_t, rp = residuals
    p, m = G.shape
    w = lam / s
    v = (lam * rp - rc) / s
    va, vt = _rows_transpose(v, G)
    b_a, b_t = -(rd_a + va), -(rd_t + vt)
    w1, w2, w3, w4 = np.split(w, [p, 2 * p, 2 * p + m], axis=1)
    share = w1 / (w1 + w2)
    K = (G.T * (share * w2)[:, None, :]) @ G
    K[:, np.arange(m), np.arange(m)] += 1.0 + w3 + w4
    rhs = b_a + (share * b_t) @ G
    da = _solve_each(K, rhs)
    dt = (b_t + w1 * (da @ G.T)) / (w1 + w2)
    dlam = w * _rows(da, dt, G) + v
    ds = -(rc + s * dlam) / lam
    return da, dt, ds, dlam


def _solve_each(K: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``K x = rhs`` for K (B, m, m) and rhs (B, m); NaN for an element whose system is not
    finite or is singular in floating point (it stops that element's iteration)."""
    bad = ~np.all(np.isfinite(K), axis=(1, 2)) | ~np.all(np.isfinite(rhs), axis=1)
    K[bad], rhs[bad] = np.eye(K.shape[-1]), np.nan
    try:
        return np.linalg.solve(K, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:  # K >= I in exact arithmetic; round-off at a tiny gap
        out = np.full_like(rhs, np.nan)
        for i in range(len(K)):
            try:
                out[i] = np.linalg.solve(K[i], rhs[i])
            except np.linalg.LinAlgError:
                pass
        return out


def _step_to_boundary(s, ds, lam, dlam):
    """Largest step in [0, 1] (per batch element) that keeps ``s`` and ``lam`` nonnegative."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio_s = np.where(ds < 0.0, -s / ds, np.inf)
        ratio_lam = np.where(dlam < 0.0, -lam / dlam, np.inf)
    return np.minimum(1.0, np.minimum(ratio_s.min(axis=1), ratio_lam.min(axis=1)))


def _converged(state, x, d, residuals, penalty, tol):
    """Per element: the duality gap below ``tol`` and the primal and dual residuals below
    ``IPM_RESIDUAL_TOL`` (relative to the data), or the gap down to round-off."""
    a, t, s, lam = state
    rd_a, rd_t, rp = residuals
    objective = 0.5 * np.sum((a - x) ** 2, axis=1) + penalty * np.sum(t, axis=1)
    gap = np.sum(s * lam, axis=1) / (1.0 + np.abs(objective))
    primal = np.max(np.abs(rp), axis=1) / (1.0 + np.max(np.abs(d), axis=1))
    dual_size = np.maximum(np.max(np.abs(rd_a), axis=1), np.max(np.abs(rd_t), axis=1, initial=0.0))
    dual = dual_size / (1.0 + penalty + np.max(np.abs(x), axis=1))
    small = (primal <= IPM_RESIDUAL_TOL) & (dual <= IPM_RESIDUAL_TOL)
    return (small & (gap <= tol)) | (gap <= IPM_STALL_GAP)


def _damped_step(s, lam, step, mu):
    """Step length per element: ``STEP_FRACTION`` of the way to the boundary, halved until the
    mean complementarity ``mu`` drops by at least 1% of the step (0 if no halving does)."""
    ds, dlam = step[2][:, None], step[3][:, None]
    alphas = STEP_FRACTION * _step_to_boundary(s, step[2], lam, step[3])[:, None]
    alphas = alphas * 0.5 ** np.arange(BACKTRACKS)  # (B, K)
    products = (s[:, None] + alphas[..., None] * ds) * (lam[:, None] + alphas[..., None] * dlam)
    ok = np.mean(products, axis=-1) <= (1.0 - 0.01 * alphas) * mu
    first = np.argmax(ok, axis=1)
    return np.where(ok.any(axis=1), alphas[np.arange(len(s)), first], 0.0)


def _mehrotra_step(state, x, G, d, penalty, tol):
    """One predictor-corrector step on a sub-batch -> (new state, finished flags (B,)).

    Mehrotra's corrector can raise ``mu`` (and cycle); where its damped step makes no progress,
    the plain Newton step towards ``CENTRING * mu`` is taken instead: to first order it lowers
    ``mu`` by ``(1 - CENTRING) mu alpha``, so a short enough step always makes progress.
    """
    a, t, s, lam = state
    residuals = _residuals(state, x, G, d, penalty)
    done = _converged(state, x, d, residuals, penalty, tol)
    mu = np.mean(s * lam, axis=1, keepdims=True)
    _, _, ds, dlam = _direction(state, G, residuals, s * lam)
    alpha = _step_to_boundary(s, ds, lam, dlam)[:, None]
    mu_aff = np.mean((s + alpha * ds) * (lam + alpha * dlam), axis=1, keepdims=True)
    sigma = np.minimum((mu_aff / mu) ** 3, 1.0)
    step = _direction(state, G, residuals, s * lam + ds * dlam - sigma * mu)
    alpha = _damped_step(s, lam, step, mu)
    retry = alpha < MIN_STEP
    if np.any(retry & ~done):
        plain = _direction(state, G, residuals, s * lam - CENTRING * mu)
        step = tuple(np.where(retry[:, None], z_p, z) for z_p, z in zip(plain, step, strict=True))
        alpha = np.where(retry, _damped_step(s, lam, plain, mu), alpha)
    finite = np.all([np.all(np.isfinite(z), axis=1) for z in step], axis=0) & np.isfinite(alpha)
    stuck = ~finite | (alpha <= 0.0)
    move = (~(done | stuck))[:, None]  # where(), not alpha = 0: a stuck step may hold NaN
    new = tuple(
        np.where(move, z + alpha[:, None] * dz, z) for z, dz in zip(state, step, strict=True)
    )
    return new, done | stuck


def _start(x, G, r, low, high, penalty):
    """Interior starting point: box midpoint, slacks one above the rows' excess, ``y = rho/2``."""
    batch, (p, m) = len(x), G.shape
    a = np.broadcast_to(0.5 * (low + high), (batch, m)).copy()
    t = np.maximum(a @ G.T - r, 0.0) + 1.0
    box = np.broadcast_to(np.concatenate([high, -low]), (batch, 2 * m))
    d = np.concatenate([r, np.zeros((batch, p)), box], axis=1)  # right-hand sides of C z <= d
    s = np.maximum(d - _rows(a, t, G), 1.0)
    lam = np.concatenate([np.full((batch, 2 * p), 0.5 * penalty), np.ones((batch, 2 * m))], 1)
    return (a, t, s, lam), d


def _interior_point(x, G, r, low, high, penalty, tol, max_iter):
    """Mehrotra iterations on the whole batch, freezing converged elements -> (a, t, s, lam)."""
    state, d = _start(x, G, r, low, high, penalty)
    done = np.zeros(len(x), bool)
    for _ in range(max_iter):
        todo = np.flatnonzero(~done)
        if todo.size == 0:
            break
        sub = tuple(z[todo] for z in state)
        with np.errstate(all="ignore"):
            new, finished = _mehrotra_step(sub, x[todo], G, d[todo], penalty, tol)
        for z, z_new in zip(state, new, strict=True):
            z[todo] = z_new
        done[todo] = finished
    return state


def _polish(x, G, r, low, high, penalty, s, lam):
    """Exact solution on the face the interior point points to (one element) -> (a, y) or None.

    The face (``lam > s``): rows whose ``G a - t <= r`` and ``t >= 0`` are both active sit on
    their kink (``G_i a = r_i``, ``0 <= y_i <= rho``), rows with only the first are violated
    (``y_i = rho``), the others satisfied (``y_i = 0``); active bounds fix ``a_j``. The answer
    is kept only where ``_kkt_holds``, so a wrong face costs nothing but the try.
    """
    p, m = G.shape
    row_on, zero_on, at_hi, at_lo = np.split(lam > s, [p, 2 * p, 2 * p + m])
    if np.any(at_hi & at_lo & (low < high)):
        return None  # both bounds of an interval cannot be active
    sets = (row_on & zero_on, row_on & ~zero_on, at_hi, at_lo)
    a = _face_action(x, G, r, low, high, penalty, sets)
    estimate = (lam[:p], lam[2 * p : 2 * p + m], lam[2 * p + m :])
    y, bounds = _face_multipliers(x, G, penalty, a, sets, estimate)
    return (a, y) if _kkt_holds(x, G, r, low, high, penalty, a, y, bounds, sets) else None


def _face_action(x, G, r, low, high, penalty, sets):
    """The minimiser on the face: active bounds fixed, and the unconstrained step of the free
    coordinates projected onto the kink rows' equalities (least squares: repeated or more
    kink rows than free coordinates are fine)."""
    kink, violated, at_hi, at_lo = sets
    free = ~(at_hi | at_lo)
    a = np.where(at_hi, high, low)
    step = x - penalty * G[violated].sum(axis=0)
    a[free] = step[free]
    if np.any(kink) and np.any(free):
        rows = G[kink][:, free]
        target = r[kink] - G[kink][:, ~free] @ a[~free]
        a[free] -= np.linalg.lstsq(rows, rows @ step[free] - target, rcond=None)[0]
    return a


def _face_multipliers(x, G, penalty, a, sets, estimate):
    """Multipliers of the kink rows and active bounds for which the gradient vanishes at ``a``:
    the interior point's estimate plus the least-norm correction that makes it vanish exactly
    (on a degenerate face the estimate picks a point inside the set of valid multipliers).

    Returns y (p,) and the bound multipliers (upper ones, then lower ones; >= 0 when valid).
    """
    kink, violated, at_hi, at_lo = sets
    eye = np.eye(G.shape[1])
    M = np.concatenate([G[kink].T, eye[:, at_hi], -eye[:, at_lo]], axis=1)
    z = np.concatenate([estimate[0][kink], estimate[1][at_hi], estimate[2][at_lo]])
    gap = x - penalty * G[violated].sum(axis=0) - a - M @ z
    if z.size:
        z = z + np.linalg.lstsq(M, gap, rcond=None)[0]
    y = np.where(violated, penalty, 0.0)
    y[kink] = z[: int(kink.sum())]
    return y, z[int(kink.sum()) :]


def _kkt_holds(x, G, r, low, high, penalty, a, y, bounds, sets, tol=POLISH_TOL):
    """The penalised problem's optimality conditions at ``(a, y, bounds)`` to ``tol`` (relative):
    rows on the side their role says, kink multipliers in [0, rho], bound multipliers >= 0, the
    action in the box and the gradient of the Lagrangian zero."""
    kink, violated, at_hi, at_lo = sets
    excess, grad = G @ a - r, a - x + G.T @ y
    n_hi = int(at_hi.sum())
    grad[at_hi] += bounds[:n_hi]
    grad[at_lo] -= bounds[n_hi:]
    size_g = np.max(np.abs(G), initial=0.0)
    row_tol = tol * (1.0 + np.max(np.abs(r), initial=0.0) + size_g * np.sum(np.abs(a)))
    grad_tol = tol * (1.0 + np.max(np.abs(x)) + penalty * size_g)
    box_tol = tol * (1.0 + np.max(np.abs(low)) + np.max(np.abs(high)))
    satisfied = ~(kink | violated)
    checks = (
        np.all(excess[satisfied] <= row_tol),
        np.all(excess[violated] >= -row_tol),
        np.all(np.abs(excess[kink]) <= row_tol),
        np.all((y[kink] >= -grad_tol) & (y[kink] <= penalty + grad_tol)),
        np.all(bounds >= -grad_tol),
        np.all((a >= low - box_tol) & (a <= high + box_tol)),
        np.all(np.abs(grad) <= grad_tol),
        np.all(np.isfinite(a)),
    )
    return bool(all(checks))


def solve_penalised(
    a_theta: np.ndarray,
    G: np.ndarray,
    r: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    penalty: float = PENALTY,
    tol: float = IPM_TOL,
    max_iter: int = IPM_MAX_ITER,
) -> tuple[np.ndarray, np.ndarray]:
    """The penalised filter for any action dimension, batched, float64: ``clip(a_theta)`` where
    that satisfies every row, else the interior point followed by the polish.

    a_theta (B, m), G (p, m), r (B, p), low/high (m,) -> (a (B, m), y (B, p)): the action, in
    the box, and the rows' multipliers ``y in [0, penalty]`` (a dual certificate: the problem's
    optimum is at least ``min_{low<=a<=high} 0.5||a - a_theta||^2 + y'(G a - r)``).
    """
    x = np.asarray(a_theta, np.float64)
    G, r = np.asarray(G, np.float64), np.asarray(r, np.float64)
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    a, y = np.clip(x, low, high), np.zeros((len(x), G.shape[0]))
    hard = np.flatnonzero(np.any(a @ G.T > r, axis=1))  # elsewhere clip(a_theta) is optimal
    if hard.size:
        a[hard], y[hard] = _solve_hard(x[hard], G, r[hard], low, high, penalty, tol, max_iter)
    return a, y


def _solve_hard(x, G, r, low, high, penalty, tol, max_iter):
    """Interior point, then the polish of each element; a non-finite answer -> clip(a_theta)."""
    a, _, s, lam = _interior_point(x, G, r, low, high, penalty, tol, max_iter)
    y = lam[:, : G.shape[0]].copy()
    for i in range(len(x)):
        if np.all(np.isfinite(s[i])) and np.all(np.isfinite(lam[i])):
            polished = _polish(x[i], G, r[i], low, high, penalty, s[i], lam[i])
            if polished is not None:
                a[i], y[i] = polished
    ok = np.all(np.isfinite(a), axis=1, keepdims=True)
    y = np.clip(np.where(ok, y, 0.0), 0.0, penalty)
    return np.clip(np.where(ok, a, x), low, high), y


def cbf_filter_numpy(
    a_theta: np.ndarray,
    e: np.ndarray,
    G: np.ndarray | None,
    r0: np.ndarray | None,
    R: np.ndarray | None,
    low: np.ndarray,
    high: np.ndarray,
    penalty: float = PENALTY,
) -> tuple[np.ndarray, np.ndarray]:
    """Filter learned actions through the CBF rows ``G a <= r0 + R e`` and the action box.

    a_theta (..., m), e (..., n) (broadcast to the batch), G (p, m), r0 (p,), R (p, n),
    low/high (m,) -> (action (..., m), infeasible (...) float64 0/1). Without rows
    (``G is None``) the action is only clipped to the box. As ``cbf.cbf_filter``, in float64.
    """
    a_theta = np.asarray(a_theta, np.float64)
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    batch = a_theta.shape[:-1]
    if G is None:
        return np.clip(a_theta, low, high), np.zeros(batch)
    G, r0, R = (np.asarray(z, np.float64) for z in (G, r0, R))
    flat_a = a_theta.reshape(-1, a_theta.shape[-1])
    e = np.asarray(e, np.float64)
    flat_e = np.broadcast_to(e, (*batch, e.shape[-1])).reshape(-1, e.shape[-1])
    r = r0 + flat_e @ R.T
    if G.shape[1] == 1:
        action = filter_1d_numpy(flat_a, G, r, low, high, penalty)
    else:
        action = solve_penalised(flat_a, G, r, low, high, penalty)[0]
    violation = np.max(action @ G.T - r, axis=1, initial=0.0)
    infeasible = (violation > INFEASIBLE_TOL).astype(np.float64)
    return action.reshape(a_theta.shape), infeasible.reshape(batch)
