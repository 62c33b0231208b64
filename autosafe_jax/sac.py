"""Soft actor-critic with twin critics, clipped double-Q and Polyak targets, method-agnostic.

``make_agent`` closes over the networks, the safety constants and the method, and returns pure
functions: ``draw`` (the method's policy, reparameterised) and ``update`` (one gradient step on
critic, optional cost critic, actor, optionally the entropy coefficient, then the method's own
state). Nothing here branches on method names; the only method-dependent branch is the static
``method.cost_critic`` flag, resolved at trace time.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from autosafe_jax.config import TrainConfig
from autosafe_jax.methods import Method, MethodContext
from autosafe_jax.networks import Actor, TwinCritic
from autosafe_jax.policy import SafetyConstants, squashed_gaussian


class Transition(NamedTuple):
    """One stored transition (unbatched shapes; the buffer adds a leading axis).

    obs (d,), safety_state (n,), action (m,) executed in physical units, reward () as the learner
    sees it (after the method's shaping), discount () = 1 - violation, next_obs (d,),
    next_safety_state (n,) (the terminal values when the episode ended), cost () the method's
    per-transition cost (stored for every method; learned from only with a cost critic).
    ``obs`` / ``next_obs`` are what the networks see (``method.observe`` of the env's).
    """

    obs: jax.Array
    safety_state: jax.Array
    action: jax.Array
    reward: jax.Array
    discount: jax.Array
    next_obs: jax.Array
    next_safety_state: jax.Array
    cost: jax.Array


@struct.dataclass
class AgentState:
    """Learned variables and their optimiser states.

    The cost critic's fields are ``None`` unless ``method.cost_critic``; ``method_state`` is
    the method's extra state (``{}`` for most methods).
    """

    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    log_alpha: jax.Array
    alpha_opt_state: Any
    cost_critic_params: Any = None
    target_cost_critic_params: Any = None
    cost_critic_opt_state: Any = None
    method_state: Any = struct.field(default_factory=dict)


class UpdateInfo(NamedTuple):
    """Scalars from one update (cost_critic_loss is 0 without a cost critic)."""

    critic_loss: jax.Array
    actor_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array
    cost_critic_loss: jax.Array


class Agent(NamedTuple):
    """The pure functions of one configured agent."""

    actor: Actor
    critic: TwinCritic
    init: Callable[[jax.Array, int, int], AgentState]
    draw: Callable[..., tuple[jax.Array, jax.Array, dict[str, jax.Array]]]
    update: Callable[..., tuple[AgentState, UpdateInfo]]


def normalise_action(action: jax.Array, c: SafetyConstants) -> jax.Array:
    """Map physical actions (..., m) into [-1, 1] per dimension for the critic's input."""
    return 2.0 * (action - c.low) / (c.high - c.low) - 1.0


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


def make_agent(config: TrainConfig, method: Method, constants: SafetyConstants) -> Agent:
    """Build the SAC agent for ``method`` with the sizes and rates of ``config``.

    A cost critic (``method.cost_critic``) takes the mean of its twins, in its target and in
    the actor's loss: the max of the twins is an overestimate that feeds itself through the
    bootstrap (it made SAC-Lagrangian's critics diverge on one cart-pole seed).
    """
    if method.cost_critic and config.gamma >= 1.0:
        raise ValueError(
            f"{method.name} needs gamma < 1 for its absorbing violation cost, got {config.gamma}"
        )
    actor = Actor(hidden=config.hidden, action_size=int(constants.low.shape[0]))
    critic = TwinCritic(hidden=config.hidden)
    actor_opt = optax.adam(config.actor_lr)
    critic_opt = optax.adam(config.critic_lr)
    alpha_opt = optax.adam(config.alpha_lr)
    m = int(constants.low.shape[0])
    target_entropy = -float(m) if config.target_entropy is None else config.target_entropy
    c = constants

    def init(key: jax.Array, obs_size: int, action_size: int) -> AgentState:
        """Fresh parameters. key: PRNG key; sizes of one observation and one action."""
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((obs_size,), jnp.float32)
        act = jnp.zeros((action_size,), jnp.float32)
        actor_params = actor.init(k_actor, obs)
        critic_params = critic.init(k_critic, obs, act)
        log_alpha = jnp.log(jnp.float32(config.alpha))
        cost_fields: dict[str, Any] = {}
        if method.cost_critic:
            # Its own key (folded in), so the reward critic's initialisation is unchanged.
            cost_params = critic.init(jax.random.fold_in(k_critic, 1), obs, act)
            cost_fields = dict(
                cost_critic_params=cost_params,
                target_cost_critic_params=cost_params,
                cost_critic_opt_state=critic_opt.init(cost_params),
            )
        return AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            log_alpha=log_alpha,
            alpha_opt_state=alpha_opt.init(log_alpha),
            method_state=method.init_state(),
            **cost_fields,
        )

    def draw(
        actor_params: Any,
        obs: jax.Array,
        safety_state: jax.Array,
        key: jax.Array,
        deterministic: bool | jax.Array = False,
        method_state: Any = None,
        progress: jax.Array | float = 0.0,
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        """The method's policy: obs (..., d) as the networks see it, safety_state (..., n) ->
        (action (..., m), logp (...), extras). method_state defaults to its initial value."""
        mean, log_std, temp_head = actor.apply(actor_params, obs)
        a_theta, log_prob = squashed_gaussian(mean, log_std, key, c.low, c.high, deterministic)
        return method.act(a_theta, log_prob, safety_state, temp_head, c, method_state, progress)

    def q_values(critic_params: Any, obs: jax.Array, action: jax.Array) -> jax.Array:
        return critic.apply(critic_params, obs, normalise_action(action, c))

    def update(
        state: AgentState, batch: Transition, key: jax.Array, progress: jax.Array | float = 0.0
    ) -> tuple[AgentState, UpdateInfo]:
        """One SAC step on a batch (leading axis B). Critic (and cost critic) first, then actor
        on the new critics, then alpha and the method's state. progress: () in [0, 1]."""
        k_next, k_pi = jax.random.split(key)
        alpha = jnp.exp(state.log_alpha)
        ms = state.method_state

        next_action, next_log_prob, _ = draw(
            state.actor_params, batch.next_obs, batch.next_safety_state, k_next, False, ms, progress
        )
        q_next = jnp.min(q_values(state.target_critic_params, batch.next_obs, next_action), 0)
        target = batch.reward + config.gamma * batch.discount * (q_next - alpha * next_log_prob)
        target = jax.lax.stop_gradient(target)

        def critic_loss_fn(params: Any) -> jax.Array:
            q = q_values(params, batch.obs, batch.action)  # (2, B)
            return 0.5 * jnp.sum(jnp.mean((q - target[None]) ** 2, axis=1))

        critic_loss, critic_grads = jax.value_and_grad(critic_loss_fn)(state.critic_params)
        critic_updates, critic_opt_state = critic_opt.update(
            critic_grads, state.critic_opt_state, state.critic_params
        )
        critic_params = optax.apply_updates(state.critic_params, critic_updates)

        cost_fields: dict[str, Any] = {}
        cost_critic_loss = jnp.float32(0.0)
        cost_weight = jax.lax.stop_gradient(method.cost_weight(ms))
        if method.cost_critic:
            qc_next = jnp.mean(
                q_values(state.target_cost_critic_params, batch.next_obs, next_action), 0
            )
            cost_target = jax.lax.stop_gradient(
                cost_critic_target(batch.cost, batch.discount, qc_next, config.gamma)
            )

            def cost_loss_fn(params: Any) -> jax.Array:
                qc = q_values(params, batch.obs, batch.action)
                return 0.5 * jnp.sum(jnp.mean((qc - cost_target[None]) ** 2, axis=1))

            cost_critic_loss, cost_grads = jax.value_and_grad(cost_loss_fn)(
                state.cost_critic_params
            )
            cost_updates, cost_opt_state = critic_opt.update(
                cost_grads, state.cost_critic_opt_state, state.cost_critic_params
            )
            cost_params = optax.apply_updates(state.cost_critic_params, cost_updates)
            cost_fields = dict(
                cost_critic_params=cost_params,
                target_cost_critic_params=optax.incremental_update(
                    cost_params, state.target_cost_critic_params, config.tau
                ),
                cost_critic_opt_state=cost_opt_state,
            )

        def cost_value(action: jax.Array) -> jax.Array:
            if not method.cost_critic:
                return jnp.zeros(action.shape[:-1], action.dtype)
            return jnp.mean(q_values(cost_fields["cost_critic_params"], batch.obs, action), 0)

        def actor_loss_fn(params: Any) -> tuple[jax.Array, tuple]:
            action, log_prob, extras = draw(
                params, batch.obs, batch.safety_state, k_pi, False, ms, progress
            )
            q = jnp.min(q_values(critic_params, batch.obs, action), 0)
            loss = alpha * log_prob - q
            qc = cost_value(action)
            if method.cost_critic:
                loss = loss + cost_weight * qc
            return jnp.mean(loss), (log_prob, extras, qc)

        (actor_loss, (log_prob, pi_extras, pi_cost)), actor_grads = jax.value_and_grad(
            actor_loss_fn, has_aux=True
        )(state.actor_params)
        actor_updates, actor_opt_state = actor_opt.update(
            actor_grads, state.actor_opt_state, state.actor_params
        )
        actor_params = optax.apply_updates(state.actor_params, actor_updates)

        log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state
        if config.autotune_alpha:
            entropy_gap = jax.lax.stop_gradient(jnp.mean(log_prob) + target_entropy)
            alpha_grad = -entropy_gap  # d/dlog_alpha of -log_alpha * (log_prob + target)
            alpha_updates, alpha_opt_state = alpha_opt.update(alpha_grad, alpha_opt_state)
            log_alpha = optax.apply_updates(log_alpha, alpha_updates)

        target_critic_params = optax.incremental_update(
            critic_params, state.target_critic_params, config.tau
        )
        context = MethodContext(
            q=lambda action: jnp.min(q_values(critic_params, batch.obs, action), 0),
            a_theta=jax.lax.stop_gradient(pi_extras["a_theta"]),
            a_safe=jax.lax.stop_gradient(pi_extras["a_safe"]),
            e=batch.safety_state,
            cost_value=jax.lax.stop_gradient(pi_cost),
            progress=jnp.asarray(progress, jnp.float32),
            gamma=config.gamma,
        )
        new_state = AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target_critic_params,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            log_alpha=log_alpha,
            alpha_opt_state=alpha_opt_state,
            method_state=method.update_state(ms, context),
            **cost_fields,
        )
        info = UpdateInfo(critic_loss, actor_loss, alpha, -jnp.mean(log_prob), cost_critic_loss)
        return new_state, info

    return Agent(actor=actor, critic=critic, init=init, draw=draw, update=update)
