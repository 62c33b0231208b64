"""The baselines on the shared SAC core: each composition rule on hand-made inputs, the CBF
filter against cvxpy, the method-state updates, and a short training run of every method."""

from __future__ import annotations

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax import cbf, safety
from autosafe_jax.config import smoke_config
from autosafe_jax.methods import (
    COST_BUDGET,
    LAM_INIT,
    MethodContext,
    adalam_learned_update,
    adalam_schedule,
    get_method,
    lagrangian_update,
    lyapunov_reward,
    make_adalam,
    method_names,
    temperature_schedule,
)
from autosafe_jax.policy import SafetyConstants
from autosafe_jax.sac import Transition, cost_critic_target, normalise_action
from autosafe_jax.train import make_train


def constants(n: int = 2, m: int = 1) -> SafetyConstants:
    """P = diag(1, 4), K = [[-1, -2]], limits [-3, 3] (as in test_policy)."""
    return SafetyConstants(
        P=jnp.diag(jnp.array([1.0, 4.0][:n])),
        K=-jnp.ones((m, n)) * jnp.array([1.0, 2.0][:n]),
        a_star=jnp.zeros(m),
        low=-3.0 * jnp.ones(m),
        high=3.0 * jnp.ones(m),
        t_min=1.0,
        t_max=25.0,
        min_keep=1e-3,
    )


def act(name, a_theta, e, state=None, progress=0.0, c=None):
    c = constants() if c is None else c
    return get_method(name).act(
        jnp.asarray(a_theta, jnp.float32),
        jnp.float32(-1.0),
        jnp.asarray(e, jnp.float32),
        jnp.float32(0.0),
        c,
        state,
        progress,
    )


# --- composition rules ---------------------------------------------------------------------------


def test_simplex_switches_exactly_at_the_boundary():
    a_theta = [2.0]
    inside, lp_in, x_in = act("simplex", a_theta, [0.0, 0.4999])  # e'Pe = 0.9996
    boundary, lp_b, x_b = act("simplex", a_theta, [0.0, 0.5])  # e'Pe = 1 exactly
    outside, _, x_out = act("simplex", a_theta, [2.0, 0.0])  # e'Pe = 4
    assert np.allclose(inside, a_theta) and float(x_in["intervened"]) == 0.0
    assert np.allclose(boundary, x_b["a_safe"]) and float(x_b["intervened"]) == 1.0
    assert np.allclose(boundary, [-1.0])  # K e = -2 * 0.5
    assert np.allclose(outside, [-2.0]) and float(x_out["intervened"]) == 1.0
    assert float(lp_in) == float(lp_b) == -1.0  # log pi_theta(a_theta) either way


def test_residual_adds_and_clips():
    action, _, extras = act("residual", [1.5], [0.5, 0.25])  # a_safe = -1
    assert np.allclose(extras["a_safe"], [-1.0]) and np.allclose(action, [0.5])
    high, _, _ = act("residual", [2.5], [-1.0, -0.5])  # a_safe = 2 -> 4.5 clipped to 3
    low, _, _ = act("residual", [-2.5], [1.0, 0.5])
    assert np.allclose(high, [3.0]) and np.allclose(low, [-3.0])


@pytest.mark.parametrize(
    "rule, expected",
    [
        ("linear", [LAM_INIT, 0.5 * LAM_INIT, 0.0]),
        ("exp", [LAM_INIT, LAM_INIT * np.exp(-2.5), LAM_INIT * np.exp(-5.0)]),
    ],
)
def test_adalam_schedules_start_middle_end(rule, expected):
    values = [float(adalam_schedule(jnp.float32(p), rule)) for p in (0.0, 0.5, 1.0)]
    np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-7)
    assert values[0] > values[1] > values[2]
    with pytest.raises(ValueError, match="unknown AdaLam schedule"):
        adalam_schedule(jnp.float32(0.0), "cosine")
    with pytest.raises(ValueError, match="unknown AdaLam update rule 'cosine'"):
        make_adalam("cosine")


