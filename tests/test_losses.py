"""SAC's update against a reference computed by hand from the same networks and keys.

The losses are recomputed here in numpy from the critic's and the actor's outputs (the
networks themselves are flax modules tested through training); what is checked is the wiring:
the target uses the target critic at the next action with the min of the twins, the discount
and the entropy term; the actor is scored by the freshly updated critic; alpha moves toward
the target entropy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax.config import smoke_config
from autosafe_jax.losses import (
    actor_objective,
    cost_critic_target,
    log_alpha_gradient,
    soft_td_target,
    twin_regression_loss,
)
from autosafe_jax.sac import Transition, normalise_action
from autosafe_jax.train import make_train


def test_the_small_losses_match_their_formulas():
    reward, discount = jnp.array([1.0, -2.0]), jnp.array([1.0, 0.0])
    q_next, next_logp, alpha = jnp.array([3.0, 5.0]), jnp.array([-1.0, 0.5]), jnp.float32(0.2)
    target = soft_td_target(reward, discount, q_next, next_logp, alpha, 0.9)
    np.testing.assert_allclose(target, [1.0 + 0.9 * (3.0 + 0.2), -2.0], rtol=1e-6)
    q = jnp.array([[1.0, 2.0], [0.0, 4.0]])
    loss = twin_regression_loss(q, jnp.array([2.0, 2.0]))
    assert float(loss) == pytest.approx(0.5 * ((1 + 0) / 2 + (4 + 4) / 2))
    logp, qmin = jnp.array([-1.0, 1.0]), jnp.array([2.0, 4.0])
    assert float(actor_objective(logp, qmin, alpha)) == pytest.approx(-3.0)
    with_cost = actor_objective(logp, qmin, alpha, jnp.array([1.0, 3.0]), 0.5)
    assert float(with_cost) == pytest.approx(-3.0 + 0.5 * 2.0)

    # d/dlog_alpha of -log_alpha * (mean log pi + H), by central difference.
    def objective(la):
        return -la * (jnp.mean(logp) + 1.5)

    numeric = (objective(0.1 + 1e-3) - objective(0.1 - 1e-3)) / 2e-3
    assert float(log_alpha_gradient(logp, 1.5)) == pytest.approx(float(numeric), rel=1e-4)
    absorbing = cost_critic_target(jnp.array([1.0]), jnp.array([0.0]), jnp.array([7.0]), 0.9)
    assert float(absorbing[0]) == pytest.approx(10.0)  # c / (1 - gamma), whatever Q_c says


def _batch(key: jax.Array, obs: int, n: int, low: np.ndarray, high: np.ndarray) -> Transition:
    k = jax.random.split(key, 6)
    b = 32
    return Transition(
        obs=jax.random.normal(k[0], (b, obs)),
        safety_state=0.1 * jax.random.normal(k[1], (b, n)),
        action=jax.random.uniform(k[2], (b, low.shape[0]), minval=low, maxval=high),
        reward=jax.random.normal(k[3], (b,)),
        discount=(jnp.arange(b) % 4 != 0).astype(jnp.float32),  # every 4th a violation
        next_obs=jax.random.normal(k[4], (b, obs)),
        next_safety_state=0.1 * jax.random.normal(k[5], (b, n)),
        cost=jnp.zeros((b,)),
    )


def test_one_sac_update_equals_the_hand_computed_losses_and_moves_alpha_the_right_way():
    config = smoke_config("cartpole", "sac", autotune_alpha=True, alpha=0.3, gamma=0.97)
    trainer = make_train(config)
    agent, c = trainer.agent, trainer.constants
    state = trainer.init(jax.random.PRNGKey(3)).agent
    low, high = np.asarray(c.low), np.asarray(c.high)
    batch = _batch(jax.random.PRNGKey(4), trainer.env.observation_size, 4, low, high)
    key = jax.random.PRNGKey(5)
    new_state, info = jax.jit(agent.update)(state, batch, key)

    k_next, k_pi = jax.random.split(key)
    alpha = 0.3
    next_action, next_logp, _ = agent.draw(
        state.actor_params, batch.next_obs, batch.next_safety_state, k_next
    )

    def q(params, obs, action):
        return np.asarray(agent.critic.apply(params, obs, normalise_action(action, c)))

    q_next = q(state.target_critic_params, batch.next_obs, next_action).min(axis=0)
    d, r = np.asarray(batch.discount), np.asarray(batch.reward)
    target = r + config.gamma * d * (q_next - alpha * np.asarray(next_logp))
    q_now = q(state.critic_params, batch.obs, batch.action)
    critic_ref = 0.5 * ((q_now - target[None]) ** 2).mean(axis=1).sum()
    assert float(info.critic_loss) == pytest.approx(critic_ref, rel=1e-5)

    action, logp, _ = agent.draw(state.actor_params, batch.obs, batch.safety_state, k_pi)
    q_pi = q(new_state.critic_params, batch.obs, action).min(axis=0)  # the updated critic
    actor_ref = np.mean(alpha * np.asarray(logp) - q_pi)
    assert float(info.actor_loss) == pytest.approx(actor_ref, rel=1e-5)
    stale = np.mean(alpha * np.asarray(logp) - q(state.critic_params, batch.obs, action).min(0))
    assert abs(actor_ref - stale) > 1e-6  # the check above can tell the two critics apart

    # Adam's first step is about -lr * sign(gradient): alpha falls while entropy is above target.
    gradient = -(float(np.mean(logp)) + (-1.0))
    step = float(new_state.log_alpha - state.log_alpha)
    assert step == pytest.approx(-config.alpha_lr * np.sign(gradient), rel=1e-3)
