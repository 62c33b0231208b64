"""Glucose: dynamics vs scipy, linear model, reward, flags, envelope certificate."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import envs_mjx
from envs_mjx.common import safe_rollout, sample_ellipsoid
from envs_mjx.glucose import OBS_SCALE, dynamics, magni_risk, meal
from lmi.envelope import load_envelope
from lmi.models import load_model

N_STARTS = 256


def reference_rhs(t: float, s: np.ndarray, a: float, meal_size: float = 4.0) -> list[float]:
    """float64 Bergman minimal model (DESIGN.md section 4 constants), meal at t = 0."""
    g, x, i = s
    d = meal_size * np.exp(-0.01 * t)
    return [-g * x + d, -0.0142 * x + 15e-6 * (i - 7.0), -0.2814 * (i - 7.0) + a]


@pytest.fixture(scope="module")
def env():
    return envs_mjx.make("glucose")


@pytest.fixture(scope="module")
def envelope():
    return load_envelope("glucose")


@pytest.fixture(scope="module")
def fns(env):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def glucose_step(state, action, params):
        return env.step(state, action, params)

    return jax.jit(env.reset), glucose_step


@pytest.fixture(scope="module")
def certificate_runs(env, envelope):
    """256 closed-loop episodes from starts filling the envelope, with and without the meal."""
    chol = np.linalg.cholesky(envelope.Q).astype(np.float32)

    def episode(rng, params):
        e0 = sample_ellipsoid(rng, chol, 1.0)

        def reset_in_envelope(_, p):
            state = env.reset(rng, p)
            ps = state.pipeline_state.at[:3].set(e0 + env.s_star)
            return state.replace(pipeline_state=ps, safety_state=e0)

        class Start:  # the env, reset to e0
            def __getattr__(self, name):
                return getattr(env, name)

            reset = staticmethod(reset_in_envelope)

        return safe_rollout(Start(), envelope.K, rng, params)

    run = jax.jit(jax.vmap(episode, in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(0), N_STARTS)
    return {
        meal_size: jax.device_get(run(keys, env.params.replace(meal_size=meal_size)))
        for meal_size in (0.0, 4.0)
    }


def test_step_matches_scipy_reference(env, fns):
    reset, step = fns
    state = reset(jax.random.key(0), env.params)
    s_ref = np.asarray(state.pipeline_state[:3], np.float64)
    for k, a in enumerate((0.0, 3.0, 20.0, 7.5, 0.0, 1.0)):
        state = step(state, jnp.array([a]), env.params)
        sol = solve_ivp(
            reference_rhs, (10.0 * k, 10.0 * (k + 1)), s_ref, args=(a,), rtol=1e-10, atol=1e-12
        )
        s_ref = sol.y[:, -1]
        np.testing.assert_allclose(state.pipeline_state[:3], s_ref, rtol=2e-5, atol=1e-8)
        np.testing.assert_allclose(state.pipeline_state[3], 10.0 * (k + 1))


def test_action_is_clipped_to_zero_and_limit(env, fns):
    reset, step = fns
    state = reset(jax.random.key(0), env.params)
    lo = step(state, jnp.array([-5.0]), env.params)
    zero = step(state, jnp.array([0.0]), env.params)
    hi = step(state, jnp.array([1e3]), env.params)
    top = step(state, jnp.array([env.params.insulin_max]), env.params)
    np.testing.assert_allclose(lo.pipeline_state, zero.pipeline_state)
    np.testing.assert_allclose(hi.pipeline_state, top.pipeline_state)
    np.testing.assert_allclose(env.action_low, [0.0])
    np.testing.assert_allclose(env.action_high, [env.params.insulin_max])


def test_linear_model_is_the_jacobian(env):
    model = load_model("glucose")
    p = env.params.replace(meal_size=0.0)  # the meal is the disturbance, not the model
    s0 = jnp.asarray(model.s_star, jnp.float32)
    a0 = jnp.asarray(model.a_star, jnp.float32)
    t = jnp.zeros(())
    jac_s = jax.jacobian(lambda s: dynamics(p, s, a0, t))(s0)
    jac_a = jax.jacobian(lambda a: dynamics(p, s0, a, t))(a0)
    np.testing.assert_allclose(jac_s, model.A, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(jac_a, model.B, rtol=1e-6)
    np.testing.assert_allclose(dynamics(p, s0, a0, t), 0.0, atol=1e-7)


def test_meal_and_magni_risk():
    p = envs_mjx.make("glucose", meal_time=30.0).params
    np.testing.assert_allclose(meal(p, jnp.array(10.0)), 0.0)
    np.testing.assert_allclose(meal(p, jnp.array(30.0)), 4.0)
    np.testing.assert_allclose(meal(p, jnp.array(130.0)), 4.0 * np.exp(-1.0), rtol=1e-6)
    g = np.array([10.0, 70.0, 138.9, 180.0, 1000.0])
    expected = 10.0 * (3.35506 * (np.log(g) ** 0.8353 - 3.7932)) ** 2
    np.testing.assert_allclose(magni_risk(jnp.asarray(g)), expected, rtol=1e-4, atol=1e-5)
    assert float(magni_risk(jnp.array(138.9))) < 1e-3


def test_observation_and_reward(env, fns):
    reset, step = fns
    state = reset(jax.random.key(2), env.params)
    g0 = float(state.pipeline_state[0])
    assert abs(g0 - 138.0) <= env.params.init_glucose_noise
    np.testing.assert_allclose(state.obs * OBS_SCALE, [g0, 0, 0, g0 - 138, 0, 0], atol=1e-4)
    nxt = step(state, jnp.array([2.0]), env.params)
    g1, x1, i1, t1 = np.asarray(nxt.pipeline_state, np.float64)
    raw = [g1, g1 - g0, t1, g1 - 138.0, x1, i1 - 7.0]
    np.testing.assert_allclose(nxt.obs * OBS_SCALE, raw, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(nxt.safety_state, [g1 - 138.0, x1, i1 - 7.0], rtol=1e-6)
    np.testing.assert_allclose(nxt.reward, -0.1 * float(magni_risk(jnp.array(g1))), rtol=1e-5)
    chex.assert_shape(nxt.obs, (env.observation_size,))


def test_vmapped_batch_is_finite(env):
    keys = jax.random.split(jax.random.key(4), 64)
    states = jax.jit(jax.vmap(env.reset))(keys)
    actions = jax.random.uniform(jax.random.key(5), (64, 1), minval=0.0, maxval=20.0)
    out = jax.jit(jax.vmap(env.step))(states, actions)
    chex.assert_shape(out.obs, (64, 6))
    chex.assert_tree_all_finite((out.obs, out.reward, out.safety_state))


@pytest.mark.parametrize(
    "g0,x0,t0,expected",
    [
        (10.5, 0.0, 1e4, 0.0),  # at rest just inside the lower bound, the meal long gone
        (10.5, 0.05, 1e4, 1.0),  # insulin action drives it below 10 within the step
        (999.0, 0.0, 0.0, 1.0),  # the meal pushes it above 1000
        (950.0, 0.0, 0.0, 0.0),
    ],
)
def test_violation_fires_exactly_at_the_constraints(env, fns, g0, x0, t0, expected):
    reset, step = fns
    state = reset(jax.random.key(0), env.params)
    ps = jnp.array([g0, x0, 7.0, t0])
    out = step(state.replace(pipeline_state=ps), jnp.zeros(1), env.params)
    g1 = float(out.pipeline_state[0])
    assert float(out.violation) == float(g1 < 10.0 or g1 > 1000.0) == expected, g1
    assert float(out.done) == expected and float(out.truncation) == 0.0
    if expected:
        assert float(out.reward) == -1000.0


def test_safe_controller_from_fasting_keeps_the_meal_inside_the_envelope(env, envelope):
    first, states = jax.jit(lambda k: safe_rollout(env, envelope.K, k))(jax.random.key(3))
    e = np.asarray(states.safety_state, np.float64)
    assert np.asarray(states.violation).max() == 0.0
    assert envelope.risk(e).max() < 1.0  # the default meal is absorbed without leaving it
    trunc = np.asarray(states.truncation)
    assert trunc[-1] == 1.0 and trunc[:-1].max() == 0.0 and env.episode_length == 200


@pytest.mark.parametrize("meal_size", [0.0, 4.0])
def test_envelope_certifies_the_nonlinear_plant(env, certificate_runs, meal_size):
    """From 256 starts filling the shrunk envelope the clipped safe controller keeps
    10 <= G <= 1000 for 200 steps (2000 min), with or without the meal."""
    first, states = certificate_runs[meal_size]
    assert np.asarray(states.violation).max() == 0.0
    g = np.asarray(states.pipeline_state[..., 0])
    assert g.min() > 10.0 + 2.0  # margin: shrink 1.0 came within 0.4 mg/dL
    chex.assert_tree_all_finite(states.obs)


def test_params_override_and_vmapped_params(env, fns):
    reset, step = fns
    late = envs_mjx.make("glucose", meal_time=100.0, meal_size=2.0)
    assert late.params.meal_time == 100.0 and env.params.meal_time == 0.0
    state = reset(jax.random.key(7), env.params)
    sizes = jnp.array([0.0, 2.0, 4.0])
    batch = jax.vmap(lambda m: env.params.replace(meal_size=m))(sizes)
    out = jax.jit(jax.vmap(env.step, in_axes=(None, None, 0)))(state, jnp.array([1.0]), batch)
    for i, m in enumerate((0.0, 2.0, 4.0)):
        single = step(state, jnp.array([1.0]), env.params.replace(meal_size=m))
        np.testing.assert_allclose(out.pipeline_state[i], single.pipeline_state, rtol=1e-6)
    assert np.all(np.diff(np.asarray(out.pipeline_state[:, 0])) > 0)
