"""The CBF safety filter of App. E.5 on the envelope's linear model, solved inside jit.

Barrier ``h(e) = b_s - A_s e`` (one component per state-constraint row, ``e = s - s*``), class-K
function ``alpha(h) = k h``. With ``u = a - a*`` and the linear model of the envelope:

- continuous time ``e_dot = A e + B u``: ``L_f h + L_g h u >= -k h`` reads
  ``A_s B u <= k (b_s - A_s e) - A_s A e``;
- discrete time ``e+ = A e + B u`` (the quadrotor): ``h(e+) - h(e) >= -k h(e)`` reads
  ``A_s B u <= k b_s + (1 - k) A_s e - A_s A e``.

Both are ``G a <= r0 + R e`` in the executed action ``a`` (``cbf_rows``). The filter solves

    min_a 0.5 ||a - a_theta||^2 + rho * sum_i max(0, G_i a - r_i)   s.t.  low <= a <= high,

the exact-penalty (L1 slack) form of the hard QP: whenever the hard QP is feasible and ``rho``
exceeds its largest multiplier (at most ``||high - low|| / min_i ||G_i||`` for an active row)
the two have the same solution; when it is infeasible this is the documented fallback (the action
box stays hard, CBF rows are relaxed with the least weighted violation). A step counts as
infeasible when the returned action violates a CBF row by more than ``INFEASIBLE_TOL``.
One action dimension: exact closed form (``filter_1d``). More (``filter_qp``), in plain
jax.numpy/lax ops with fixed iteration counts, so that it runs under jit and vmap, is
differentiable and converts to ONNX (jax2onnx): ``clip(a_theta)`` where that satisfies every
row; elsewhere, in scaled units (box centred with half-width at most 1, rows of unit norm, each
with its own weight), ``IPM_ITERATIONS`` steps of a primal-dual interior point on the slack form
(the one of ``cbf_numpy``, its Newton system reduced to m x m and solved by an unrolled
Cholesky), then the exact minimiser on the face it points to (Gram-Schmidt projection), kept
where that face's optimality conditions hold to float32 rounding, after at most
``POLISH_STEPS`` single active-set corrections; else the interior point's answer. The gradient
in ``a_theta`` is that of the face's minimiser. A non-finite result falls back to
``clip(a_theta)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

CBF_K = 0.5  # class-K gain k (App. E.5, cartpole and quadrotor)
# rho: weight of each unit of CBF-row violation. 1e2 exceeds the multipliers of the envelopes'
# filters (action ranges of O(1) over rows with |G_i| of O(1)).
PENALTY = 1e2
INFEASIBLE_TOL = 1e-3  # a row violated by more than this (in row units) -> infeasible step
IPM_ITERATIONS = 20  # interior-point iterations, a fixed count (converged elements are frozen)
IPM_GAP_TOL = 1e-6  # relative duality gap (with residuals below IPM_RESIDUAL_TOL) that freezes
IPM_RESIDUAL_TOL = 1e-5  # relative primal and dual residuals
IPM_STALL_GAP = 1e-8  # relative gap that freezes an element whatever its residuals (round-off)
STEP_FRACTION = 0.99  # fraction of the step to the boundary of the positive orthant
BACKTRACKS = 30  # step halvings tried before an element is declared stuck
MIN_STEP = 1e-3  # a corrected step shorter than this is replaced by the plain Newton step
CENTRING = 0.5  # centring parameter sigma of that plain step
DEPENDENT = 1e-3  # a kink row this close to the span of earlier ones (relative) is dependent
# A face is accepted where its optimality conditions hold to this many float32 epsilons of the
# magnitudes of the terms they sum; where none does within POLISH_STEPS, the first that held to
# the looser count (rounding can exceed one epsilon where the rows are large or unstructured).
KKT_ROUNDING = 1.0
KKT_ROUNDING_LOOSE = 8.0
POLISH_STEPS = 8  # active-set corrections tried after the interior point's face


def cbf_rows(
    A: np.ndarray,
    B: np.ndarray,
    state_rows: np.ndarray,
    state_rhs: np.ndarray,
    a_star: np.ndarray,
    k: float = CBF_K,
    discrete: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The CBF rows ``G a <= r0 + R e`` (float64 numpy).

    A (n, n), B (n, m): linear model in ``e`` and ``u = a - a*``; state_rows (p, n) and
    state_rhs (p,): ``A_s e <= b_s``; a_star (m,). Returns G (p, m), r0 (p,), R (p, n).
    """
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    A_s, b_s = np.asarray(state_rows, np.float64), np.asarray(state_rhs, np.float64)
    G = A_s @ B
    r0 = k * b_s + G @ np.asarray(a_star, np.float64)
    R = ((1.0 - k) * A_s - A_s @ A) if discrete else (-k * A_s - A_s @ A)
    return G, r0, R


