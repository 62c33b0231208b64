"""Cart-pole: dynamics vs a float64 reference, linear model, flags, envelope certificate."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx.cartpole import dynamics
from envs_mjx.common import safe_rollout
from lmi.models import load_model

N_STARTS = 256


def reference_dynamics(p: dict, s: np.ndarray, f: float) -> np.ndarray:
    """float64 numpy copy of the Florian / Phy-DRL equations, written out independently."""
    x_dot, th, th_dot = s[1], s[2], s[3]
    mc, mp, l, g = p["cart_mass"], p["pole_mass"], p["half_length"], p["gravity"]
    total = mc + mp
    temp = (f + mp * l * th_dot**2 * np.sin(th) - p["cart_friction"] * x_dot) / total
    th_acc = (g * np.sin(th) - np.cos(th) * temp - p["pole_friction"] * th_dot / (mp * l)) / (
        l * (4.0 / 3.0 - mp * np.cos(th) ** 2 / total)
    )
    x_acc = temp - mp * l * th_acc * np.cos(th) / total
    return np.array([x_dot, x_acc, th_dot, th_acc])


def reference_step(p: dict, s: np.ndarray, f: float, dt: float, n: int = 200) -> np.ndarray:
    """Fine float64 RK4 over one zero-order-hold period."""
    h = dt / n
    for _ in range(n):
        k1 = reference_dynamics(p, s, f)
        k2 = reference_dynamics(p, s + 0.5 * h * k1, f)
        k3 = reference_dynamics(p, s + 0.5 * h * k2, f)
        k4 = reference_dynamics(p, s + h * k3, f)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


@pytest.fixture(scope="module")
def env():
    return envs_mjx.make("cartpole")


@pytest.fixture(scope="module")
def fns(env):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def cartpole_step(state, action, params):
        return env.step(state, action, params)

    reset = jax.jit(env.reset)
    return reset, cartpole_step


@pytest.fixture(scope="module")
def batched(env):
    """Batched reset/step (own compilations; the counted ``step`` stays unbatched)."""
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None)))
    step_params = jax.jit(jax.vmap(env.step, in_axes=(None, None, 0)))
    return reset, step, step_params


@pytest.fixture(scope="module")
def rollouts(env):
    """256 closed-loop episodes under the envelope's safe controller from starts filling the
    whole envelope (init_scale = 1), with the default (frictionless) plant."""
    params = env.params.replace(init_scale=1.0)
    run = jax.jit(jax.vmap(lambda k: safe_rollout(env, env.envelope.K, k, params)))
    first, states = run(jax.random.split(jax.random.key(0), N_STARTS))
    return jax.device_get(first), jax.device_get(states)


@pytest.mark.parametrize("friction", [(0.0, 0.0), (18.0, 0.0031)])
def test_step_matches_float64_reference(env, fns, friction):
    reset, step = fns
    params = env.params.replace(cart_friction=friction[0], pole_friction=friction[1])
    state = reset(jax.random.key(3), params)
    p = {k: float(getattr(params, k)) for k in ("cart_mass", "pole_mass", "half_length")}
    p.update(gravity=float(params.gravity), cart_friction=friction[0], pole_friction=friction[1])
    s_ref = np.asarray(state.pipeline_state, np.float64)
    for force in (5.0, -12.0, 30.0, 0.0, -30.0):
        state = step(state, jnp.array([force], jnp.float32), params)
        s_ref = reference_step(p, s_ref, force, params.control_period)
        np.testing.assert_allclose(state.pipeline_state, s_ref, rtol=1e-4, atol=1e-5)


def test_force_is_clipped(env, fns):
    reset, step = fns
    state = reset(jax.random.key(1), env.params)
    a = step(state, jnp.array([1e3]), env.params)
    b = step(state, jnp.array([env.params.force_limit]), env.params)
    np.testing.assert_allclose(a.pipeline_state, b.pipeline_state)


def test_linear_model_is_the_jacobian(env):
    model = load_model("cartpole")
    p = env.params
    s0 = jnp.asarray(model.s_star, jnp.float32)
    a0 = jnp.asarray(model.a_star, jnp.float32)
    jac_s = jax.jacobian(lambda s: dynamics(p, s, a0))(s0)
    jac_a = jax.jacobian(lambda a: dynamics(p, s0, a))(a0)
    np.testing.assert_allclose(jac_s, model.A, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(jac_a, model.B, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dynamics(p, s0, a0), 0.0, atol=1e-7)


def test_observation_layout_and_reward(env, fns):
    reset, step = fns
    state = reset(jax.random.key(2), env.params)
    s, e = state.pipeline_state, state.safety_state
    chex.assert_shape(state.obs, (env.observation_size,))
    assert env.observation_size == 9 and env.action_size == 1
    np.testing.assert_allclose(state.obs[:5], [s[0], s[1], np.sin(s[2]), np.cos(s[2]), s[3]])
    np.testing.assert_allclose(state.obs[5:], e)
    nxt = step(state, jnp.array([2.0]), env.params)
    s1 = np.asarray(nxt.pipeline_state, np.float64)
    expected = np.exp(-5.0 * np.linalg.norm(s1 - [0.1, 0, 0, 0])) - 1e-4 * 4.0
    np.testing.assert_allclose(nxt.reward, expected, rtol=1e-5)


def test_vmapped_batch_is_finite(env, batched):
    reset, step, _ = batched
    states = reset(jax.random.split(jax.random.key(4), 64), env.params)
    actions = jax.random.uniform(jax.random.key(5), (64, 1), minval=-30.0, maxval=30.0)
    out = step(states, actions, env.params)
    chex.assert_shape(out.obs, (64, 9))
    chex.assert_tree_all_finite((out.obs, out.reward, out.safety_state))


def test_violation_fires_exactly_at_the_constraints(env, fns):
    reset, step = fns
    state = reset(jax.random.key(0), env.params)
    # Held still (theta = 0) the cart only drifts by x_dot * dt: start 1 mm inside / outside.
    for x0, expected in ((0.5 - 1e-3, 0.0), (0.5 + 1e-3, 1.0), (-0.5 + 1e-3, 0.0)):
        s = jnp.array([x0, 0.0, 0.0, 0.0])
        out = step(state.replace(pipeline_state=s), jnp.zeros(1), env.params)
        assert float(out.violation) == expected, x0
        assert float(out.done) == expected and float(out.truncation) == 0.0
    # theta: from just inside, a pole that falls over the limit within the step.
    for th0, th_dot, expected in ((0.78, 0.0, 0.0), (0.78, 2.0, 1.0), (-0.78, -2.0, 1.0)):
        s = jnp.array([0.0, 0.0, th0, th_dot])
        out = step(state.replace(pipeline_state=s), jnp.zeros(1), env.params)
        th1 = float(out.pipeline_state[2])
        assert float(out.violation) == float(abs(th1) > 0.785) == expected, (th0, th1)


def test_starts_lie_inside_the_envelope(env, rollouts):
    first, _ = rollouts
    e = np.asarray(first.safety_state, np.float64)
    assert np.all(env.envelope.risk(e) <= 1.0 + 1e-5)


def test_envelope_certifies_the_nonlinear_plant(env, rollouts):
    """From 256 starts filling the (shrunk) envelope the clipped safe controller never breaks
    a constraint over a full 500-step episode; the episode ends by truncation exactly at 500."""
    _, states = rollouts
    violations = np.asarray(states.violation)
    assert violations.max() == 0.0, f"{int(violations.max(axis=1).sum())} episodes violate"
    trunc = np.asarray(states.truncation)
    assert np.all(trunc[:, -1] == 1.0) and np.all(trunc[:, :-1] == 0.0)
    assert np.all(np.asarray(states.steps)[:, -1] == env.episode_length)
    chex.assert_tree_all_finite(states.obs)


def test_params_override_and_vmapped_params(env, fns, batched):
    reset, step = fns
    step_params = batched[2]
    far = envs_mjx.make("cartpole", x_goal=0.3)
    assert far.params.x_goal == 0.3 and env.params.x_goal == 0.1
    state = reset(jax.random.key(7), env.params)
    masses = jnp.array([0.1, 0.23, 0.5])
    batch = jax.vmap(lambda m: env.params.replace(pole_mass=m))(masses)
    force = jnp.array([10.0])
    out = step_params(state, force, batch)
    for i, m in enumerate((0.1, 0.23, 0.5)):
        single = step(state, force, env.params.replace(pole_mass=m))
        np.testing.assert_allclose(out.pipeline_state[i], single.pipeline_state, rtol=1e-6)
    assert len({float(x) for x in out.pipeline_state[:, 3]}) == 3
    r_near = step(state, force, env.params).reward
    r_far = step(state, force, far.params).reward
    assert float(r_near) != float(r_far)
