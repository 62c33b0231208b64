"""Soft actor-critic with twin critics, clipped double-Q and Polyak targets, method-agnostic.

``make_agent`` gathers the networks, optimisers, safety constants and method in ``AgentParts``
and returns pure functions bound to them: ``draw`` (the method's policy, reparameterised) and
``update`` (one gradient step on the critic, the optional cost critic, the actor, optionally the
entropy coefficient, then the method's own state). The losses are in ``losses``; each step here
is one small function. Nothing branches on method names; the only method-dependent branch is
the static ``method.cost_critic`` flag, resolved at trace time.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from autosafe_jax.config import TrainConfig
from autosafe_jax.losses import (
    actor_objective,
    cost_critic_target,
    log_alpha_gradient,
    soft_td_target,
    twin_regression_loss,
)
from autosafe_jax.methods import Method, MethodContext
from autosafe_jax.networks import Actor, TwinCritic
from autosafe_jax.policy import SafetyConstants, policy_action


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


class AgentParts(NamedTuple):
    """The static pieces an agent's functions are bound to (``make_agent``)."""

    config: TrainConfig
    method: Method
    constants: SafetyConstants
    actor: Actor
    critic: TwinCritic
    actor_opt: optax.GradientTransformation
    critic_opt: optax.GradientTransformation
    alpha_opt: optax.GradientTransformation
    target_entropy: float


def normalise_action(action: jax.Array, c: SafetyConstants) -> jax.Array:
    """Map physical actions (..., m) into [-1, 1] per dimension for the critic's input."""
    return 2.0 * (action - c.low) / (c.high - c.low) - 1.0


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
    m = int(constants.low.shape[0])
    parts = AgentParts(
        config=config,
        method=method,
        constants=constants,
        actor=Actor(hidden=config.hidden, matmul_dtype=config.matmul_dtype, action_size=m),
        critic=TwinCritic(hidden=config.hidden, matmul_dtype=config.matmul_dtype),
        actor_opt=optax.adam(config.actor_lr),
        critic_opt=optax.adam(config.critic_lr),
        alpha_opt=optax.adam(config.alpha_lr),
        target_entropy=-float(m) if config.target_entropy is None else config.target_entropy,
    )
    return Agent(
        actor=parts.actor,
        critic=parts.critic,
        init=partial(init_agent, parts),
        draw=partial(draw_action, parts),
        update=partial(update_agent, parts),
    )


def init_agent(parts: AgentParts, key: jax.Array, obs_size: int, action_size: int) -> AgentState:
    """Fresh parameters. key: PRNG key; sizes of one observation and one action."""
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((obs_size,), jnp.float32)
    act = jnp.zeros((action_size,), jnp.float32)
    actor_params = parts.actor.init(k_actor, obs)
    critic_params = parts.critic.init(k_critic, obs, act)
    log_alpha = jnp.log(jnp.float32(parts.config.alpha))
    cost_fields: dict[str, Any] = {}
    if parts.method.cost_critic:
        # Its own key (folded in), so the reward critic's initialisation is unchanged.
        cost_params = parts.critic.init(jax.random.fold_in(k_critic, 1), obs, act)
        cost_fields = dict(
            cost_critic_params=cost_params,
            target_cost_critic_params=cost_params,
            cost_critic_opt_state=parts.critic_opt.init(cost_params),
        )
    return AgentState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        actor_opt_state=parts.actor_opt.init(actor_params),
        critic_opt_state=parts.critic_opt.init(critic_params),
        log_alpha=log_alpha,
        alpha_opt_state=parts.alpha_opt.init(log_alpha),
        method_state=parts.method.init_state(),
        **cost_fields,
    )


