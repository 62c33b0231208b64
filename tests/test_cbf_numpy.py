"""The numpy port of the CBF filter (``autosafe_jax.cbf_numpy``): the 1-D closed form against the
JAX filter on cart-pole rows; the interior point against cvxpy (Clarabel), against its own dual
certificate and on instances built around a known optimum; the polish's acceptance test; the
JAX filter for more action dimensions (``cbf.filter_qp``, float32) against the float64 port and
cvxpy, batched with its infeasible flags, and its gradient; the exact pass-through of safe
actions; and an import where jax cannot be imported."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax import cbf, cbf_numpy

ROOT = Path(__file__).resolve().parents[1]
# The cart-pole's linear model (lmi/envelopes/cartpole.npz, A and B), state scales, force limit.
CARTPOLE_A = np.array(
    [
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, -1.69473684, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.0, 26.94078947, 0.0],
    ]
)
CARTPOLE_B = np.array([[0.0], [1.00250627], [0.0], [-2.34962406]])
STATE_SCALE = np.array([0.25, 3.0, 0.3925, 8.0])
FORCE = 30.0
NEAR_TOL = 1e-5  # flags may differ where a row's violation is this close to INFEASIBLE_TOL
KINDS = ("feasible", "random", "conflicting")


def f32(x) -> np.ndarray:
    """Round to float32 (what the JAX filter sees) and back to float64."""
    return np.asarray(x, np.float32).astype(np.float64)


def objective(a, a_theta, G, r, penalty=cbf.PENALTY) -> np.ndarray:
    """The penalised objective; a, a_theta (B, m), r (B, p) -> (B,)."""
    excess = np.maximum(a @ G.T - r, 0.0)
    return 0.5 * np.sum((a - a_theta) ** 2, axis=-1) + penalty * np.sum(excess, axis=-1)


def dual_bound(a_theta, G, r, low, high, y) -> np.ndarray:
    """Lower bound on the optimum from multipliers y (B, p) in [0, penalty] -> (B,)."""
    a = np.clip(a_theta - y @ G, low, high)
    return 0.5 * np.sum((a - a_theta) ** 2, axis=-1) + np.sum(y * (a @ G.T - r), axis=-1)


def violation(action, G, r) -> np.ndarray:
    """Largest row violation ``max(G a - r, 0)`` per batch element."""
    return np.max(action @ G.T - r, axis=-1, initial=0.0)


def test_constants_equal_the_jax_filter():
    assert cbf_numpy.PENALTY == cbf.PENALTY
    assert cbf_numpy.INFEASIBLE_TOL == cbf.INFEASIBLE_TOL


def cartpole_problem(rng, p, batch):
    """CBF rows from the cart-pole's model and random state rows (one on x and theta only, so
    its G is exactly 0, as for the envelope's position and angle rows); float32-rounded."""
    A_s = rng.normal(size=(p, 4)) / STATE_SCALE
    if p >= 3:
        A_s[0, [1, 3]] = 0.0
    G, r0, R = cbf.cbf_rows(CARTPOLE_A, CARTPOLE_B, A_s, rng.uniform(0.5, 2.0, p), np.zeros(1))
    a_theta = rng.uniform(-1.5 * FORCE, 1.5 * FORCE, (batch, 1))
    e = rng.normal(size=(batch, 4)) * 0.5 * STATE_SCALE
    return tuple(f32(z) for z in (a_theta, e, G, r0, R))


