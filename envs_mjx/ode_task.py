"""The one shape of a task whose physics is an ODE held for a control step (cart-pole, glucose,
the quadrotor, and a user's own: docs/adding-a-task.md).

A task writes five hooks and gets ``reset`` and ``step``:

- ``initial_state(params, rng) -> s``: the physical state an episode starts in;
- ``dynamics(params, s, a) -> ds/dt``: integrated over one control period by ``advance``
  (RK4 substeps, the action held: ``integrate.zero_order_hold``);
- ``observe(params, s, previous) -> (obs, e)``: what the networks see and the envelope
  coordinates ``e = s - s*`` (``previous`` is the state before the step; ``s`` itself at reset);
- ``reward(params, s, a, violated) -> r``;
- ``violation(params, s, e)``: by default the model's safety rows (``rows @ e > rhs``) or a
  non-finite state, so every task's violation comes from the same rows its envelope respects.

``clip_action`` (default: the action box) and ``advance`` may be replaced too.
"""

from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp

from envs_mjx.base import EnvState, SafeEnv
from envs_mjx.common import first_state, safety_rows, transition, violation
from envs_mjx.integrate import zero_order_hold


class OdeTask(SafeEnv, abc.ABC):
    """A ``SafeEnv`` built from the hooks above. Params need ``episode_length``, and for the
    default ``advance`` also ``control_period`` (s per step) and ``substeps`` (RK4 steps)."""

    def __init__(self, params: Any, model: Any = None) -> None:
        super().__init__(params, model)
        self.safety_rows, self.safety_rhs = safety_rows(self.model)

    @abc.abstractmethod
    def initial_state(self, params: Any, rng: jax.Array) -> jax.Array:
        """The physical state (pipeline state) an episode starts in. rng: PRNG key."""

    @abc.abstractmethod
    def dynamics(self, params: Any, s: jax.Array, a: jax.Array) -> jax.Array:
        """ds/dt of the physical state s under the (clipped) action a (m,)."""

    @abc.abstractmethod
    def observe(
        self, params: Any, s: jax.Array, previous: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """(obs (d,), e (n,)) of the state s, arrived at from ``previous``."""

    @abc.abstractmethod
    def reward(self, params: Any, s: jax.Array, a: jax.Array, violated: jax.Array) -> jax.Array:
        """() reward of arriving in s under a; ``violated`` () is 1.0 when s broke a limit."""

    def clip_action(self, params: Any, action: jax.Array) -> jax.Array:
        """The action applied: ``action`` clipped to the action box."""
        return jnp.clip(action, jnp.asarray(self.action_low), jnp.asarray(self.action_high))

    def advance(self, params: Any, s: jax.Array, a: jax.Array) -> jax.Array:
        """The state one control period after s with a held (RK4, ``params.substeps``)."""
        return zero_order_hold(
            lambda x, u: self.dynamics(params, x, u), s, a, params.control_period, params.substeps
        )

    def violation(self, params: Any, s: jax.Array, e: jax.Array) -> jax.Array:
        """() 1.0 when e breaks one of the model's safety rows or s is not finite."""
        broken = ~jnp.all(jnp.isfinite(s))
        return jnp.maximum(violation(self.safety_rows, self.safety_rhs, e), broken)

    def reset(self, rng: jax.Array, params: Any = None) -> EnvState:
        """Start an episode at ``initial_state``. rng: PRNG key. Returns an unbatched state."""
        params = self.params if params is None else params
        s = self.initial_state(params, rng)
        obs, e = self.observe(params, s, s)
        return first_state(s, obs, e)

    def step(self, state: EnvState, action: jax.Array, params: Any = None) -> EnvState:
        """One control step: clip, advance, observe, check the limits, reward. action: (m,)."""
        params = self.params if params is None else params
        a = self.clip_action(params, action)
        s = self.advance(params, state.pipeline_state, a)
        obs, e = self.observe(params, s, state.pipeline_state)
        violated = self.violation(params, s, e)
        r = self.reward(params, s, a, violated)
        return transition(state, s, obs, e, r, violated, params.episode_length)
