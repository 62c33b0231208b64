"""ERA, the blended log-density and the method compositions, on hand-made inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax import safety
from autosafe_jax.methods import get_method, method_names
from autosafe_jax.policy import SafetyConstants, blend, squashed_gaussian


def constants(n: int = 2, m: int = 1, min_keep: float = 1e-3) -> SafetyConstants:
    """A small hand-made envelope: P = diag(1, 4), K = [[-1, -2]], limits [-3, 3]."""
    P = jnp.diag(jnp.array([1.0, 4.0][:n]))
    K = -jnp.ones((m, n)) * jnp.array([1.0, 2.0][:n])
    return SafetyConstants(
        P=P,
        K=K,
        a_star=jnp.zeros(m),
        low=-3.0 * jnp.ones(m),
        high=3.0 * jnp.ones(m),
        t_min=1.0,
        t_max=25.0,
        min_keep=min_keep,
    )


def test_era_boundary_values_and_cap():
    T = jnp.array([1.0, 5.0, 25.0])
    assert np.allclose(safety.era(jnp.zeros(3), T), 0.0)
    assert np.allclose(safety.era(jnp.ones(3), T), 1.0, atol=1e-6)
    # capped at 1 beyond the envelope, 0 for (impossible) negative risk
    assert np.allclose(safety.era(jnp.full(3, 7.0), T), 1.0, atol=1e-6)
    assert np.allclose(safety.era(jnp.full(3, -1.0), T), 0.0)


def test_era_monotone_in_z_and_steeper_for_larger_T():
    z = jnp.linspace(0.0, 1.0, 201)
    for T in (1.0, 3.0, 10.0, 25.0):
        lam = safety.era(z, T)
        assert np.all(np.diff(np.asarray(lam)) > 0)
    # a higher T keeps lam small for most z and rises only near the boundary (paper section 3.4)
    lam_low, lam_high = safety.era(z, 2.0), safety.era(z, 20.0)
    inside = np.asarray(z) < 0.95
    assert np.all(np.asarray(lam_high)[inside][1:] < np.asarray(lam_low)[inside][1:])


def test_era_is_finite_and_accurate_for_tiny_z():
    lam = safety.era(jnp.float32(1e-7), jnp.float32(25.0))
    expected = np.expm1(1e-7 * 25.0) / np.expm1(25.0)
    assert np.isfinite(lam) and abs(float(lam) - expected) / expected < 1e-3


def test_temperature_head_range():
    T = safety.temperature(jnp.array([-1e3, 0.0, 1e3]), 1.0, 25.0)
    assert np.allclose(T, [1.0, 13.0, 25.0])


def test_safe_action_is_linear_feedback_clipped():
    c = constants()
    e = jnp.array([[0.5, 0.25], [10.0, 0.0]])
    a = safety.safe_action(c.K, e, c.a_star, c.low, c.high)
    assert np.allclose(a[0], [-1.0]) and np.allclose(a[1], [-3.0])


def test_blend_weights_at_centre_and_boundary():
    c = constants()
    a_theta = jnp.array([2.0])
    e_centre = jnp.zeros(2)
    e_boundary = jnp.array([0.0, 0.5])  # e'Pe = 4 * 0.25 = 1
    a0, _, x0 = blend(a_theta, jnp.float32(0.0), e_centre, jnp.float32(0.0), c)
    a1, _, x1 = blend(a_theta, jnp.float32(0.0), e_boundary, jnp.float32(0.0), c)
    assert np.allclose(a0, a_theta) and float(x0["lam"]) == 0.0
    assert np.allclose(a1, x1["a_safe"], atol=1e-5) and np.isclose(float(x1["lam"]), 1.0)


def _blended_action_of_u(u, e, temp_head, c):
    """The executed AutoSafe action (1-D) as a function of the pre-tanh Gaussian value u."""
    a_theta = c.low + (jnp.tanh(u) + 1.0) * 0.5 * (c.high - c.low)
    action, _, _ = blend(a_theta, jnp.float32(0.0), e, temp_head, c)
    return action[0]


@pytest.mark.parametrize("e", [[0.2, 0.1], [0.7, 0.35], [0.0, 0.0]])
def test_blended_log_prob_matches_numerical_density(e):
    """exp(log_prob) equals N(u) / |da/du| with da/du by autodiff of the action map, and it is
    the density of the sampled actions (its integral matches their empirical CDF)."""
    c = constants()
    e = jnp.array(e, jnp.float32)
    mean, log_std, temp_head = jnp.array([0.3]), jnp.array([-0.5]), jnp.float32(0.4)
    std = float(np.exp(-0.5))

    def sampled(key):
        a_theta, lp = squashed_gaussian(mean, log_std, key, c.low, c.high)
        action, log_prob, _ = blend(a_theta, lp, e, temp_head, c)
        u = mean[0] + std * jax.random.normal(key, mean.shape)[0]
        return action[0], log_prob, u

    actions, log_probs, us = jax.vmap(sampled)(jax.random.split(jax.random.PRNGKey(0), 20000))
    da_du = jax.vmap(jax.grad(lambda u: _blended_action_of_u(u, e, temp_head, c)))(us[:256])
    gauss = np.exp(-0.5 * ((us[:256] - 0.3) / std) ** 2) / (std * np.sqrt(2 * np.pi))
    np.testing.assert_allclose(np.exp(log_probs[:256]), gauss / np.abs(da_du), rtol=2e-3)

    order = np.argsort(np.asarray(actions))
    a_sorted = np.asarray(actions, np.float64)[order]
    p_sorted = np.exp(np.asarray(log_probs, np.float64)[order])
    model_cdf = np.concatenate(
        [[0.0], np.cumsum(0.5 * (p_sorted[1:] + p_sorted[:-1]) * np.diff(a_sorted))]
    )
    empirical_cdf = np.arange(len(a_sorted)) / (len(a_sorted) - 1)
    assert np.max(np.abs(model_cdf - empirical_cdf)) < 0.02
    assert abs(model_cdf[-1] - 1.0) < 0.02


@pytest.mark.parametrize("scale", [0.99, 1.0, 1.01, 3.0, 100.0])
def test_losses_and_gradients_finite_at_and_beyond_boundary(scale):
    """The blended log-density and its gradient stay finite where lam -> 1 (clamped)."""
    c = constants()
    e = jnp.array([0.0, 0.5 * scale])

    def objective(params):
        mean, log_std, temp_head = params
        a_theta, lp = squashed_gaussian(mean, log_std, jax.random.PRNGKey(1), c.low, c.high)
        action, log_prob, extras = blend(a_theta, lp, e, temp_head, c)
        return jnp.sum(action**2) + 0.1 * log_prob + extras["lam"]

    params = (jnp.array([0.2]), jnp.array([-1.0]), jnp.float32(0.3))
    value, grads = jax.value_and_grad(objective)(params)
    assert np.isfinite(value)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_log_prob_floor_bounds_the_correction():
    c = constants(min_keep=1e-3)
    a_theta, lp = jnp.array([1.0]), jnp.float32(-1.0)
    _, log_prob, _ = blend(a_theta, lp, jnp.array([0.0, 10.0]), jnp.float32(0.0), c)
    assert np.isclose(float(log_prob), -1.0 - np.log(1e-3), rtol=1e-5)


def test_sac_method_is_identity_and_registry_errors():
    c = constants()
    act = get_method("sac").act
    a_theta = jnp.array([1.5])
    action, log_prob, extras = act(a_theta, jnp.float32(-2.0), jnp.array([0.0, 10.0]), 0.0, c)
    assert np.allclose(action, a_theta) and float(log_prob) == -2.0
    assert float(extras["lam"]) == 0.0
    assert {"sac", "autosafe"} <= set(method_names())
    with pytest.raises(ValueError, match="unknown method 'nope'.*autosafe"):
        get_method("nope")


def test_every_method_returns_uniform_extras():
    c = constants()
    keys = None
    for name in method_names():
        _, _, extras = get_method(name).act(jnp.array([0.5]), 0.0, jnp.array([0.1, 0.1]), 0.0, c)
        keys = set(extras) if keys is None else keys
        assert set(extras) == keys == {"lam", "T", "risk", "a_theta", "a_safe", "intervened"}