def test_1d_closed_form_matches_the_jax_filter_on_cartpole_rows():
    low, high = np.array([-FORCE]), np.array([FORCE])
    span, all_flags, jax_filter = 2.0 * FORCE, [], jax.jit(cbf.cbf_filter)
    for p in range(2, 7):
        a_theta, e, G, r0, R = cartpole_problem(np.random.default_rng(p), p, 2000)
        action, flags = cbf_numpy.cbf_filter_numpy(a_theta, e, G, r0, R, low, high)
        r = r0 + e @ R.T
        with jax.enable_x64(True):
            ref, ref_flags = jax_filter(*map(jnp.asarray, (a_theta, e, G, r0, R, low, high)))
        assert np.max(np.abs(action - np.asarray(ref))) <= 1e-5 * span
        near = np.abs(violation(action, G, r) - cbf.INFEASIBLE_TOL) <= NEAR_TOL
        np.testing.assert_array_equal(flags[~near], np.asarray(ref_flags)[~near])
        # float32 (as trained): its objective differs from ours by the float32 rounding of its
        # action (never less), and its argmin cannot tell pieces apart whose objectives agree to
        # float32 resolution (eps |f|): actions then differ by up to sqrt(2 eps |f|), ~3e-4 span
        inputs32 = (jnp.asarray(z, jnp.float32) for z in (a_theta, e, G, r0, R, low, high))
        ref32, flags32 = jax_filter(*inputs32)
        value, value32 = objective(action, a_theta, G, r), objective(f32(ref32), a_theta, G, r)
        slope = np.abs(action - a_theta)[:, 0] + cbf.PENALTY * np.sum(np.abs(G))
        assert np.all(value <= value32 + 1e-9 * (1.0 + value))
        assert np.all(value32 - value <= 2.0 * np.finfo(np.float32).eps * FORCE * slope)
        assert np.max(np.abs(action - np.asarray(ref32))) <= 1e-3 * span
        np.testing.assert_array_equal(flags[~near], np.asarray(flags32)[~near])
        # and no point of a fine grid of the box does better than the closed form
        grid = np.linspace(-FORCE, FORCE, 6001)[None, :, None]
        on_grid = objective(grid, a_theta[:200, None], G, r[:200, None])
        assert np.all(value[:200] <= on_grid.min(axis=1) + 1e-9 * (1.0 + value[:200]))
        all_flags.append(flags)
    assert 0.05 < np.mean(np.concatenate(all_flags)) < 0.95  # both outcomes are exercised


def random_problem(rng, m, kind):
    """A random instance; ``conflicting`` adds a row contradicting row 0 (hard QP infeasible)."""
    p = int(rng.integers(2, 24))
    G = rng.normal(size=(p, m)) * rng.uniform(0.2, 3.0, (p, 1))
    low, high = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
    if kind == "feasible":
        r = G @ rng.uniform(0.8 * low, 0.8 * high) + rng.uniform(0.0, 0.5, p)
    else:
        r = 2.0 * rng.normal(size=p)
    if kind == "conflicting":  # g a <= r_0 and -g a <= -r_0 - 1
        G, r = np.concatenate([G, -G[:1]]), np.concatenate([r, -r[:1] - 1.0])
    return rng.uniform(2.0 * low, 2.0 * high), G, r, low, high


def cvxpy_filter(a_theta, G, r, low, high):
    """Reference: the penalised problem by Clarabel -> (action, optimal value)."""
    a = cp.Variable(len(a_theta))
    cost = 0.5 * cp.sum_squares(a - a_theta) + cbf.PENALTY * cp.sum(cp.pos(G @ a - r))
    problem = cp.Problem(cp.Minimize(cost), [a >= low, a <= high])
    problem.solve(solver=cp.CLARABEL)
    return np.asarray(a.value), float(problem.value)


@pytest.mark.parametrize("m", [2, 4, 12])
def test_interior_point_matches_cvxpy(m, monkeypatch):
    rng = np.random.default_rng(100 + m)
    for i in range(51):
        kind = KINDS[i % 3]
        a_theta, G, r, low, high = random_problem(rng, m, kind)
        R, e = rng.normal(size=(len(r), 3)), rng.normal(size=3)
        action, flag = cbf_numpy.cbf_filter_numpy(a_theta, e, G, r - R @ e, R, low, high)
        ref_action, ref_value = cvxpy_filter(a_theta, G, r, low, high)
        value = objective(action, a_theta, G, r)
        assert abs(value - ref_value) <= 1e-6 * (1.0 + abs(ref_value)), (kind, i)
        assert value <= ref_value + 1e-9 * (1.0 + abs(ref_value))
        np.testing.assert_allclose(action, ref_action, rtol=0.0, atol=1e-4)
        # the multipliers certify optimality on their own: ||a - a*||^2 <= 2 (f(a) - bound)
        a_ipm, y = cbf_numpy.solve_penalised(a_theta[None], G, r[None], low, high)
        np.testing.assert_allclose(a_ipm[0], action, rtol=0.0, atol=1e-9)
        assert np.all((y >= 0.0) & (y <= cbf.PENALTY))
        gap = objective(a_ipm, a_theta, G, r[None]) - dual_bound(a_theta, G, r[None], low, high, y)
        assert gap[0] <= 1e-9 * (1.0 + abs(value))
        assert flag == float(violation(action, G, r) > cbf.INFEASIBLE_TOL)
        if kind == "conflicting":
            assert flag == 1.0
        # the interior point alone (the fallback where the polished answer is rejected)
        with monkeypatch.context() as patch:
            patch.setattr(cbf_numpy, "_polish", lambda *args: None)
            a_plain = cbf_numpy.solve_penalised(a_theta[None], G, r[None], low, high)[0][0]
        assert abs(objective(a_plain, a_theta, G, r) - ref_value) <= 1e-6 * (1.0 + abs(ref_value))
        np.testing.assert_allclose(a_plain, action, rtol=0.0, atol=1e-6)


