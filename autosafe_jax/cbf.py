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
One action dimension: exact closed form (``filter_1d``). More: qpax's interior-point QP
(``filter_qp``) with slack variables; its ``converged`` flag is not trusted (it can read False in
float32 while the answer is right): the returned action's row violations are checked here,
and a non-finite result falls back to ``clip(a_theta)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

CBF_K = 0.5  # class-K gain k (App. E.5, cartpole and quadrotor)
# rho: weight of each unit of CBF-row violation. 1e2 keeps qpax's float32 interior point
# accurate (1e3 needed ~100 iterations on infeasible instances) and still exceeds the
# multipliers of the envelopes' filters (action ranges of O(1) over rows with |G_i| of O(1)).
PENALTY = 1e2
QP_ITERATIONS = 50  # qpax max_iter (its converged flag is not used: it runs them all)
SLACK_EPS = 1e-4  # tiny quadratic on the slacks so qpax's KKT matrix is positive definite
INFEASIBLE_TOL = 1e-3  # a row violated by more than this (in row units) -> infeasible step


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


def filter_qp(
    a_theta: jax.Array,
    G: jax.Array,
    r: jax.Array,
    low: jax.Array,
    high: jax.Array,
    penalty: float = PENALTY,
) -> jax.Array:
    """The penalised filter for any action dimension with qpax (differentiable in a_theta).

    a_theta (m,), G (p, m), r (p,), low/high (m,) -> a (m,). Variables ``(a, t)`` with slacks
    ``t >= 0``: ``min 0.5||a - a_theta||^2 + rho 1't + 0.5 eps ||t||^2`` s.t. ``G a - t <= r``,
    ``low <= a <= high``.
    """
    import qpax

    p, m = G.shape
    eye_p, eye_m = jnp.eye(p, dtype=G.dtype), jnp.eye(m, dtype=G.dtype)
    Q = jnp.diag(jnp.concatenate([jnp.ones(m), jnp.full((p,), SLACK_EPS)]).astype(G.dtype))
    q = jnp.concatenate([-a_theta, jnp.full((p,), penalty, G.dtype)])
    zeros_pm, zeros_mp = jnp.zeros((p, m), G.dtype), jnp.zeros((m, p), G.dtype)
    G_in = jnp.concatenate(
        [
            jnp.concatenate([G, -eye_p], axis=1),
            jnp.concatenate([zeros_pm, -eye_p], axis=1),
            jnp.concatenate([eye_m, zeros_mp], axis=1),
            jnp.concatenate([-eye_m, zeros_mp], axis=1),
        ]
    )
    h_in = jnp.concatenate([r, jnp.zeros(p, G.dtype), high, -low])
    A_eq, b_eq = jnp.zeros((0, m + p), G.dtype), jnp.zeros((0,), G.dtype)
    x = qpax.solve_qp_primal(Q, q, A_eq, b_eq, G_in, h_in, solver_tol=1e-5, max_iter=QP_ITERATIONS)
    a = x[:m]
    return jnp.where(jnp.all(jnp.isfinite(a)), jnp.clip(a, low, high), jnp.clip(a_theta, low, high))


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
    (``G is None``) the action is only clipped to the box. 1-D actions use the closed form.
    """
    if G is None:
        return jnp.clip(a_theta, low, high), jnp.zeros(a_theta.shape[:-1], a_theta.dtype)
    solve = filter_1d if G.shape[1] == 1 else filter_qp

    def one(a: jax.Array, err: jax.Array) -> tuple[jax.Array, jax.Array]:
        r = r0 + R @ err
        action = solve(a, G, r, low, high, penalty)
        violation = jnp.maximum(jnp.max(G @ jax.lax.stop_gradient(action) - r), 0.0)
        return action, (violation > INFEASIBLE_TOL).astype(a.dtype)

    batch = a_theta.shape[:-1]
    flat_a = a_theta.reshape(-1, a_theta.shape[-1])
    flat_e = jnp.broadcast_to(e, (*batch, e.shape[-1])).reshape(-1, e.shape[-1])
    action, infeasible = jax.vmap(one)(flat_a, flat_e)
    return action.reshape(a_theta.shape), infeasible.reshape(batch)