def filter_1d(
    a_theta: jax.Array,
    G: jax.Array,
    r: jax.Array,
    low: jax.Array,
    high: jax.Array,
    penalty: float = PENALTY,
) -> jax.Array:
    """Exact solution of the penalised filter for one action dimension.

    a_theta (1,), G (p, 1), r (p,), low/high (1,) -> a (1,). The objective is convex and
    piecewise quadratic with breakpoints ``r_i / G_i``; on each piece between sorted breakpoints
    it is ``0.5 (a - a_theta)^2 + slope * a + const``, minimised at ``clip(a_theta - slope)``
    within the piece; the best piece wins. Differentiable in ``a_theta`` (a.e.).
    """
    g, x = G[:, 0], a_theta[0]
    lo, hi = low[0], high[0]
    safe_g = jnp.where(g == 0.0, 1.0, g)
    breaks = jnp.where(g == 0.0, lo, jnp.clip(r / safe_g, lo, hi))
    points = jnp.sort(jnp.concatenate([lo[None], breaks, hi[None]]))
    left, right = points[:-1], points[1:]
    mid = 0.5 * (left + right)
    active = (g[None, :] * mid[:, None] - r[None, :]) > 0.0  # (pieces, p)
    slope = penalty * jnp.sum(jnp.where(active, g[None, :], 0.0), axis=1)
    candidates = jnp.clip(x - slope, left, right)

    def objective(a: jax.Array) -> jax.Array:
        return 0.5 * (a - x) ** 2 + penalty * jnp.sum(jnp.maximum(g * a - r, 0.0))

    values = jax.vmap(objective)(jax.lax.stop_gradient(candidates))
    return candidates[jnp.argmin(values)][None]


class _Problem(NamedTuple):
    """The penalised problem of one element in scaled units: ``a = mid + scale * u``, rows of
    unit norm with their own weights. x (m,), g (p, m), r (p,), w (p,), lo/hi (m,)."""

    x: jax.Array
    g: jax.Array
    r: jax.Array
    w: jax.Array
    lo: jax.Array
    hi: jax.Array


def _scaled(a_theta, G, r, low, high, penalty) -> tuple[_Problem, jax.Array, jax.Array]:
    """The problem in ``u = (a - mid) / scale`` (box centred, its widest half-width 1) with rows
    ``G_i / |G_i|``: ``min 0.5||u - x||^2 + sum_i w_i max(0, g_i u - r_i)``, ``w_i = rho |G_i| /
    scale`` (the objective over ``scale^2``). A zero row cannot be influenced by the action: it
    becomes a harmless satisfied row (the infeasible flag still reads the original rows)."""
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    scale = jnp.max(half)
    scale = jnp.where(scale > 0.0, scale, 1.0)
    norm = jnp.sqrt(jnp.sum(G * G, axis=1))
    zero = norm == 0.0
    safe = jnp.where(zero, 1.0, norm)
    g = jnp.where(zero[:, None], 0.0, G / safe[:, None])
    rr = jnp.where(zero, 1.0, (r - mid @ G.T) / (safe * scale))
    w = jnp.where(zero, 1.0, penalty * norm / scale)
    problem = _Problem((a_theta - mid) / scale, g, rr, w, (low - mid) / scale, (high - mid) / scale)
    return problem, mid, scale


