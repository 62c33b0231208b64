"""The quadrotor task: dynamics against an independent float64 reference, the linear model
against ``jax.jacobian``, the env contract (one trace, finite, vmapped, flags) and the envelope
as a safety certificate for the nonlinear 50 Hz closed loop."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

import envs_mjx
from envs_mjx.common import safety_rows
from envs_mjx.integrate import zero_order_hold
from envs_mjx.quadrotor import Quadrotor, QuadrotorParams, dynamics, violation
from lmi.envelope import load_envelope
from lmi.models import quadrotor as qm

# ---------------------------------------------------------------- float64 reference (numpy)
# Attitude as a rotation matrix, torques from the motor positions as r x F: nothing is shared
# with the Euler-angle code under test except the physical constants.
_MOTOR_XY = qm.ARM / np.sqrt(2.0) * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
_SPIN = np.array([-1.0, 1.0, -1.0, 1.0])
_INERTIA = np.array([qm.IXX, qm.IYY, qm.IZZ])


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _ref_rhs(y: np.ndarray, a: np.ndarray, wind: np.ndarray) -> np.ndarray:
    """y = (p 3, R 9 row-major, v 3, omega 3)."""
    R = y[3:12].reshape(3, 3)
    v, w = y[12:15], y[15:18]
    torque = np.zeros(3)
    for (mx, my), f, spin in zip(_MOTOR_XY, a, _SPIN, strict=True):
        torque += np.cross([mx, my, 0.0], [0.0, 0.0, f]) + [0.0, 0.0, qm.GAMMA * spin * f]
    acc = R @ np.array([0.0, 0.0, a.sum() / qm.MASS]) - [0.0, 0.0, qm.GRAVITY] + wind / qm.MASS
    dw = (torque - np.cross(w, _INERTIA * w)) / _INERTIA
    return np.concatenate([v, (R @ _hat(w)).ravel(), acc, dw])


def _to_ref(s: np.ndarray) -> np.ndarray:
    R = Rotation.from_euler("ZYX", [s[5], s[4], s[3]]).as_matrix()
    return np.concatenate([s[0:3], R.ravel(), s[6:9], s[9:12]])


def _from_ref(y: np.ndarray) -> np.ndarray:
    yaw, pitch, roll = Rotation.from_matrix(y[3:12].reshape(3, 3)).as_euler("ZYX")
    return np.concatenate([y[0:3], [roll, pitch, yaw], y[12:15], y[15:18]])


def _ref_rollout(s0: np.ndarray, actions: np.ndarray, wind: np.ndarray) -> np.ndarray:
    """(T, 12) states after each 20 ms zero-order-hold step, integrated with DOP853."""
    y, out = _to_ref(s0), []
    for a in actions:
        sol = solve_ivp(
            lambda _, y, a=a: _ref_rhs(y, a, wind),
            (0.0, qm.DT),
            y,
            "DOP853",
            rtol=1e-11,
            atol=1e-12,
        )
        y = sol.y[:, -1]
        out.append(_from_ref(y))
    return np.array(out)


def _test_actions(steps: int) -> np.ndarray:
    """(steps, 4) thrusts that tumble the vehicle gently: hover plus per-motor sinusoids."""
    t = np.arange(steps)[:, None] * qm.DT
    freq = np.array([1.3, 2.1, 0.7, 1.7])
    return qm.HOVER_THRUST * (1.0 + 0.04 * np.sin(2 * np.pi * freq * t + np.arange(4)))


_S0 = np.array([1.5, 1.5, 1.5, 0.1, -0.15, 0.3, 0.2, -0.1, 0.05, 0.5, -0.4, 0.3])
_WIND = np.array([0.002, -0.001, 0.0])


# ---------------------------------------------------------------- fixtures (one jit each)
@pytest.fixture(scope="module")
def env() -> Quadrotor:
    return envs_mjx.make("quadrotor")


@pytest.fixture(scope="module")
def step_fn(env):
    return jax.jit(chex.assert_max_traces(env.step, n=1))


@pytest.fixture(scope="module")
def reset_fn(env):
    return jax.jit(chex.assert_max_traces(env.reset, n=1))


def _state_at(reset_fn, s: np.ndarray):
    """A fresh state with the physics state replaced by s (12,) (float32, so no retrace)."""
    return reset_fn(jax.random.key(0)).replace(pipeline_state=jnp.asarray(s, jnp.float32))


# ---------------------------------------------------------------- dynamics and model
def test_float64_dynamics_match_reference():
    """The Euler-angle model, RK4 with the default substeps, in float64, against DOP853."""
    actions = _test_actions(60)
    ref = _ref_rollout(_S0, actions, _WIND)
    params = QuadrotorParams(wind=tuple(_WIND))
    with jax.enable_x64(True):

        def body(s, a):
            s = zero_order_hold(
                lambda x, u: dynamics(params, x, u), s, a, params.dt, params.substeps
            )
            return s, s

        _, out = jax.jit(lambda s0, acts: jax.lax.scan(body, s0, acts))(
            jnp.asarray(_S0, jnp.float64), jnp.asarray(actions, jnp.float64)
        )
        out = np.asarray(out)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-7)
    assert np.abs(ref[-1, 3:6] - _S0[3:6]).max() > 0.1, "the test actions should turn the vehicle"


def test_float32_env_step_matches_reference(reset_fn, step_fn):
    actions = _test_actions(60)
    ref = _ref_rollout(_S0, actions, np.zeros(3))
    state, out = _state_at(reset_fn, _S0), []
    for a in actions:
        # The physics past the safety set too: clear ``done``, which would hold the state.
        state = step_fn(state.replace(done=jnp.zeros_like(state.done)), jnp.asarray(a, jnp.float32))
        out.append(np.asarray(state.pipeline_state))
    np.testing.assert_allclose(np.array(out), ref, rtol=0, atol=5e-5)


def test_model_is_the_jacobian_at_hover():
    model = qm.model()
    params = QuadrotorParams()
    with jax.enable_x64(True):
        s_star = jnp.asarray(model.s_star, jnp.float64)
        a_star = jnp.asarray(model.a_star, jnp.float64)
        np.testing.assert_allclose(dynamics(params, s_star, a_star), 0.0, atol=1e-12)
        A, B = jax.jit(jax.jacfwd(lambda s, a: dynamics(params, s, a), argnums=(0, 1)))(
            s_star, a_star
        )

        def step(s, a):
            return zero_order_hold(
                lambda x, u: dynamics(params, x, u), s, a, params.dt, params.substeps
            )

        Ad, Bd = jax.jit(jax.jacfwd(step, argnums=(0, 1)))(s_star, a_star)
    A_c, B_c = qm.linearisation()
    np.testing.assert_allclose(A, A_c, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B, B_c, rtol=1e-12, atol=1e-9)
    # The model is the exact ZOH discretisation; the env's RK4 step is within RK4's error of it.
    Ad_exact, Bd_exact = qm.discretise(A_c, B_c)
    np.testing.assert_allclose(Ad_exact, model.A)
    np.testing.assert_allclose(Bd_exact, model.B)
    np.testing.assert_allclose(Ad, model.A, rtol=0, atol=1e-6)
    np.testing.assert_allclose(Bd, model.B, rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------- env contract
def test_reset_step_shapes_finite_and_one_trace(env, reset_fn, step_fn):
    state = reset_fn(jax.random.key(1))
    assert state.obs.shape == (env.observation_size,) == (24,)
    assert state.safety_state.shape == (12,)
    np.testing.assert_allclose(np.asarray(state.pipeline_state[0:3]), qm.START, atol=0.051)
    for a in _test_actions(5):
        state = step_fn(state, jnp.asarray(a, jnp.float32))
    chex.assert_tree_all_finite(state)
    assert state.obs.dtype == state.safety_state.dtype == state.reward.dtype == jnp.float32
    np.testing.assert_allclose(
        state.safety_state, np.asarray(state.pipeline_state) - env.s_star, atol=1e-6
    )
    assert int(state.steps) == 5 and float(state.metrics["episode_length"]) == 5.0


def test_vmapped_batch_of_64(env):
    keys = jax.random.split(jax.random.key(2), 64)
    states = jax.jit(jax.vmap(env.reset))(keys)
    actions = jnp.asarray(
        np.random.default_rng(0).uniform(0.0, qm.F_MAX, (64, 4)).astype(np.float32)
    )
    states = jax.jit(jax.vmap(env.step))(states, actions)
    chex.assert_shape(states.obs, (64, 24))
    chex.assert_shape(states.reward, (64,))
    chex.assert_tree_all_finite(states)
    assert np.unique(np.asarray(states.pipeline_state[:, 0])).size == 64


def test_actions_are_clipped(reset_fn, step_fn):
    state = _state_at(reset_fn, _S0)
    over = step_fn(state, jnp.array([-1.0, 0.0, 1.0, 2.0], jnp.float32))
    at = step_fn(state, jnp.array([0.0, 0.0, qm.F_MAX, qm.F_MAX], jnp.float32))
    np.testing.assert_allclose(over.pipeline_state, at.pipeline_state, rtol=1e-6, atol=1e-7)


def test_hover_holds_position(env, reset_fn, step_fn):
    s0 = np.asarray(env.s_star).copy()
    s0[0:3] = qm.START
    state = _state_at(reset_fn, s0)
    for _ in range(200):
        state = step_fn(state, jnp.asarray(env.a_star))
    np.testing.assert_allclose(state.pipeline_state, s0, atol=1e-4)
    assert float(state.violation) == 0.0
    assert float(state.reward) == pytest.approx(np.exp(-3.0), rel=1e-4)


def _boundary_cases() -> list[tuple[np.ndarray, float]]:
    """States just inside (0.0) and just outside or on (1.0) each kind of constraint."""
    centre = np.zeros(12)
    centre[0:3] = qm.CENTRE
    eps = 1e-3
    cases = [(centre, 0.0)]
    for i in range(3):
        for bound in (qm.POSITION_LOW[i], qm.POSITION_HIGH[i]):
            inward = np.sign(qm.CENTRE[i] - bound)
            for offset, flag in ((eps, 0.0), (0.0, 1.0), (-eps, 1.0)):
                s = centre.copy()
                s[i] = bound + inward * offset
                cases.append((s, flag))
    for i in (3, 4):
        for sign in (1.0, -1.0):
            for value, flag in ((qm.ATTITUDE_LIMIT - eps, 0.0), (qm.ATTITUDE_LIMIT + eps, 1.0)):
                s = centre.copy()
                s[i] = sign * value
                cases.append((s, flag))
    free = centre.copy()
    free[5:] = [3.0, 9.0, -9.0, 9.0, 50.0, -50.0, 50.0]  # yaw, velocities, rates: not safety
    cases.append((free, 0.0))
    cases.append((np.full(12, np.nan), 1.0))
    return cases


def test_violation_fires_exactly_at_each_constraint():
    for s, flag in _boundary_cases():
        assert float(violation(jnp.asarray(s, jnp.float32))) == flag, (s, flag)


def test_violation_agrees_with_the_model_safety_rows(env):
    rows, rhs = safety_rows(env.model)
    rng = np.random.default_rng(3)
    s = np.zeros((4096, 12), np.float32)
    s[:, 0:3] = rng.uniform(-5.5, 5.5, (4096, 3)) + np.array([0.0, 0.0, 2.5])
    s[:, 3:6] = rng.uniform(-0.6, 0.6, (4096, 3))
    flags = np.asarray(jax.vmap(violation)(jnp.asarray(s)))
    broken = ((s - env.s_star) @ rows.T > rhs).any(axis=1)
    np.testing.assert_array_equal(flags, broken.astype(np.float32))
    assert 0.2 < flags.mean() < 0.9


def test_violation_through_step_terminates(reset_fn, step_fn, env):
    s = np.zeros(12)
    s[0:3] = [0.0, 0.0, 0.01]
    s[8] = -1.0  # falling: below z = 0 within one 20 ms step
    state = step_fn(_state_at(reset_fn, s), jnp.asarray(env.a_star))
    assert float(state.violation) == 1.0 and float(state.done) == 1.0
    assert float(state.truncation) == 0.0
    s[8] = -0.2  # slower: still above the floor after one step
    state = step_fn(_state_at(reset_fn, s), jnp.asarray(env.a_star))
    assert float(state.violation) == 0.0 and float(state.done) == 0.0


def test_truncation_at_episode_length(reset_fn, step_fn, env):
    assert env.episode_length == 1000
    state = reset_fn(jax.random.key(4))
    early = step_fn(state.replace(steps=jnp.asarray(998, jnp.int32)), jnp.asarray(env.a_star))
    last = step_fn(state.replace(steps=jnp.asarray(999, jnp.int32)), jnp.asarray(env.a_star))
    assert float(early.truncation) == 0.0 and float(early.done) == 0.0
    assert float(last.truncation) == 1.0 and float(last.done) == 1.0
    assert float(last.violation) == 0.0 and int(last.steps) == 1000


# ---------------------------------------------------------------- the envelope certifies
def _envelope_starts(envelope, count: int, seed: int) -> np.ndarray:
    """(count, 12) starts: every row's touching point on the boundary, then random boundary
    points, then random interior points."""
    Q = envelope.Q
    rows = np.asarray(envelope.state_rows)
    touch = (Q @ rows.T / np.sqrt(np.einsum("ki,ij,kj->k", rows, Q, rows))).T
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(Q)
    rest = count - touch.shape[0]
    z = rng.normal(size=(rest, 12))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    radius = np.ones(rest)
    radius[rest // 2 :] = rng.uniform(size=rest - rest // 2) ** (1.0 / 12)
    return np.concatenate([touch, (z * radius[:, None]) @ L.T])


def test_envelope_keeps_the_nonlinear_closed_loop_safe(env):
    envelope = load_envelope("quadrotor")
    np.testing.assert_allclose(envelope.s_star, env.s_star, atol=1e-6)
    e0 = _envelope_starts(envelope, 256, seed=5)
    assert envelope.risk(e0).max() <= 1.0 + 1e-9
    K = jnp.asarray(envelope.K, jnp.float32)
    P = jnp.asarray(envelope.P, jnp.float32)
    a_star = jnp.asarray(env.a_star)

    def rollout(e: jax.Array) -> tuple[jax.Array, jax.Array]:
        state = env.reset(jax.random.key(0)).replace(pipeline_state=e + jnp.asarray(env.s_star))

        def body(state, _):
            a = jnp.clip(K @ state.safety_state + a_star, 0.0, env.params.f_max)
            state = env.step(state, a)
            return state, (state.violation, state.safety_state @ P @ state.safety_state)

        _, (violated, risk) = jax.lax.scan(body, state, None, length=env.episode_length)
        return violated, risk

    violated, risk = jax.jit(jax.vmap(rollout))(jnp.asarray(e0, jnp.float32))
    violated, risk = np.asarray(violated), np.asarray(risk)
    assert violated.sum() == 0, f"{int(violated.max(axis=1).sum())} of 256 closed loops violated"
    # The nonlinear loop leaves the ellipsoid a little (max risk ~1.3) but converges to hover.
    assert risk.max() < 1.6
    assert risk[:, -1].max() < 1e-2


def test_tumbling_quadrotor_stays_finite_after_its_crash():
    """One motor at full thrust tumbles the vehicle within a few steps; stepping it on (as an
    evaluation without auto-reset does) must hold the crashed state: finite, zero reward."""
    env = Quadrotor()
    spin = jnp.asarray([env.params.f_max, 0.0, 0.0, 0.0], jnp.float32)

    def body(state, _):
        state = env.step(state, spin)
        return state, (state.obs, state.reward, state.done, state.pipeline_state)

    _, (obs, reward, done, s) = jax.jit(
        lambda k: jax.lax.scan(body, env.reset(k), None, length=1000)
    )(jax.random.key(0))
    obs, reward, done, s = map(np.asarray, (obs, reward, done, s))
    crash = int(np.argmax(done > 0.5))
    assert done[crash] == 1.0 and crash < 50, "the full-thrust flip should crash early"
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward)) and np.all(np.isfinite(s))
    assert np.all(done[crash:] == 1.0)
    np.testing.assert_array_equal(reward[crash + 1 :], 0.0)
    np.testing.assert_array_equal(s[crash + 1 :], np.broadcast_to(s[crash], s[crash + 1 :].shape))
