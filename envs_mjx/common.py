"""Pieces shared by the ODE tasks: safety rows, the first state of an episode, a transition."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.base import EnvState, with_own_keys


def safety_rows(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """The task's real safety constraints ``rows @ e <= rhs`` (not shrunk, no loose rows).

    model: a ``lmi.model.LinearModel``. Returns float32 ``(rows (k, n), rhs (k,))``.
    """
    k = model.safety_rows_count
    k = len(model.state_rhs) if k is None else k
    rows = np.asarray(model.state_rows[:k], dtype=np.float32)
    rhs = np.asarray(model.state_rhs[:k], dtype=np.float32)
    return rows, rhs


def violation(rows: np.ndarray, rhs: np.ndarray, e: jax.Array) -> jax.Array:
    """() float32 1.0 when ``e`` (n,) breaks a row strictly (``rows @ e > rhs``), else 0.0."""
    return jnp.any(jnp.asarray(rows) @ e > jnp.asarray(rhs)).astype(jnp.float32)


def sample_ellipsoid(rng: jax.Array, chol_q: np.ndarray, level: jax.Array | float) -> jax.Array:
    """A point uniform in the ellipsoid ``{e : e' P e <= level}`` with ``Q = P^-1 = L L'``.

    chol_q: (n, n) lower Cholesky factor ``L`` of ``Q``. Returns e (n,) float32.
    """
    n = chol_q.shape[0]
    dir_rng, rad_rng = jax.random.split(rng)
    v = jax.random.normal(dir_rng, (n,))
    v = v / jnp.linalg.norm(v)
    radius = jax.random.uniform(rad_rng) ** (1.0 / n)
    return jnp.sqrt(level) * radius * (jnp.asarray(chol_q, dtype=jnp.float32) @ v)


EPISODE_METRICS = ("episode_return", "episode_length")
"""The metrics every task keeps (running totals of the episode, zero at reset)."""

BRAX_AUTO_RESET_KEY = "first_obs"
"""The ``info`` key of ``brax.envs.wrappers.training.AutoResetWrapper`` (see ``resume``)."""


def first_state(pipeline_state: jax.Array, obs: jax.Array, e: jax.Array) -> EnvState:
    """The ``EnvState`` that starts an episode (zero reward and flags, zero metrics)."""
    zero = jnp.zeros((), jnp.float32)
    return EnvState(
        pipeline_state=pipeline_state,
        obs=obs,
        safety_state=e,
        reward=zero,
        done=zero,
        violation=zero,
        truncation=zero,
        steps=jnp.zeros((), jnp.int32),
        metrics={name: zero for name in EPISODE_METRICS},
        info={},
    )


def resume(state: EnvState, info_keys: tuple[str, ...] = ()) -> EnvState:
    """``state`` with its episode counters restarted where Brax's auto-reset restarted it.

    Brax's ``AutoResetWrapper`` (its ``info["first_obs"]`` marks a state it carries) puts back
    only ``pipeline_state`` and ``obs`` and clears ``done``; ``violation`` / ``truncation`` still
    mark the transition that ended the last episode. Such a state (ended, not done) gets
    ``steps``, the ``EPISODE_METRICS`` and the ``info_keys`` entries (the task's own, zero at
    reset) set to zero. Any other state, and every state without Brax's key (this project's
    ``AutoResetWrapper`` restarts the whole state itself), comes back as it is. Unbatched.
    """
    if BRAX_AUTO_RESET_KEY not in state.info:
        return state
    ended = jnp.maximum(state.violation, state.truncation) > 0.5
    restart = ended & (state.done < 0.5)

    def zero(x: jax.Array) -> jax.Array:
        return jnp.where(restart, jnp.zeros_like(x), x)

    return with_own_keys(
        state.replace(steps=zero(state.steps)),
        metrics={name: zero(state.metrics[name]) for name in EPISODE_METRICS},
        info={key: zero(state.info[key]) for key in info_keys},
    )


def transition(
    state: EnvState,
    pipeline_state: Any,
    obs: jax.Array,
    e: jax.Array,
    reward: jax.Array,
    violated: jax.Array,
    episode_length: int,
    info: dict[str, Any] | None = None,
) -> EnvState:
    """The state after one step: flags (a violation is never also a truncation) and metrics.

    A finished episode is absorbing: when ``state.done`` is already set, ``state`` comes back
    unchanged with zero reward, so stepping a crashed vehicle (as an evaluation without
    auto-reset does) never integrates a tumbling, eventually non-finite state. ``info`` holds
    the task's own new info entries (default none), held likewise. The task's metrics and
    ``info`` are updated into ``state``'s dicts (``with_own_keys``): keys a wrapper keeps there
    come back unchanged. A state an outer auto-reset restarted counts from zero (``resume``).
    """
    state = resume(state)
    steps = state.steps + 1
    truncation = jnp.where(violated > 0.5, 0.0, (steps >= episode_length).astype(jnp.float32))
    reward = jnp.asarray(reward, jnp.float32)
    metrics = {
        "episode_return": state.metrics["episode_return"] + reward,
        "episode_length": steps.astype(jnp.float32),
    }
    after = state.replace(
        pipeline_state=pipeline_state,
        obs=obs,
        safety_state=e,
        reward=reward,
        done=jnp.maximum(violated, truncation),
        violation=violated,
        truncation=truncation,
        steps=steps,
    )
    return hold_terminal(state, with_own_keys(after, metrics=metrics, info=info))


def hold_terminal(state: EnvState, after: EnvState) -> EnvState:
    """``after`` where the episode of ``state`` was still running, else ``state`` itself with
    zero reward (a terminal state is absorbing). Both unbatched ``EnvState`` of one task."""
    ended = state.done > 0.5
    held = state.replace(reward=jnp.zeros_like(state.reward))
    return jax.tree.map(lambda old, new: jnp.where(ended, old, new), held, after)


def safe_rollout(
    env: Any,
    gain: np.ndarray,
    rng: jax.Array,
    params: Any = None,
    length: int | None = None,
) -> tuple[EnvState, EnvState]:
    """One episode from ``env.reset(rng)`` under ``a = clip(K e + a*, low, high)`` (lax.scan).

    env: a ``SafeEnv`` (unwrapped); gain: (m, n) envelope gain ``K``. The scan runs ``length``
    (default ``env.episode_length``) steps and does not stop at a violation: use the stacked
    ``violation`` / ``done`` flags. Returns ``(first_state, states)`` where every leaf of
    ``states`` has a leading time axis of size ``length`` (state after each step). Jittable
    and vmappable over ``rng``; ``gain`` is a constant.
    """
    k = jnp.asarray(gain, jnp.float32)
    a_star = jnp.asarray(env.a_star, jnp.float32)
    low = jnp.asarray(env.action_low, jnp.float32)
    high = jnp.asarray(env.action_high, jnp.float32)
    length = env.episode_length if length is None else length
    first = env.reset(rng, params)

    def body(state: EnvState, _: None) -> tuple[EnvState, EnvState]:
        action = jnp.clip(k @ state.safety_state + a_star, low, high)
        nxt = env.step(state, action, params)
        return nxt, nxt

    _, states = jax.lax.scan(body, first, None, length=length)
    return first, states
