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


# --- 4-D actions: the temperature head's gradient and the blended log-density --------------------


def constants_4d(min_keep: float = 1e-3) -> SafetyConstants:
    """A hand-made envelope with n = 3, m = 4: a non-diagonal P, a full K, unequal limits."""
    P = jnp.array([[1.0, 0.2, 0.0], [0.2, 4.0, 0.5], [0.0, 0.5, 2.0]])
    K = jnp.array([[-1.0, -2.0, 0.5], [0.3, -1.0, -1.0], [1.0, 0.0, -2.0], [-0.5, 0.5, 1.0]])
    return SafetyConstants(
        P=P,
        K=K,
        a_star=jnp.array([0.1, -0.2, 0.0, 0.3]),
        low=jnp.array([-3.0, -2.0, -1.0, -4.0]),
        high=jnp.array([3.0, 2.0, 1.5, 4.0]),
        t_min=1.0,
        t_max=25.0,
        min_keep=min_keep,
    )


A_THETA_4D = jnp.array([1.0, -1.5, 0.8, 2.0])


def _risk_np(c: SafetyConstants, e) -> float:
    e = np.asarray(e, np.float64)
    return float(e @ np.asarray(c.P, np.float64) @ e)


def _dlam_dhead_np(z: float, head: float, c: SafetyConstants) -> tuple[float, float]:
    """(lam, d lam / d temp_head) in float64 from the paper's formulas, by hand."""
    z = min(max(z, 0.0), 1.0)
    T = c.t_min + 0.5 * (np.tanh(head) + 1.0) * (c.t_max - c.t_min)
    dT_dhead = 0.5 * (1.0 - np.tanh(head) ** 2) * (c.t_max - c.t_min)
    lam = np.expm1(z * T) / np.expm1(T)
    dlam_dT = (z * np.exp(z * T) * np.expm1(T) - np.expm1(z * T) * np.exp(T)) / np.expm1(T) ** 2
    return lam, dlam_dT * dT_dhead


# States (e, temp_head) whose risk z = e'Pe lies strictly inside (0, 1), lam from ~0.005 to ~0.9.
INTERIOR_STATES = [
    ([0.5, 0.3, 0.2], -1.0),
    ([0.5, 0.3, 0.2], 0.0),
    ([0.1, 0.1, 0.1], -1.0),
    ([0.0, 0.49, 0.0], -1.0),
    ([0.0, 0.49, 0.0], 0.4),
    ([-0.6, 0.2, -0.3], 1.0),
]


@pytest.mark.parametrize("e, head", INTERIOR_STATES)
def test_temperature_head_gradient_inside_the_envelope_is_the_analytic_one(e, head):
    # Where 0 < e'Pe < 1 (so 0 < lam < 1), the executed action and the blended log-density
    # depend on the temperature head: their autodiff gradients are finite, non-zero and equal
    # to the chain rule through T = temperature(head) and lam = ERA(z, T), done by hand.
    c = constants_4d()
    e = jnp.array(e, jnp.float32)
    z = _risk_np(c, e)
    assert 0.0 < z < 1.0
    lam, dlam = _dlam_dhead_np(z, head, c)
    assert 0.0 < lam < 1.0 and dlam < 0.0  # a higher temperature lowers lam inside

    def out(h):
        action, log_prob, _ = blend(A_THETA_4D, jnp.float32(-1.0), e, h, c)
        return jnp.sum(action), log_prob

    (g_action, g_log_prob) = jax.jacfwd(out)(jnp.float32(head))
    a_safe = np.clip(
        np.asarray(c.K) @ np.asarray(e) + np.asarray(c.a_star),
        np.asarray(c.low),
        np.asarray(c.high),
    )
    expected_action = float(np.sum(a_safe - np.asarray(A_THETA_4D))) * dlam
    expected_log_prob = 4.0 * dlam / (1.0 - lam)  # d/dh of -m log(1 - lam)
    for got, want in ((g_action, expected_action), (g_log_prob, expected_log_prob)):
        assert np.isfinite(got) and got != 0.0
        np.testing.assert_allclose(float(got), want, rtol=2e-3, atol=1e-9)