def known_optimum(rng, m, p):
    """An instance built around its optimum a* from the KKT conditions: each row satisfied (role
    0), on its kink (1, multiplier in (0, rho)) or violated (2, rho), each coordinate free (0) or
    at its lower (1) or upper (2) bound with a positive multiplier; faces with more kink rows
    and bounds than m (degenerate) included. -> (a_theta, G, r, low, high, a*, role, bound)."""
    low, high = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
    G = rng.normal(size=(p, m)) * 10.0 ** rng.uniform(-3.0, 0.5, (p, 1))  # some rows tiny
    role, bound = rng.integers(0, 3, p), rng.integers(0, 3, m)
    a_star = np.where(bound == 1, low, np.where(bound == 2, high, rng.uniform(low, high)))
    margin = rng.uniform(0.1, 1.0, p)
    r = G @ a_star + np.where(role == 0, margin, np.where(role == 1, 0.0, -margin))
    y = np.where(role == 1, rng.uniform(0.1, 0.9, p), (role == 2).astype(float)) * cbf.PENALTY
    push = rng.uniform(0.1, 2.0, m) * np.where(bound == 2, 1.0, np.where(bound == 1, -1.0, 0.0))
    return a_star + G.T @ y + push, G, r, low, high, a_star, role, bound


@pytest.mark.parametrize("m", [1, 2, 4, 12])
def test_optimum_built_from_the_kkt_conditions_is_found_to_round_off(m):
    """The polish makes the answer exact (the interior point alone is ~1e-6 off on degenerate
    faces); for m = 1 the closed form is exact."""
    rng = np.random.default_rng(20 + m)
    for _ in range(40):
        a_theta, G, r, low, high, a_star, _, _ = known_optimum(rng, m, int(rng.integers(1, 25)))
        action, _ = cbf_numpy.cbf_filter_numpy(a_theta, np.zeros(1), G, r, 0 * G[:, :1], low, high)
        np.testing.assert_allclose(action, a_star, rtol=0.0, atol=1e-9)


def test_the_polish_keeps_only_the_optimum():
    """Fed the true face or faces with a few inequalities flipped (within one group: rows' first
    inequality, rows' t >= 0, bounds), and random multiplier estimates, the polish returns a* or
    None, and a* on a true face with unique multipliers."""
    rng = np.random.default_rng(5)
    outcomes = {True: 0, False: 0}
    for trial in range(400):
        m, p = int(rng.integers(2, 5)), int(rng.integers(1, 8))
        a_theta, G, r, low, high, a_star, role, bound = known_optimum(rng, m, p)
        face = np.concatenate([role > 0, role != 2, bound == 2, bound == 1])  # lam > s there
        group = [np.arange(p), np.arange(p, 2 * p), np.arange(2 * p, 2 * p + 2 * m)][trial % 3]
        flips = int(rng.integers(0, min(3, len(group)) + 1))
        face[rng.choice(group, flips, replace=False)] ^= True
        lam = rng.uniform(0.5, 100.0, face.size)
        s = lam * np.where(face, rng.uniform(0.1, 0.9, face.size), rng.uniform(1.1, 10, face.size))
        polished = cbf_numpy._polish(a_theta, G, r, low, high, cbf.PENALTY, s, lam)
        active = np.concatenate([G[role == 1].T, np.eye(m)[:, bound > 0]], axis=1)
        if flips == 0 and np.linalg.matrix_rank(active) == active.shape[1]:
            assert polished is not None  # unique multipliers: any estimate leads to them
        if polished is not None:
            np.testing.assert_allclose(polished[0], a_star, rtol=0.0, atol=1e-9)
        outcomes[polished is None] += 1
    assert outcomes[True] > 50 and outcomes[False] > 50


