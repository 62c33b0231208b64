"""SAC's losses and targets as small pure functions of arrays (no networks, no optimisers).

Shapes: B is the batch; twin critics stack their two heads on a leading axis of 2. The
networks and the gradient steps that use these live in ``sac``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def soft_td_target(
    reward: jax.Array,
    discount: jax.Array,
    q_next: jax.Array,
    next_log_prob: jax.Array,
    alpha: jax.Array,
    gamma: float,
) -> jax.Array:
    """(B,) soft Bellman target ``r + gamma d (Q'(s', a') - alpha log pi(a'|s'))``, no gradient
    flowing through it. reward, discount (1 - violation), q_next (the min of the target twins),
    next_log_prob: (B,); alpha: ()."""
    target = reward + gamma * discount * (q_next - alpha * next_log_prob)
    return jax.lax.stop_gradient(target)


def cost_critic_target(
    cost: jax.Array, discount: jax.Array, qc_next: jax.Array, gamma: float
) -> jax.Array:
    """(B,) bootstrap target of the cost critic: ``c + gamma Q_c(s', a')`` while the episode
    runs; a violation (``discount`` 0) is absorbing, a state that keeps costing ``c`` forever,
    so its target is ``c / (1 - gamma)``. Without that a violation would cost one step only,
    and crashing at once would look cheaper than returning to the envelope.
    cost, discount, qc_next: (B,) (qc_next: the mean of the target twins, no entropy term)."""
    absorbing = cost / (1.0 - gamma)
    return cost + gamma * (discount * qc_next + (1.0 - discount) * absorbing)


def twin_regression_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """() half the summed mean squared error of both twins: q (2, B) against target (B,)."""
    return 0.5 * jnp.sum(jnp.mean((q - target[None]) ** 2, axis=1))


def actor_objective(
    log_prob: jax.Array,
    q: jax.Array,
    alpha: jax.Array,
    cost_value: jax.Array | None = None,
    cost_weight: jax.Array | float = 0.0,
) -> jax.Array:
    """() the policy loss ``mean(alpha log pi - Q [+ w Q_c])``: log_prob, q (the min of the
    twins) and cost_value (the cost critic's mean, or None without one): (B,); alpha,
    cost_weight (the method's multiplier, no gradient): ()."""
    loss = alpha * log_prob - q
    if cost_value is not None:
        loss = loss + cost_weight * cost_value
    return jnp.mean(loss)


def log_alpha_gradient(log_prob: jax.Array, target_entropy: float) -> jax.Array:
    """() the gradient of ``-log_alpha (log pi + H_target)`` (averaged over the batch) with
    respect to log_alpha: it lowers alpha while the policy's entropy exceeds the target.
    log_prob: (B,)."""
    return -jax.lax.stop_gradient(jnp.mean(log_prob) + target_entropy)


__all__ = [
    "actor_objective",
    "cost_critic_target",
    "log_alpha_gradient",
    "soft_td_target",
    "twin_regression_loss",
]