def test_adalam_blends_with_external_lam_and_observes_it():
    method = get_method("adalam")
    e = [0.5, 0.25]  # a_safe = -1
    action, log_prob, extras = act("adalam", [2.0], e, progress=0.5)
    lam = 0.5 * LAM_INIT
    assert np.isclose(float(extras["lam"]), lam)
    assert np.allclose(action, (1 - lam) * 2.0 + lam * -1.0)
    assert np.isclose(float(log_prob), -1.0 - np.log(1 - lam), rtol=1e-5)
    obs = jnp.ones((3, 5))
    seen = method.observe(obs, method.init_state(), jnp.float32(0.0))
    assert seen.shape == (3, 6) and np.allclose(seen[:, -1], LAM_INIT)
    assert method.obs_extra == 1
    learned = get_method("adalam-learned")
    state = learned.init_state()
    assert np.isclose(float(state["lam"]), LAM_INIT)
    _, _, x = act("adalam-learned", [2.0], e, state={"lam": jnp.float32(0.25)}, progress=0.9)
    assert np.isclose(float(x["lam"]), 0.25)  # the learned lam, not a schedule


def _context(q, a_theta, a_safe, cost_value=None, gamma=0.99):
    B = a_theta.shape[0]
    return MethodContext(
        q=q,
        a_theta=a_theta,
        a_safe=a_safe,
        e=jnp.zeros((B, 2)),
        cost_value=jnp.zeros(B) if cost_value is None else cost_value,
        progress=jnp.float32(0.3),
        gamma=gamma,
    )


@pytest.mark.parametrize("target, direction", [(-1.0, +1.0), (2.0, -1.0)])
def test_adalam_learned_rule_moves_lam_towards_higher_q(target, direction):
    """Hand-made critic Q(a) = -(a - target)^2 with a_theta = 2, a_safe = -1: the best lam is
    1 when the target is a_safe and 0 when it is a_theta."""
    a_theta, a_safe = jnp.full((8, 1), 2.0), jnp.full((8, 1), -1.0)
    ctx = _context(lambda a: -jnp.sum((a - target) ** 2, axis=-1), a_theta, a_safe)
    lam0 = jnp.float32(0.5)
    lam1 = adalam_learned_update({"lam": lam0}, ctx)["lam"]
    assert direction * float(lam1 - lam0) > 0.0
    assert abs(float(lam1 - lam0)) <= 1e-3 + 1e-7
    step = jax.jit(lambda s: adalam_learned_update(s, ctx, lr=1e-2))
    state = {"lam": lam0}
    for _ in range(300):
        state = step(state)
    assert abs(float(state["lam"]) - (1.0 if direction > 0 else 0.0)) < 1e-3  # stays in [0, 1]


def test_lagrangian_multiplier_rises_above_budget_and_falls_below():
    gamma = 0.99
    method = get_method("lagrangian")
    state = method.init_state()
    q = lambda a: jnp.zeros(a.shape[0])  # noqa: E731
    a = jnp.zeros((4, 1))
    over = _context(q, a, a, jnp.full((4,), 10 * COST_BUDGET / (1 - gamma)), gamma)
    under = _context(q, a, a, jnp.zeros(4), gamma)
    up = lagrangian_update(state, over)
    down = lagrangian_update(state, under)
    assert float(method.cost_weight(up)) > float(method.cost_weight(state))
    assert float(method.cost_weight(down)) < float(method.cost_weight(state))
    assert method.cost_critic and not get_method("sac").cost_critic


def test_cost_target_of_a_violation_is_absorbing_and_a_safe_step_bootstraps():
    gamma = 0.99
    cost = jnp.array([1.0, 0.0, 1.0])  # a violation, a safe step, an exit that goes on
    discount = jnp.array([0.0, 1.0, 1.0])
    qc_next = jnp.array([3.0, 2.0, 5.0])  # ignored after the violation
    target = np.asarray(cost_critic_target(cost, discount, qc_next, gamma))
    np.testing.assert_allclose(target, [1.0 / (1.0 - gamma), gamma * 2.0, 1.0 + gamma * 5.0])