@pytest.mark.parametrize(
    "e",
    [
        [0.0, 0.0, 0.0],  # centre: z = 0, lam = 0 for every T
        [0.0, 0.5, 0.0],  # on the boundary: z = 1, lam = 1 for every T
        [1.0, 1.0, 1.0],  # outside: z is clipped to 1, lam = 1
        [3.0, 0.0, 0.0],
    ],
)
@pytest.mark.parametrize("head", [-1.0, 0.0, 0.4])
def test_temperature_head_gradient_vanishes_where_lam_is_0_or_1(e, head):
    # ERA gives lam(0, T) = 0 and lam(z >= 1, T) = 1 whatever T, so there the temperature head
    # has no effect: the gradients of the action and of the log-density are (numerically) zero.
    # At lam = 1 the float32 ERA quotient leaves a rounding residue (~1e-6, the interior values
    # are ~0.1 to 1); the log-density's is exactly 0 (its 1 - lam is floored at min_keep).
    c = constants_4d()
    e = jnp.array(e, jnp.float32)

    def out(h):
        action, log_prob, extras = blend(A_THETA_4D, jnp.float32(-1.0), e, h, c)
        return jnp.sum(action), log_prob, extras["lam"]

    g_action, g_log_prob, g_lam = jax.jacfwd(out)(jnp.float32(head))
    lam = float(out(jnp.float32(head))[2])
    assert lam in (0.0, 1.0)
    assert abs(float(g_action)) < 2e-5 and abs(float(g_lam)) < 2e-6
    assert float(g_log_prob) == 0.0
    if lam == 0.0:  # at the centre the zero is exact
        assert float(g_action) == 0.0 and float(g_lam) == 0.0


def _actor_setup(e_batch):
    """A SAC agent (real Actor, critic, draw_action) for m = 4 and a batch with given e."""
    from autosafe_jax.config import smoke_config
    from autosafe_jax.losses import actor_objective
    from autosafe_jax.sac import make_agent, normalise_action

    c = constants_4d()
    config = smoke_config("cartpole", "autosafe")
    agent = make_agent(config, get_method("autosafe"), c)
    e = jnp.asarray(e_batch, jnp.float32)
    obs = jnp.concatenate([jnp.sin(jnp.arange(e.shape[0] * 2.0)).reshape(-1, 2), e], axis=-1)
    state = agent.init(jax.random.PRNGKey(0), obs.shape[-1], 4)

    def loss(actor_params):
        action, log_prob, extras = agent.draw(actor_params, obs, e, jax.random.PRNGKey(1), False)
        q = jnp.min(agent.critic.apply(state.critic_params, obs, normalise_action(action, c)), 0)
        return actor_objective(log_prob, q, jnp.float32(config.alpha)), extras["lam"]

    return state.actor_params, jax.jit(loss)


def test_actor_loss_gradient_reaches_the_temperature_head_layer():
    # Through the real Actor, squashed_gaussian, the autosafe Method and the SAC actor loss, the
    # loss's gradient with respect to the temperature head's output layer is finite and non-zero
    # where 0 < lam < 1, and it matches a finite difference of the loss in that layer's bias.
    e = [[0.5, 0.3, 0.2], [0.0, 0.49, 0.0], [-0.6, 0.2, -0.3], [0.0, 0.45, 0.1]]
    params, loss = _actor_setup(e)
    (value, lam), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    assert np.all((np.asarray(lam) > 0.0) & (np.asarray(lam) < 1.0))
    head = grads["params"]["temperature"]
    for g in (head["kernel"], head["bias"]):
        assert np.all(np.isfinite(g)) and float(jnp.max(jnp.abs(g))) > 1e-4

    def loss_at_bias(b):
        p = jax.tree.map(lambda x: x, params)
        p["params"]["temperature"]["bias"] = b
        return loss(p)[0]

    bias, eps = params["params"]["temperature"]["bias"], 1e-2
    fd = (loss_at_bias(bias + eps) - loss_at_bias(bias - eps)) / (2 * eps)
    np.testing.assert_allclose(float(head["bias"][0]), float(fd), rtol=0.05)


def test_actor_loss_has_no_temperature_gradient_where_lam_is_0_or_1():
    # The same loss on a batch at the centre (lam = 0) or outside the envelope (lam = 1): the
    # temperature layer's gradient is zero, while the rest of the actor still learns.
    params, loss = _actor_setup(
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 1.0]]
    )
    (_, lam), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    np.testing.assert_array_equal(np.asarray(lam), [0.0, 0.0, 1.0, 1.0])
    head = grads["params"]["temperature"]
    assert float(jnp.max(jnp.abs(head["kernel"]))) < 1e-6
    assert float(jnp.max(jnp.abs(head["bias"]))) < 1e-6
    assert float(jnp.max(jnp.abs(grads["params"]["mean"]["kernel"]))) > 1e-3


def _composed(method_name: str, e, head: float, progress: float, c: SafetyConstants):
    """The method's executed action as a function of a_theta (e, temp_head, progress fixed),
    and its claimed log-density correction log pi(a) - log pi_theta(a_theta)."""
    method = get_method(method_name)

    def action_of(a_theta):
        return method.act(a_theta, 0.0, e, head, c, None, progress)[0]

    def claimed_correction(a_theta):
        return method.act(a_theta, 0.0, e, head, c, None, progress)[1]

    return action_of, claimed_correction