def _rows(problem: _Problem, a: jax.Array, t: jax.Array) -> jax.Array:
    """``C (a, t)`` (N,) for the stacked ``[g a - t, -t, a, -a] <= [r, 0, hi, -lo]``."""
    return jnp.concatenate([a @ problem.g.T - t, -t, a, -a])


def _rows_transpose(problem: _Problem, v: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``C' v`` split into its ``a`` part (m,) and its ``t`` part (p,)."""
    p, m = problem.g.shape
    v1, v2, v3, v4 = v[:p], v[p : 2 * p], v[2 * p : 2 * p + m], v[2 * p + m :]
    return v1 @ problem.g + v3 - v4, -v1 - v2


def _residuals(problem: _Problem, d: jax.Array, state: tuple) -> tuple:
    """Dual residuals (a part, t part) and primal residual of the KKT conditions."""
    a, t, s, lam = state
    dual_a, dual_t = _rows_transpose(problem, lam)
    return a - problem.x + dual_a, problem.w + dual_t, _rows(problem, a, t) + s - d


def _spd_solve(K: jax.Array, b: jax.Array) -> jax.Array:
    """``K x = b`` for a small symmetric positive definite K (m, m), b (m,), by a Cholesky
    factorisation unrolled into elementwise ops (converts to ONNX, batches under vmap). Pivots
    are floored at 1: the systems here are ``>= I`` in exact arithmetic."""
    m = K.shape[0]
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        L[j][j] = jnp.sqrt(jnp.maximum(K[j, j] - sum(L[j][k] ** 2 for k in range(j)), 1.0))
        for i in range(j + 1, m):
            L[i][j] = (K[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = []
    for i in range(m):
        y.append((b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, m))) / L[i][i]
    return jnp.stack(x)


def _direction(problem: _Problem, state: tuple, residuals: tuple, rc: jax.Array) -> tuple:
    """Newton direction ``(da, dt, ds, dlam)`` with complementarity residual ``rc`` (N,), as
    ``cbf_numpy._direction``: the diagonal ``t`` block is eliminated, leaving the m x m system
    ``(I + diag(w3 + w4) + g' diag(w1 w2 / (w1 + w2)) g) da = rhs``."""
    _, _, s, lam = state
    rd_a, rd_t, rp = residuals
    p, m = problem.g.shape
    w = lam / s
    v = (lam * rp - rc) / s
    va, vt = _rows_transpose(problem, v)
    b_a, b_t = -(rd_a + va), -(rd_t + vt)
    w1, w2, w3, w4 = w[:p], w[p : 2 * p], w[2 * p : 2 * p + m], w[2 * p + m :]
    share = w1 / (w1 + w2)
    K = (problem.g.T * (share * w2)) @ problem.g + jnp.eye(m, dtype=w.dtype) * (1.0 + w3 + w4)
    da = _spd_solve(K, b_a + (share * b_t) @ problem.g)
    dt = (b_t + w1 * (da @ problem.g.T)) / (w1 + w2)
    dlam = w * _rows(problem, da, dt) + v
    ds = -(rc + s * dlam) / lam
    return da, dt, ds, dlam


def _step_to_boundary(s, ds, lam, dlam) -> jax.Array:
    """Largest step in [0, 1] that keeps ``s`` and ``lam`` nonnegative."""
    ratio_s = jnp.where(ds < 0.0, -s / jnp.where(ds < 0.0, ds, -1.0), 1.0)
    ratio_lam = jnp.where(dlam < 0.0, -lam / jnp.where(dlam < 0.0, dlam, -1.0), 1.0)
    return jnp.minimum(1.0, jnp.minimum(jnp.min(ratio_s), jnp.min(ratio_lam)))


def _damped_step(s, lam, step, mu) -> jax.Array:
    """``STEP_FRACTION`` of the step to the boundary, halved until the mean complementarity
    ``mu`` drops by at least 1% of the step (0 if no halving does); the largest such step."""
    _, _, ds, dlam = step
    halvings = 0.5 ** jnp.arange(BACKTRACKS, dtype=s.dtype)
    alphas = STEP_FRACTION * _step_to_boundary(s, ds, lam, dlam) * halvings
    products = (s + alphas[:, None] * ds) * (lam + alphas[:, None] * dlam)
    ok = jnp.mean(products, axis=1) <= (1.0 - 0.01 * alphas) * mu
    return jnp.max(jnp.where(ok, alphas, 0.0))


def _converged(problem: _Problem, d: jax.Array, state: tuple, residuals: tuple) -> jax.Array:
    """The duality gap below ``IPM_GAP_TOL`` and the residuals below ``IPM_RESIDUAL_TOL``
    (relative to the data), or the gap down to round-off."""
    a, t, s, lam = state
    rd_a, rd_t, rp = residuals
    objective = 0.5 * jnp.sum((a - problem.x) ** 2) + jnp.sum(problem.w * t)
    gap = jnp.sum(s * lam) / (1.0 + jnp.abs(objective))
    primal = jnp.max(jnp.abs(rp)) / (1.0 + jnp.max(jnp.abs(d)))
    dual = jnp.maximum(jnp.max(jnp.abs(rd_a)), jnp.max(jnp.abs(rd_t)))
    dual = dual / (1.0 + jnp.max(problem.w) + jnp.max(jnp.abs(problem.x)))
    small = (primal <= IPM_RESIDUAL_TOL) & (dual <= IPM_RESIDUAL_TOL)
    return (small & (gap <= IPM_GAP_TOL)) | (gap <= IPM_STALL_GAP)


def _ipm_step(problem: _Problem, d: jax.Array, state: tuple, done: jax.Array) -> tuple:
    """One Mehrotra predictor-corrector step -> (state, done). Where the corrected step makes no
    progress (Mehrotra's corrector can cycle) the plain Newton step towards ``CENTRING * mu`` is
    taken; an element that has converged, or whose step is not finite or makes no progress,
    is frozen."""
    _, _, s, lam = state
    residuals = _residuals(problem, d, state)
    done = done | _converged(problem, d, state, residuals)
    mu = jnp.mean(s * lam)
    _, _, ds, dlam = _direction(problem, state, residuals, s * lam)
    alpha = _step_to_boundary(s, ds, lam, dlam)
    mu_aff = jnp.mean((s + alpha * ds) * (lam + alpha * dlam))
    sigma = jnp.minimum((mu_aff / mu) ** 3, 1.0)
    step = _direction(problem, state, residuals, s * lam + ds * dlam - sigma * mu)
    alpha = _damped_step(s, lam, step, mu)
    plain = _direction(problem, state, residuals, s * lam - CENTRING * mu)
    retry = alpha < MIN_STEP
    step = tuple(jnp.where(retry, z_p, z) for z_p, z in zip(plain, step, strict=True))
    alpha = jnp.where(retry, _damped_step(s, lam, plain, mu), alpha)
    finite = jnp.isfinite(alpha)
    for z in step:
        finite = finite & jnp.all(jnp.isfinite(z))
    done = done | ~finite | (alpha <= 0.0)
    new = tuple(jnp.where(done, z, z + alpha * dz) for z, dz in zip(state, step, strict=True))
    return new, done


def _interior_point(problem: _Problem) -> tuple:
    """``IPM_ITERATIONS`` Mehrotra steps on the slack form from the start of
    ``cbf_numpy._start`` (box centre, slacks one above the rows' excess, ``y = w / 2``)
    -> ``(a, t, s, lam)``, each (N,) with ``N = 2p + 2m`` for ``s`` and ``lam``."""
    p, m = problem.g.shape
    a = 0.5 * (problem.lo + problem.hi)
    t = jnp.maximum(a @ problem.g.T - problem.r, 0.0) + 1.0
    d = jnp.concatenate([problem.r, jnp.zeros_like(problem.r), problem.hi, -problem.lo])
    s = jnp.maximum(d - _rows(problem, a, t), 1.0)
    lam = jnp.concatenate([0.5 * problem.w, 0.5 * problem.w, jnp.ones(2 * m, a.dtype)])

    def body(carry, _):
        state, done = carry
        return _ipm_step(problem, d, state, done), None

    # scan, not fori_loop: jax2onnx's fori_loop has no batching rule (vmap)
    done = jnp.zeros((), bool)
    (state, _), _ = jax.lax.scan(body, ((a, t, s, lam), done), None, length=IPM_ITERATIONS)
    return state


def _priority(w: jax.Array) -> jax.Array:
    """The rows sorted by weight, heaviest first, as a permutation matrix (p, p): row k of the
    result picks the row of rank k (ties by index). Of two parallel kink rows that contradict
    each other the heavier one is kept on its kink (``_face_basis``), the other goes violated
    or satisfied (``_next_face``)."""
    index = jnp.arange(w.shape[0])
    heavier = (w[None, :] > w[:, None]) | (
        (w[None, :] == w[:, None]) & (index[None, :] < index[:, None])
    )
    rank = jnp.sum(heavier, axis=1)
    return (rank[None, :] == index[:, None]).astype(w.dtype)


def _face_basis(problem: _Problem, sets: tuple) -> tuple:
    """Gram-Schmidt on a face's kink rows, restricted to its free coordinates, heaviest first.

    ``sets`` = (kink, violated (p,), at_hi, at_lo (m,)) bool. Returns the permutation of
    ``_priority`` (p, p), V (p, m) (in that order, each kink row's part orthogonal to the
    earlier ones; 0 for other rows and for a row dependent on the earlier ones, which
    ``_kkt_holds`` checks instead), its squared norms (p,) (1 where 0), Q (m, m) the
    orthonormal basis (unused slots 0), C (m, p) with ``Q = C g`` on the free coordinates, and
    which kink rows were taken (p,) bool, in the rows' own order.
    """
    kink, _, at_hi, at_lo = sets
    p, m = problem.g.shape
    free = ~(at_hi | at_lo)
    dtype = problem.g.dtype
    order = _priority(problem.w)

    def step(carry, row):
        Q, C, count, taken = carry
        g, is_kink, pick = row
        g = jnp.where(free, g, 0.0)
        v, coef = g, jnp.zeros(m, dtype)
        for _ in range(2):  # Gram-Schmidt twice: orthogonal to float32 rounding
            proj = Q @ v
            v, coef = v - proj @ Q, coef + proj
        nv, gg = jnp.sum(v * v), jnp.sum(g * g)
        take = is_kink & (gg > 0.0) & (nv > DEPENDENT**2 * gg)
        nv = jnp.where(take, nv, 1.0)
        # slot ``count`` is still 0: adding fills it exactly
        slot = ((jnp.arange(m) == count) & take).astype(dtype)[:, None]
        Q = Q + slot * (v / jnp.sqrt(nv))
        C = C + slot * ((pick - coef @ C) / jnp.sqrt(nv))
        taken = taken | (take & (pick > 0.5))
        return (Q, C, count + take, taken), (jnp.where(take, v, 0.0), nv)

    start = (jnp.zeros((m, m), dtype), jnp.zeros((m, p), dtype), jnp.zeros((), jnp.int32))
    rows = (order @ problem.g, (kink.astype(dtype) @ order.T) > 0.5, order)
    (Q, C, _, taken), (V, norms) = jax.lax.scan(step, (*start, jnp.zeros(p, bool)), rows)
    return order, V, norms, Q, C, taken


def _face_solution(problem: _Problem, sets: tuple, estimate: jax.Array) -> tuple:
    """The minimiser on a face, and multipliers that make it stationary.

    Active bounds are fixed; the unconstrained minimiser ``x - sum_violated w_i g_i`` of the
    free coordinates is moved onto each kink row's hyperplane in turn along its direction from
    ``_face_basis`` (which keeps the earlier rows' equalities): the exact projection onto the
    face, repeated rows and more kink rows than free coordinates included. A second pass removes
    the rounding of the first. The kink rows' multipliers are ``estimate`` (p,) plus the
    correction in their span that makes the gradient vanish on the free coordinates.

    Returns u (m,), z (p,) (the kink rows' multipliers, 0 elsewhere), ``x - u - g'y`` (m,) (the
    bound multipliers on fixed coordinates: + at the upper, - at the lower bound) and which kink
    rows were independent of the heavier ones (p,).
    """
    kink, violated, at_hi, at_lo = sets
    order, V, norms, Q, C, taken = _face_basis(problem, sets)
    free = ~(at_hi | at_lo)
    # The violated rows' push (~w, up to 1e5) is projected on its own, before x is added:
    # forming x - push first would round x away.
    push = jnp.where(free, jnp.where(violated, problem.w, 0.0) @ problem.g, 0.0)
    u = jnp.where(at_hi, problem.hi, jnp.where(at_lo, problem.lo, problem.x))
    u = u - (push - (Q @ push) @ Q)

    def project(u, row):
        g, target, v, nv = row
        return u + (target - jnp.sum(g * u)) / nv * v, None

    rows = (order @ problem.g, problem.r @ order.T, V, norms)
    for _ in range(2):
        u, _ = jax.lax.scan(project, u, rows)
    z = jnp.where(kink, jnp.clip(estimate, 0.0, problem.w), 0.0)
    z = jnp.where(kink, z + (Q @ jnp.where(free, _gradient(problem, sets, u, z), 0.0)) @ C, 0.0)
    return u, z, _gradient(problem, sets, u, z), taken


def _gradient(problem: _Problem, sets: tuple, u: jax.Array, z: jax.Array) -> jax.Array:
    """``x - u - g'y`` (m,) with y the rows' multipliers: w on violated rows, z on kink rows."""
    y = jnp.where(sets[1], problem.w, jnp.where(sets[0], z, 0.0))
    return problem.x - u - y @ problem.g


def _tolerances(problem: _Problem, sets: tuple, u: jax.Array, z: jax.Array, rounding) -> tuple:
    """``rounding`` float32 epsilons of the magnitudes summed in the rows' excess (p,) and in
    the gradient (m,)."""
    eps = rounding * jnp.finfo(u.dtype).eps
    row_tol = eps * (1.0 + jnp.abs(problem.r) + jnp.abs(u) @ jnp.abs(problem.g).T)
    y = jnp.where(sets[1], problem.w, jnp.where(sets[0], jnp.abs(z), 0.0))
    return row_tol, eps * (1.0 + jnp.abs(problem.x) + jnp.abs(u) + y @ jnp.abs(problem.g))


def _kkt_holds(problem: _Problem, sets: tuple, solution: tuple, rounding: float) -> jax.Array:
    """The penalised problem's optimality conditions at ``solution`` (u, z, bound, _) on the
    face ``sets`` to ``rounding`` (``_tolerances``): rows on the side their role says, kink
    multipliers in [0, w], bound multipliers >= 0, the gradient zero on the free coordinates,
    u in the box."""
    kink, violated, at_hi, at_lo = sets
    u, z, bound, _ = solution
    row_tol, grad_tol = _tolerances(problem, sets, u, z, rounding)
    excess = u @ problem.g.T - problem.r
    satisfied = ~(kink | violated)
    free = ~(at_hi | at_lo)
    z_tol = jnp.max(grad_tol)
    box_tol = rounding * jnp.finfo(u.dtype).eps
    checks = (
        ~satisfied | (excess <= row_tol),
        ~violated | (excess >= -row_tol),
        ~kink | (jnp.abs(excess) <= row_tol),
        ~kink | ((z >= -z_tol) & (z <= problem.w + z_tol)),
        (~at_hi | (bound >= -grad_tol)) & (~at_lo | (bound <= grad_tol)),
        ~free | (jnp.abs(bound) <= grad_tol),
        (u >= problem.lo - box_tol) & (u <= problem.hi + box_tol) & jnp.isfinite(u),
        jnp.isfinite(z),
    )
    return jnp.all(jnp.concatenate(checks))


def _face_of(problem: _Problem, s: jax.Array, lam: jax.Array, easy: jax.Array) -> tuple:
    """The face the interior point points to (``lam > s``): rows whose ``g u - t <= r`` and
    ``t >= 0`` are both active sit on their kink, rows with only the first are violated; active
    bounds (a coordinate at both of its distinct bounds: neither). Where ``easy`` (clip(x)
    satisfies every row) the face is clip's bounds alone."""
    p, m = problem.g.shape
    on = lam > s
    row_on, zero_on, at_hi, at_lo = on[:p], on[p : 2 * p], on[2 * p : 2 * p + m], on[2 * p + m :]
    both = at_hi & at_lo
    kink, violated = row_on & zero_on & ~easy, row_on & ~zero_on & ~easy
    at_hi = _pick(easy, problem.x > problem.hi, at_hi & ~(both & (problem.lo < problem.hi)))
    at_lo = _pick(easy, problem.x < problem.lo, at_lo & ~both)
    return kink, violated, at_hi, at_lo


def _next_face(problem: _Problem, sets: tuple, solution: tuple) -> tuple:
    """One active-set change from a face whose ``solution`` (u, z, bound, taken) fails the
    optimality conditions: the largest failure (in u units: the rows have unit norm and the
    quadratic is the identity) is undone. A satisfied row above its kink, or a violated one
    below it, goes to its kink; a kink row with a multiplier below 0 (above w) goes satisfied
    (violated), one dependent on heavier kink rows and off its kink goes by the side it is on;
    a free coordinate out of the box goes to that bound, a fixed one with a multiplier of the
    wrong sign goes free. (All failures at once, primal-dual active-set style, can cycle.)"""
    kink, violated, at_hi, at_lo = sets
    u, z, bound, taken = solution
    row_tol, grad_tol = _tolerances(problem, sets, u, z, KKT_ROUNDING)
    excess = u @ problem.g.T - problem.r
    satisfied, free = ~(kink | violated), ~(at_hi | at_lo)
    dependent = kink & ~taken
    z_over = jnp.where(kink & taken, jnp.maximum(-z, z - problem.w), 0.0)
    failure = jnp.concatenate(
        [
            jnp.where(satisfied, excess - row_tol, 0.0),
            jnp.where(violated, -excess - row_tol, 0.0),
            jnp.where(dependent, jnp.abs(excess) - row_tol, z_over - jnp.max(grad_tol)),
            jnp.where(free, u - problem.hi, jnp.where(at_hi, -bound - grad_tol, 0.0)),
            jnp.where(free, problem.lo - u, jnp.where(at_lo, bound - grad_tol, 0.0)),
        ]
    )
    p, m = problem.g.shape
    pick = jnp.arange(failure.shape[0]) == jnp.argmax(failure)
    first, second, third = pick[:p], pick[p : 2 * p], pick[2 * p : 3 * p]
    up, down = pick[3 * p : 3 * p + m], pick[3 * p + m :]
    to_violated = third & _pick(dependent, excess > 0.0, z > problem.w)
    new_kink = (kink & ~third) | first | second
    new_violated = (violated & ~second) | to_violated
    new_hi = _pick(up, free, at_hi & ~down)
    new_lo = _pick(down, free, at_lo & ~up)
    return new_kink, new_violated, new_hi, new_lo


def _active_set_search(problem: _Problem, sets: tuple, z: jax.Array) -> tuple:
    """``POLISH_STEPS`` tries from the interior point's face: solve the face, stop where its
    optimality conditions hold (``KKT_ROUNDING``), else take ``_next_face``; where none held,
    the first that held to ``KKT_ROUNDING_LOOSE``. -> (sets, z, found)."""

    def body(carry, _):
        (sets, z, found), backup = carry
        solution = _face_solution(problem, sets, z)
        holds = _kkt_holds(problem, sets, solution, KKT_ROUNDING)
        loose = _kkt_holds(problem, sets, solution, KKT_ROUNDING_LOOSE) & ~backup[2]
        z_face = jnp.clip(solution[1], 0.0, problem.w)
        backup = _choose(loose, (sets, z_face, loose), backup)
        step = _next_face(problem, sets, solution)
        sets = _choose(found | holds, sets, step)
        return ((sets, jnp.where(found, z, z_face), found | holds), backup), None

    start = (sets, z, jnp.zeros((), bool))
    (current, backup), _ = jax.lax.scan(body, (start, start), None, length=POLISH_STEPS)
    return _choose(current[2], current, backup)


def _choose(flag: jax.Array, first: tuple, second: tuple) -> tuple:
    """``first`` where ``flag``, else ``second`` (tuples of arrays, nested one level)."""
    return jax.tree.map(lambda a, b: _pick(flag, a, b), first, second)


def _pick(flag: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """``where(flag, a, b)``; for booleans in logic (onnxruntime has no boolean Where)."""
    if a.dtype == jnp.bool_:
        return (flag & a) | (~flag & b)
    return jnp.where(flag, a, b)


def filter_qp(
    a_theta: jax.Array,
    G: jax.Array,
    r: jax.Array,
    low: jax.Array,
    high: jax.Array,
    penalty: float = PENALTY,
) -> jax.Array:
    """The penalised filter for any action dimension, in plain jax.numpy (jit, vmap, ONNX).

    a_theta (m,), G (p, m), r (p,), low/high (m,) -> a (m,). ``clip(a_theta)`` where that
    satisfies every row; elsewhere a fixed-count primal-dual interior point on the slack form
    (``_interior_point``, in scaled units), then the exact minimiser on the face it points to
    (``_face_solution``), kept where its optimality conditions hold, after at most
    ``POLISH_STEPS`` active-set corrections (else the interior point's answer). Differentiable
    in ``a_theta``: the gradient is that of the face's minimiser (the face itself is a discrete
    choice, without gradient). Non-finite -> ``clip(a_theta)``.
    """
    clipped = jnp.clip(a_theta, low, high)
    # full float32 products: a GPU's default (TF32) would be too coarse for the polish's checks
    with jax.default_matmul_precision("highest"):
        easy = jnp.all(clipped @ G.T <= r)
        problem, mid, scale = _scaled(a_theta, G, r, low, high, penalty)
        fixed = jax.tree.map(jax.lax.stop_gradient, problem)
        u_ipm, _, s, lam = _interior_point(fixed)
        face = _face_of(fixed, s, lam, easy)
        sets, z, found = _active_set_search(fixed, face, lam[: G.shape[0]])
        u = _face_solution(problem, sets, z)[0]
    polished = easy | found
    u = u + jax.lax.stop_gradient(jnp.where(polished, u, u_ipm) - u)
    a = jnp.clip(mid + scale * u, low, high)
    a = jnp.where(polished & sets[2], high, jnp.where(polished & sets[3], low, a))
    a = jnp.where(easy, clipped, a)
    return jnp.where(jnp.all(jnp.isfinite(a)), a, clipped)


def cbf_filter(
    a_theta: jax.Array,
    e: jax.Array,
    G: jax.Array | None,
    r0: jax.Array | None,
    R: jax.Array | None,
    low: jax.Array,
    high: jax.Array,
    penalty: float = PENALTY,
) -> tuple[jax.Array, jax.Array]:
    """Filter learned actions through the CBF rows ``G a <= r0 + R e`` and the action box.

    a_theta (..., m), e (..., n) -> (action (..., m), infeasible (...) float 0/1). Without rows
    (``G is None``) the action is only clipped to the box. 1-D actions use the closed form
    (``filter_1d``), more ``filter_qp``.
    """
    if G is None:
        return jnp.clip(a_theta, low, high), jnp.zeros(a_theta.shape[:-1], a_theta.dtype)
    solve = filter_1d if G.shape[1] == 1 else filter_qp

    def one(a: jax.Array, err: jax.Array) -> tuple[jax.Array, jax.Array]:
        with jax.default_matmul_precision("highest"):  # the rows in full float32 (GPU: TF32)
            r = r0 + R @ err
            action = solve(a, G, r, low, high, penalty)
            violation = jnp.maximum(jnp.max(G @ jax.lax.stop_gradient(action) - r), 0.0)
        return action, (violation > INFEASIBLE_TOL).astype(a.dtype)

    batch = a_theta.shape[:-1]
    flat_a = a_theta.reshape(-1, a_theta.shape[-1])
    flat_e = jnp.broadcast_to(e, (*batch, e.shape[-1])).reshape(-1, e.shape[-1])
    action, infeasible = jax.vmap(one)(flat_a, flat_e)
    return action.reshape(a_theta.shape), infeasible.reshape(batch)