def test_lagrangian_cost_critic_learns_from_the_mean_of_its_target_twins():
    """The update's cost-critic loss equals the one computed by hand: from the mean (not the
    max) of the target twins on safe transitions, and ``1 / (1 - gamma)`` on violations."""
    config = smoke_config("cartpole", "lagrangian", batch_size=8)
    trainer = make_train(config)
    agent, c = trainer.init(jax.random.PRNGKey(1)).agent, trainer.constants
    b, key, progress = 8, jax.random.PRNGKey(2), 0.5
    obs = jax.random.normal(key, (b, int(trainer.env.observation_size)))
    e = jnp.zeros((b, trainer.env.safety_size))
    safe = Transition(
        obs=obs,
        safety_state=e,
        action=jnp.zeros((b, 1)),
        reward=jnp.zeros(b),
        discount=jnp.ones(b),
        next_obs=obs[::-1],
        next_safety_state=e,
        cost=jnp.zeros(b),
    )
    # Distinct twins, so that their max and their mean differ.
    agent = agent.replace(
        target_cost_critic_params=jax.tree.map(
            lambda x: x.at[1].multiply(3.0), agent.target_cost_critic_params
        )
    )
    critic = trainer.agent.critic
    q = critic.apply(agent.cost_critic_params, obs, normalise_action(safe.action, c))  # (2, B)

    def loss(target):
        return float(0.5 * jnp.sum(jnp.mean((q - target) ** 2, axis=1)))

    k_next, _ = jax.random.split(key)
    next_action, _, _ = trainer.agent.draw(
        agent.actor_params, safe.next_obs, e, k_next, False, agent.method_state, progress
    )
    q_next = critic.apply(
        agent.target_cost_critic_params, safe.next_obs, normalise_action(next_action, c)
    )
    _, info = trainer.agent.update(agent, safe, key, progress)
    got = float(info.cost_critic_loss)
    np.testing.assert_allclose(got, loss(config.gamma * jnp.mean(q_next, 0)), rtol=1e-5)
    assert abs(got - loss(config.gamma * jnp.max(q_next, 0))) > 1e-3 * got
    violating = safe._replace(discount=jnp.zeros(b), cost=jnp.ones(b))
    _, info = trainer.agent.update(agent, violating, key, progress)
    np.testing.assert_allclose(
        float(info.cost_critic_loss), loss(1.0 / (1.0 - config.gamma)), rtol=1e-5
    )


def test_lyapunov_shaping_rewards_a_decrease_of_v():
    c = constants()
    far, near = jnp.array([0.8, 0.2]), jnp.array([0.1, 0.05])
    towards = lyapunov_reward(jnp.float32(1.0), far, near, c)
    away = lyapunov_reward(jnp.float32(1.0), near, far, c)
    dv = float(safety.risk(c.P, far) - safety.risk(c.P, near))
    assert np.isclose(float(towards), 1.0 + dv) and np.isclose(float(away), 1.0 - dv)
    assert get_method("lyapunov").shape_reward is lyapunov_reward
    shaped = get_method("lyapunov").shape_reward(jnp.float32(1.0), far, near, c, {})
    assert float(shaped) == float(towards)


def test_scheduled_temperatures_and_ablation_blend():
    for rule, mid in (("linear", 13.0), ("exp", 5.0)):
        values = [float(temperature_schedule(jnp.float32(p), 1.0, 25.0, rule)) for p in (0, 0.5, 1)]
        np.testing.assert_allclose(values, [1.0, mid, 25.0], rtol=1e-5)
    _, _, extras = act("autosafe-linear", [2.0], [0.1, 0.1], progress=0.5)
    assert np.isclose(float(extras["T"]), 13.0)
    lam = safety.era(safety.risk(constants().P, jnp.array([0.1, 0.1])), 13.0)
    assert np.isclose(float(extras["lam"]), float(lam))