@pytest.mark.parametrize(
    "method_name, e, head, progress",
    [
        ("autosafe", [0.5, 0.3, 0.2], -1.0, 0.0),
        ("autosafe", [0.0, 0.49, 0.0], 0.4, 0.0),
        ("autosafe", [-0.6, 0.2, -0.3], 1.0, 0.0),
        ("autosafe", [0.0, 0.499, 0.0], -2.0, 0.0),  # lam ~ 0.99
        ("adalam", [0.5, 0.3, 0.2], 0.0, 0.0),  # lam = 0.99
        ("adalam", [2.0, 1.0, 0.0], 0.0, 0.3),  # outside the envelope; a_safe clipped
        ("adalam", [0.1, 0.0, 0.0], 0.0, 0.8),
        ("adalam-exp", [0.0, 0.0, 0.0], 0.0, 0.5),
        ("autosafe-linear", [0.5, 0.3, 0.2], 0.0, 0.2),
    ],
)
def test_blended_log_prob_is_log_prob_theta_minus_log_abs_det_jacobian(
    method_name, e, head, progress
):
    # For m = 4, log pi(a) = log pi_theta(a_theta) - log|det d a / d a_theta|, the Jacobian taken
    # numerically (jacfwd of the whole composition, e fixed), at states with 0 < lam < 1 - min_keep.
    c = constants_4d()
    e = jnp.array(e, jnp.float32)
    action_of, correction = _composed(method_name, e, head, progress, c)
    lam = float(get_method(method_name).act(A_THETA_4D, 0.0, e, head, c, None, progress)[2]["lam"])
    assert 0.0 < lam < 1.0 - c.min_keep
    for a_theta in (A_THETA_4D, jnp.array([-2.5, 1.9, -0.9, -3.0])):
        J = jax.jacfwd(action_of)(a_theta)
        sign, logdet = np.linalg.slogdet(np.asarray(J, np.float64))
        assert sign > 0
        log_prob_theta = -3.7
        _, log_prob, _ = get_method(method_name).act(
            a_theta, log_prob_theta, e, head, c, None, progress
        )
        np.testing.assert_allclose(float(log_prob), log_prob_theta - logdet, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(float(correction(a_theta)), -logdet, rtol=1e-5, atol=1e-4)


def _gaussian_log_density_np(u, mean, log_std) -> float:
    """log N(u; mean, diag(exp(log_std)^2)) in float64."""
    u, mean, log_std = (np.asarray(x, np.float64) for x in (u, mean, log_std))
    std = np.exp(log_std)
    return float(np.sum(-0.5 * ((u - mean) / std) ** 2 - 0.5 * np.log(2 * np.pi) - log_std))


@pytest.mark.parametrize("seed", range(4))
def test_squashed_gaussian_and_blend_log_density_by_change_of_variables_4d(seed):
    # End to end for a 4-D action: squashed_gaussian's log_prob equals the Gaussian log-density
    # of u minus log|det d a_theta / du| (jacfwd + slogdet of the squashing map), and after the
    # AutoSafe blend the returned log_prob equals log N(u) - log|det d action / du| of the whole
    # chain u -> a_theta -> action.
    c = constants_4d()
    mean = jnp.array([0.3, -0.8, 1.1, 0.0])
    log_std = jnp.array([-0.5, 0.2, -1.0, 0.4])
    e, head = jnp.array([0.5, 0.3, 0.2]), jnp.float32(-1.0)
    for key in jax.random.split(jax.random.PRNGKey(seed), 8):
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        a_theta, log_prob_theta = squashed_gaussian(mean, log_std, key, c.low, c.high)

        def squash(u):
            return c.low + (jnp.tanh(u) + 1.0) * 0.5 * (c.high - c.low)

        np.testing.assert_allclose(np.asarray(a_theta), np.asarray(squash(u)), atol=1e-5)
        log_gauss = _gaussian_log_density_np(u, mean, log_std)
        _, logdet_squash = np.linalg.slogdet(np.asarray(jax.jacfwd(squash)(u), np.float64))
        np.testing.assert_allclose(
            float(log_prob_theta), log_gauss - logdet_squash, rtol=1e-5, atol=2e-4
        )

        action, log_prob, extras = blend(a_theta, log_prob_theta, e, head, c)
        assert 0.0 < float(extras["lam"]) < 1.0
        chain = lambda u: blend(squash(u), 0.0, e, head, c)[0]  # noqa: E731
        _, logdet_chain = np.linalg.slogdet(np.asarray(jax.jacfwd(chain)(u), np.float64))
        np.testing.assert_allclose(float(log_prob), log_gauss - logdet_chain, rtol=1e-5, atol=2e-4)