def draw_action(
    parts: AgentParts,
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
    action, log_prob, extras, _ = policy_action(
        parts.actor,
        parts.method,
        parts.constants,
        actor_params,
        obs,
        safety_state,
        key,
        deterministic,
        method_state,
        progress,
    )
    return action, log_prob, extras


def q_values(parts: AgentParts, critic_params: Any, obs: jax.Array, action: jax.Array) -> jax.Array:
    """(2, ...) both twins' Q for obs (..., d) and physical actions (..., m)."""
    return parts.critic.apply(critic_params, obs, normalise_action(action, parts.constants))


def gradient_step(
    loss_fn: Callable,
    params: Any,
    optimizer: optax.GradientTransformation,
    opt_state: Any,
    has_aux: bool = False,
) -> tuple[Any, Any, Any]:
    """One optimiser step down ``loss_fn`` at ``params``: (new params, new optimiser state,
    the loss's value, with its aux output when ``has_aux``)."""
    value, grads = jax.value_and_grad(loss_fn, has_aux=has_aux)(params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, value


def critic_step(
    parts: AgentParts,
    params: Any,
    opt_state: Any,
    batch: Transition,
    target: jax.Array,
) -> tuple[Any, Any, jax.Array]:
    """Regress a twin critic's Q(obs, action) of ``batch`` on ``target`` (B,): its new params,
    optimiser state and loss. Used for the reward critic and the cost critic alike."""

    def loss(p: Any) -> jax.Array:
        return twin_regression_loss(q_values(parts, p, batch.obs, batch.action), target)

    return gradient_step(loss, params, parts.critic_opt, opt_state)


def cost_critic_step(
    parts: AgentParts, state: AgentState, batch: Transition, next_action: jax.Array
) -> tuple[dict[str, Any], jax.Array]:
    """The cost critic's step (its fields of the new AgentState, and its loss); no fields and
    a zero loss for methods without one."""
    if not parts.method.cost_critic:
        return {}, jnp.float32(0.0)
    gamma = parts.config.gamma
    qc_next = jnp.mean(
        q_values(parts, state.target_cost_critic_params, batch.next_obs, next_action), 0
    )
    target = jax.lax.stop_gradient(cost_critic_target(batch.cost, batch.discount, qc_next, gamma))
    params, opt_state, loss = critic_step(
        parts, state.cost_critic_params, state.cost_critic_opt_state, batch, target
    )
    fields = dict(
        cost_critic_params=params,
        target_cost_critic_params=optax.incremental_update(
            params, state.target_cost_critic_params, parts.config.tau
        ),
        cost_critic_opt_state=opt_state,
    )
    return fields, loss


def actor_step(
    parts: AgentParts,
    state: AgentState,
    batch: Transition,
    key: jax.Array,
    progress: jax.Array | float,
    critic_params: Any,
    cost_critic_params: Any,
) -> tuple[Any, Any, jax.Array, tuple]:
    """The actor's step on the updated critics: new params, optimiser state, loss and
    (log_prob (B,), the policy's extras, the cost critic's value (B,) or zeros)."""
    method, alpha = parts.method, jnp.exp(state.log_alpha)
    cost_weight = jax.lax.stop_gradient(method.cost_weight(state.method_state))

    def loss(params: Any) -> tuple[jax.Array, tuple]:
        action, log_prob, extras = draw_action(
            parts, params, batch.obs, batch.safety_state, key, False, state.method_state, progress
        )
        q = jnp.min(q_values(parts, critic_params, batch.obs, action), 0)
        if method.cost_critic:
            qc = jnp.mean(q_values(parts, cost_critic_params, batch.obs, action), 0)
            return actor_objective(log_prob, q, alpha, qc, cost_weight), (log_prob, extras, qc)
        qc = jnp.zeros(action.shape[:-1], action.dtype)
        return actor_objective(log_prob, q, alpha), (log_prob, extras, qc)

    params, opt_state, (value, aux) = gradient_step(
        loss, state.actor_params, parts.actor_opt, state.actor_opt_state, has_aux=True
    )
    return params, opt_state, value, aux


def alpha_step(parts: AgentParts, state: AgentState, log_prob: jax.Array) -> tuple[Any, Any]:
    """(log_alpha, its optimiser state) after one step toward the target entropy, or as they
    were when ``config.autotune_alpha`` is off. log_prob: (B,) of the actor's fresh actions."""
    if not parts.config.autotune_alpha:
        return state.log_alpha, state.alpha_opt_state
    grad = log_alpha_gradient(log_prob, parts.target_entropy)
    updates, opt_state = parts.alpha_opt.update(grad, state.alpha_opt_state)
    return optax.apply_updates(state.log_alpha, updates), opt_state


def update_agent(
    parts: AgentParts,
    state: AgentState,
    batch: Transition,
    key: jax.Array,
    progress: jax.Array | float = 0.0,
) -> tuple[AgentState, UpdateInfo]:
    """One SAC step on a batch (leading axis B). Critic (and cost critic) first, then actor
    on the new critics, then alpha and the method's state. progress: () in [0, 1]."""
    config, ms = parts.config, state.method_state
    k_next, k_pi = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)
    next_action, next_log_prob, _ = draw_action(
        parts,
        state.actor_params,
        batch.next_obs,
        batch.next_safety_state,
        k_next,
        False,
        ms,
        progress,
    )
    q_next = jnp.min(q_values(parts, state.target_critic_params, batch.next_obs, next_action), 0)
    target = soft_td_target(
        batch.reward, batch.discount, q_next, next_log_prob, alpha, config.gamma
    )
    critic_params, critic_opt_state, critic_loss = critic_step(
        parts, state.critic_params, state.critic_opt_state, batch, target
    )
    cost_fields, cost_critic_loss = cost_critic_step(parts, state, batch, next_action)
    actor_params, actor_opt_state, actor_loss, (log_prob, pi_extras, pi_cost) = actor_step(
        parts, state, batch, k_pi, progress, critic_params, cost_fields.get("cost_critic_params")
    )
    log_alpha, alpha_opt_state = alpha_step(parts, state, log_prob)
    context = MethodContext(
        q=lambda action: jnp.min(q_values(parts, critic_params, batch.obs, action), 0),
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
        target_critic_params=optax.incremental_update(
            critic_params, state.target_critic_params, config.tau
        ),
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        log_alpha=log_alpha,
        alpha_opt_state=alpha_opt_state,
        method_state=parts.method.update_state(ms, context),
        **cost_fields,
    )
    info = UpdateInfo(critic_loss, actor_loss, alpha, -jnp.mean(log_prob), cost_critic_loss)
    return new_state, info