# --- CBF filter ----------------------------------------------------------------------------------


def _cvxpy_filter(a_theta, G, r, low, high, penalty=None):
    """Reference: the hard QP (penalty None) or the L1-penalised one, in float64."""
    a = cp.Variable(len(a_theta))
    objective = 0.5 * cp.sum_squares(a - a_theta)
    constraints = [a >= low, a <= high]
    if penalty is None:
        constraints.append(G @ a <= r)
    else:
        objective = objective + penalty * cp.sum(cp.pos(G @ a - r))
    cp.Problem(cp.Minimize(objective), constraints).solve(solver=cp.CLARABEL)
    return np.asarray(a.value)


def _random_instance(rng, m, p, feasible=True):
    low, high = -np.ones(m), np.ones(m)
    G = rng.normal(size=(p, m))
    if feasible:
        inner = rng.uniform(-0.8, 0.8, size=m)
        r = G @ inner + rng.uniform(0.0, 0.5, size=p)
    else:
        r = rng.normal(size=p)
        G = np.concatenate([G, -G[:1]])
        r = np.concatenate([r, -r[:1] - 1.0])  # g a <= r0 and -g a <= -r0 - 1: contradictory
    a_theta = rng.uniform(-2.0, 2.0, size=m)
    return a_theta, G, r, low, high


@pytest.mark.parametrize("m", [1, 3])
def test_cbf_filter_matches_cvxpy_on_random_feasible_instances(m):
    rng = np.random.default_rng(m)
    solve = jax.jit(cbf.filter_1d if m == 1 else cbf.filter_qp)
    for _ in range(20):
        a_theta, G, r, low, high = _random_instance(rng, m, p=6)
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        action = np.asarray(solve(f32(a_theta), f32(G), f32(r), f32(low), f32(high)))
        assert np.all(G @ action <= r + 1e-4) and np.all(np.abs(action) <= 1.0 + 1e-6)
        np.testing.assert_allclose(action, _cvxpy_filter(a_theta, G, r, low, high), atol=2e-4)


@pytest.mark.parametrize("m", [1, 3])
def test_cbf_infeasible_instances_use_the_penalised_fallback_and_are_counted(m):
    rng = np.random.default_rng(10 + m)
    # Jitted once: eager calls would trace the solver's loops again on every instance.
    solve = jax.jit(cbf.filter_1d if m == 1 else cbf.filter_qp)
    batched = jax.jit(cbf.cbf_filter)
    for _ in range(10):
        a_theta, G, r, low, high = _random_instance(rng, m, p=4, feasible=False)
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        action = np.asarray(solve(f32(a_theta), f32(G), f32(r), f32(low), f32(high)))
        reference = _cvxpy_filter(a_theta, G, r, low, high, penalty=cbf.PENALTY)
        np.testing.assert_allclose(action, reference, atol=2e-3)
        # through the batched filter (rows r = r0 + R e with R = 0): counted as infeasible
        _, flags = batched(
            f32(np.stack([a_theta, a_theta])),
            jnp.zeros((2, 2)),
            f32(G),
            f32(r),
            jnp.zeros((len(r), 2)),
            f32(low),
            f32(high),
        )
        assert np.all(np.asarray(flags) == 1.0)