def test_an_instance_where_plain_mehrotra_cycles():
    """Mehrotra's corrector alone cycles here (mu 37 -> 107 -> 49 -> 109 -> ...; Clarabel stops
    at its iteration limit too) although a_theta is safe and in the box, so it is the answer;
    the safeguarded interior point converges, without the polish too."""
    a_theta = np.array([-10.743760865542693, -10.88058491128335])
    G, r = np.array([[1.7356079265788458, 5.8492188844890505]]), np.array([-30.29001666938103])
    low = np.array([-27.232171187399498, -23.193795038540568])
    high = np.array([20.355097708631444, 16.467512742128296])
    assert np.all(G @ a_theta < r) and np.all((low < a_theta) & (a_theta < high))
    a, _ = cbf_numpy.solve_penalised(a_theta[None], G, r[None], low, high)
    np.testing.assert_array_equal(a[0], a_theta)
    a, _, _, lam = cbf_numpy._interior_point(
        a_theta[None], G, r[None], low, high, cbf.PENALTY, cbf_numpy.IPM_TOL, 100
    )
    y = np.clip(lam[:, :1], 0.0, cbf.PENALTY)
    assert objective(a, a_theta, G, r[None])[0] - dual_bound(a_theta, G, r, low, high, y)[0] < 1e-9
    np.testing.assert_allclose(a[0], a_theta, rtol=0.0, atol=1e-6)


JAX_ROWS = 26  # the JAX filter's tests pad every instance to this many rows: one compilation


def padded(G, r):
    """``G`` and ``r`` with zero rows (``0 a <= 1``, never active) up to ``JAX_ROWS`` rows."""
    pad = JAX_ROWS - len(r)
    return np.concatenate([G, np.zeros((pad, G.shape[1]))]), np.concatenate([r, np.ones(pad)])


def jax_instances(m, count, seed):
    """Float32-rounded instances for the JAX filter: random feasible, random, conflicting (the
    hard QP infeasible) and built around a known optimum (degenerate faces, tiny rows)."""
    rng = np.random.default_rng(seed)
    for i in range(count):
        if i % 4 == 3:
            a_theta, G, r, low, high, *_ = known_optimum(rng, m, int(rng.integers(1, 25)))
            kind = "known"
        else:
            kind = KINDS[i % 4]
            a_theta, G, r, low, high = random_problem(rng, m, kind)
        yield kind, tuple(f32(z) for z in (a_theta, *padded(G, r), low, high))


# The JAX filter is float32: against the float64 optimum of the same (float32-rounded) instance
# we measured at most 2.2e-5 of the action range over 900 instances (m = 2, 4, 6).
JAX_ACTION_TOL = 5e-5


@pytest.mark.parametrize("m", [2, 4, 6])
def test_the_jax_filter_matches_the_float64_port_and_cvxpy(m):
    jax_filter, kinds = jax.jit(cbf.filter_qp), set()
    for i, (kind, (a_theta, G, r, low, high)) in enumerate(jax_instances(m, 60, 300 + m)):
        action = np.asarray(
            jax_filter(*(jnp.asarray(z, jnp.float32) for z in (a_theta, G, r, low, high)))
        )
        ref = cbf_numpy.solve_penalised(a_theta[None], G, r[None], low, high)[0][0]
        span = np.max(high - low)
        assert np.max(np.abs(action - ref)) <= JAX_ACTION_TOL * span, (kind, i)
        value, ref_value = objective(f32(action), a_theta, G, r), objective(ref, a_theta, G, r)
        assert abs(value - ref_value) <= 1e-4 * (1.0 + ref_value), (kind, i)
        assert value >= ref_value - 1e-9 * (1.0 + ref_value)  # the port is optimal
        if i % 3 == 0:  # and the optimum itself, by Clarabel
            assert abs(cvxpy_filter(a_theta, G, r, low, high)[1] - value) <= 1e-4 * (1.0 + value)
        kinds.add(kind)
    assert kinds == {"feasible", "random", "conflicting", "known"}


@pytest.mark.parametrize(("m", "p"), [(2, 6), (4, 24)])
def test_the_batched_jax_filter_and_its_flags_match_the_port(m, p):
    rng = np.random.default_rng(7 * m + p)
    low, high = -np.ones(m), np.ones(m)
    G = f32(rng.normal(size=(p, m)))
    r0 = f32(G @ rng.uniform(-0.5, 0.5, m) + rng.uniform(0.5, 1.5, p))
    R, e = f32(0.3 * rng.normal(size=(p, 4))), f32(rng.normal(size=(300, 4)))
    a_theta = f32(rng.uniform(-2.0, 2.0, (300, m)))
    action, flags = cbf_numpy.cbf_filter_numpy(a_theta, e, G, r0, R, low, high)
    inputs = (jnp.asarray(z, jnp.float32) for z in (a_theta, e, G, r0, R, low, high))
    ref, ref_flags = jax.jit(cbf.cbf_filter)(*inputs)
    assert np.max(np.abs(action - np.asarray(ref))) <= JAX_ACTION_TOL * 2.0
    near = np.abs(violation(action, G, r0 + e @ R.T) - cbf.INFEASIBLE_TOL) <= 1e-4
    np.testing.assert_array_equal(flags[~near], np.asarray(ref_flags)[~near])
    assert 0.0 < np.mean(flags) < 1.0


