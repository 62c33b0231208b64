"""Soft actor-critic with twin critics, clipped double-Q and Polyak targets, method-agnostic.

``make_agent`` closes over the networks, the safety constants and the method, and returns pure
functions: ``draw`` (the method's policy, reparameterised) and ``update`` (one gradient step on
critic, actor and optionally the entropy coefficient). Nothing here branches on method names.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from autosafe_jax.config import TrainConfig
from autosafe_jax.methods import Method
from autosafe_jax.networks import Actor, TwinCritic
from autosafe_jax.policy import SafetyConstants, squashed_gaussian


class Transition(NamedTuple):
    """One stored transition (unbatched shapes; the buffer adds a leading axis).

    obs (d,), safety_state (n,), action (m,) executed in physical units, reward () as the learner
    sees it (after the method's shaping), discount () = 1 - violation, next_obs (d,),
    next_safety_state (n,) (the terminal values when the episode ended).
    """

    obs: jax.Array
    safety_state: jax.Array
    action: jax.Array
    reward: jax.Array
    discount: jax.Array
    next_obs: jax.Array
    next_safety_state: jax.Array


@struct.dataclass
class AgentState:
    """Learned variables and their optimiser states."""

    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    log_alpha: jax.Array
    alpha_opt_state: Any


class UpdateInfo(NamedTuple):
    """Scalars from one update."""

    critic_loss: jax.Array
    actor_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array


class Agent(NamedTuple):
    """The pure functions of one configured agent."""

    actor: Actor
    critic: TwinCritic
    init: Callable[[jax.Array, int, int], AgentState]
    draw: Callable[..., tuple[jax.Array, jax.Array, dict[str, jax.Array]]]
    update: Callable[[AgentState, Transition, jax.Array], tuple[AgentState, UpdateInfo]]


def normalise_action(action: jax.Array, c: SafetyConstants) -> jax.Array:
    """Map physical actions (..., m) into [-1, 1] per dimension for the critic's input."""
    return 2.0 * (action - c.low) / (c.high - c.low) - 1.0


def make_agent(config: TrainConfig, method: Method, constants: SafetyConstants) -> Agent:
    """Build the SAC agent for ``method`` with the sizes and rates of ``config``."""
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
        return AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            log_alpha=log_alpha,
            alpha_opt_state=alpha_opt.init(log_alpha),
        )

    def draw(
        actor_params: Any,
        obs: jax.Array,
        safety_state: jax.Array,
        key: jax.Array,
        deterministic: bool | jax.Array = False,
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        """The method's policy: obs (..., d), safety_state (..., n) -> (action, logp, extras)."""
        mean, log_std, temp_head = actor.apply(actor_params, obs)
        a_theta, log_prob = squashed_gaussian(mean, log_std, key, c.low, c.high, deterministic)
        return method.act(a_theta, log_prob, safety_state, temp_head, c)

    def q_values(critic_params: Any, obs: jax.Array, action: jax.Array) -> jax.Array:
        return critic.apply(critic_params, obs, normalise_action(action, c))

    def update(
        state: AgentState, batch: Transition, key: jax.Array
    ) -> tuple[AgentState, UpdateInfo]:
        """One SAC step on a batch (leading axis B). Critic first, then actor on the new critic."""
        k_next, k_pi = jax.random.split(key)
        alpha = jnp.exp(state.log_alpha)

        next_action, next_log_prob, _ = draw(
            state.actor_params, batch.next_obs, batch.next_safety_state, k_next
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

        def actor_loss_fn(params: Any) -> tuple[jax.Array, jax.Array]:
            action, log_prob, _ = draw(params, batch.obs, batch.safety_state, k_pi)
            q = jnp.min(q_values(critic_params, batch.obs, action), 0)
            return jnp.mean(alpha * log_prob - q), log_prob

        (actor_loss, log_prob), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            state.actor_params
        )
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
        new_state = AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target_critic_params,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            log_alpha=log_alpha,
            alpha_opt_state=alpha_opt_state,
        )
        info = UpdateInfo(critic_loss, actor_loss, alpha, -jnp.mean(log_prob))
        return new_state, info

    return Agent(actor=actor, critic=critic, init=init, draw=draw, update=update)