def test_cbf_filter_gradients_are_finite_in_multi_d():
    rng = np.random.default_rng(0)
    a_theta, G, r, low, high = _random_instance(rng, 3, p=6)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    grad = jax.grad(lambda a: jnp.sum(cbf.filter_qp(a, f32(G), f32(r), f32(low), f32(high))))(
        f32(a_theta)
    )
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.parametrize("discrete", [False, True])
def test_cbf_rows_are_the_barrier_condition_on_the_linear_model(discrete):
    """``r0 + R e - G a`` equals ``L_f h + L_g h u + k h`` (continuous) or
    ``h(e+) - h(e) + k h(e)`` (discrete), componentwise."""
    rng = np.random.default_rng(1)
    n, m, p, k = 4, 2, 5, 0.5
    A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
    A_s, b_s, a_star = rng.normal(size=(p, n)), rng.uniform(1, 2, size=p), rng.normal(size=m)
    G, r0, R = cbf.cbf_rows(A, B, A_s, b_s, a_star, k, discrete)
    e, a = rng.normal(size=n), rng.normal(size=m)
    u = a - a_star
    h = b_s - A_s @ e
    if discrete:
        expected = (b_s - A_s @ (A @ e + B @ u)) - h + k * h
    else:
        expected = -A_s @ (A @ e + B @ u) + k * h
    np.testing.assert_allclose(r0 + R @ e - G @ a, expected, atol=1e-10)


# --- every method trains -------------------------------------------------------------------------

# One chunk that is the whole run, and a buffer just big enough for it.
SIZES = dict(total_steps=300, chunk_steps=300, buffer_size=300)
# The first 200-step chunk of tests/test_pinned.py's configuration, whose program (for the
# methods pinned there) the session's compile cache then holds once for both files.
PINNED_SIZES = dict(total_steps=600)
_KEYS: dict[str, set[str]] = {}


# The scheduled variants of AutoSafe and AdaLam (Appendix E's ablations) differ from their
# method only in the lam schedule; their runs are slow tests (``make test-slow``), so that the
# suite keeps within its time on two cores.
SCHEDULED_VARIANTS = ("autosafe-linear", "autosafe-exp", "adalam-exp", "adalam-learned")


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.slow) if n in SCHEDULED_VARIANTS else n
        for n in method_names()
    ],
)
def test_every_method_trains_on_cartpole_without_nan(name):
    trainer = make_train(smoke_config("cartpole", name, **PINNED_SIZES))
    state, metrics = jax.jit(trainer.train_chunk)(trainer.init(jax.random.PRNGKey(0)))
    metrics = jax.device_get(metrics)
    assert int(metrics["nan_step"]) == -1 and int(metrics["step"]) == 200
    assert all(np.all(np.isfinite(v)) for v in metrics.values()), metrics
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.agent))
    _KEYS.setdefault("first", set(metrics))
    assert set(metrics) == _KEYS["first"]
    extra = {"infeasible_steps", "correction_mean", "dual", "cost_rate", "intervention_rate"}
    assert extra <= set(metrics)
    method = get_method(name)
    if name == "simplex" or name == "autosafe":
        assert metrics["intervention_rate"] > 0.0  # warm-up's uniform actions leave e'Pe < 1
    if method.cost_critic:
        assert metrics["dual"] > 0.0 and metrics["cost_critic_loss"] > 0.0
    else:
        assert metrics["dual"] == 0.0
    if name.startswith("adalam"):  # decays from 0.99 over the 600 steps (learned: stays)
        assert metrics["lam_mean"] > 0.1 and metrics["intervention_rate"] > 0.0
    if name in ("sac", "lyapunov", "lagrangian"):
        assert metrics["correction_mean"] == 0.0


def test_load_policy_binds_the_checkpointed_method_state(tmp_path):
    """A stateful method (AdaLam, learned lam) round-trips through run + load_policy; the
    notebook policy takes the env's observation and appends lam itself."""
    from autosafe_jax import load_policy
    from autosafe_jax.runner import run

    config = smoke_config("cartpole", "adalam-learned", **SIZES)
    run(config, tmp_path / "run", log=lambda _: None)
    policy = load_policy(tmp_path / "run")
    state = policy.env.reset(jax.random.PRNGKey(3))
    action, extras = policy(state.obs, state.safety_state, jax.random.PRNGKey(4))
    assert action.shape == (1,) and np.isfinite(np.asarray(action)).all()
    lam = float(extras["lam"])
    assert 0.0 <= lam <= 1.0 and lam != float(np.float32(LAM_INIT))  # learned, not the initial one