def test_the_jax_filter_gradient_is_that_of_the_optimum():
    """d action / d a_theta of the JAX filter against central differences of the float64
    port (the face's projection: 0 on bound coordinates, the kink rows' null space)."""
    jacobian, step = jax.jit(jax.jacobian(cbf.filter_qp)), 1e-6
    for _, (a_theta, G, r, low, high) in jax_instances(4, 24, 11):
        J = np.asarray(jacobian(*(jnp.asarray(z, jnp.float32) for z in (a_theta, G, r, low, high))))
        shifts = a_theta + step * np.concatenate([np.eye(4), -np.eye(4)])
        moved = cbf_numpy.solve_penalised(shifts, G, np.broadcast_to(r, (8, len(r))), low, high)[0]
        np.testing.assert_allclose(J, (moved[:4] - moved[4:]).T / (2 * step), atol=1e-4)


@pytest.mark.parametrize("m", [1, 3])
def test_safe_actions_pass_through_clipped_exactly(m):
    rng = np.random.default_rng(m)
    low, high = -np.ones(m), np.ones(m)
    a_theta = rng.uniform(-2.0, 2.0, (4, 25, m))  # some outside the box
    G = rng.normal(size=(5, m))
    clipped = np.clip(a_theta, low, high)
    r0 = np.max(clipped.reshape(-1, m) @ G.T, axis=0) + 0.1  # every clipped action is safe
    R, e = rng.normal(size=(5, 2)), np.zeros(2)  # e (n,) broadcasts over the batch
    action, flags = cbf_numpy.cbf_filter_numpy(a_theta, e, G, r0, R, low, high)
    assert action.shape == a_theta.shape and flags.shape == a_theta.shape[:-1]
    np.testing.assert_array_equal(action, clipped)
    np.testing.assert_array_equal(flags, np.zeros(a_theta.shape[:-1]))
    action, flags = cbf_numpy.cbf_filter_numpy(a_theta, e, None, None, None, low, high)
    np.testing.assert_array_equal(action, clipped)
    np.testing.assert_array_equal(flags, np.zeros(a_theta.shape[:-1]))


def test_batched_call_equals_one_call_per_element():
    rng = np.random.default_rng(3)
    a_theta, G, r, low, high = random_problem(rng, 4, "random")
    batch = rng.uniform(-4.0, 4.0, (2, 6, 4))
    R, e = rng.normal(size=(len(r), 3)), rng.normal(size=(2, 6, 3))
    action, flags = cbf_numpy.cbf_filter_numpy(batch, e, G, r, R, low, high)
    for i, j in np.ndindex(2, 6):
        one, flag = cbf_numpy.cbf_filter_numpy(batch[i, j], e[i, j], G, r, R, low, high)
        np.testing.assert_allclose(action[i, j], one, rtol=0.0, atol=1e-12)
        assert flags[i, j] == flag


BLOCKED = ("jax", "jaxlib", "qpax", "scipy")


def run_python(code: str) -> str:
    """Run ``code`` in a fresh interpreter at the repository root -> its stdout."""
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_the_port_runs_where_jax_cannot_be_imported():
    out = run_python(f"""
        import sys
        for name in {BLOCKED!r}:
            sys.modules[name] = None  # `import name` now raises ImportError
        import numpy as np
        from autosafe_jax.cbf_numpy import cbf_filter_numpy
        rows, box = np.eye(2), (-np.ones(2), np.ones(2))
        a, flag = cbf_filter_numpy([[2.0, 0.0]], [[0.0]], rows, [0.5, 0.5], [[0.0], [0.0]], *box)
        assert np.allclose(a, [[0.5, 0.0]]) and flag.tolist() == [0.0], (a, flag)
        a, flag = cbf_filter_numpy([[2.0]], [0.0], [[1.0], [-1.0]], [0.5, -0.7], [[0.0], [0.0]],
                                   [-1.0], [1.0])
        assert np.allclose(a, [[0.7]]) and flag.tolist() == [1.0], (a, flag)
        loaded = (k for k, v in sys.modules.items() if v is not None)
        print(sorted(k for k in loaded if k.split(".")[0] in {BLOCKED!r}))
    """)
    assert out == "[]"


def test_importing_the_port_does_not_import_jax():
    out = run_python(f"""
        import sys
        import autosafe_jax.cbf_numpy
        print(sorted(k for k in sys.modules if k.split(".")[0] in {BLOCKED!r}))
    """)
    assert out == "[]"
