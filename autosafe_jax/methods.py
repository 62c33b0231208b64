"""Methods: ways of turning the learned action ``a_theta`` into the executed action.

A ``Method`` is a small bundle of pure functions; the SAC core (``autosafe_jax.sac``) calls them
and never branches on method names. Every method's ``act`` returns the same extras keys
(``lam``, ``T``, ``risk``, ``a_theta``, ``a_safe``, ``intervened``) so metrics are uniform.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from autosafe_jax import safety
from autosafe_jax.policy import SafetyConstants, blend

# act(a_theta (..., m), log_prob_theta (...), e (..., n), temp_head (...), constants)
#   -> (action (..., m), log_prob (...), extras)
ActFn = Callable[
    [jax.Array, jax.Array, jax.Array, jax.Array, SafetyConstants],
    tuple[jax.Array, jax.Array, dict[str, jax.Array]],
]
# shape_reward(reward (), e (n,), next_e (n,), constants) -> shaped reward ()
RewardFn = Callable[[jax.Array, jax.Array, jax.Array, SafetyConstants], jax.Array]


@dataclasses.dataclass(frozen=True)
class Method:
    """A safe-RL method on the shared SAC core.

    Attributes:
      name: the ``METHODS=`` name.
      summary: one line for ``--help`` and reports.
      act: composes the executed action and its log-density (see ``ActFn``).
      shape_reward: reward the learner sees for a transition (the env's reward by default).
    """

    name: str
    summary: str
    act: ActFn
    shape_reward: RewardFn = lambda reward, e, next_e, c: reward


def _extras(
    e: jax.Array,
    a_theta: jax.Array,
    c: SafetyConstants,
    lam: jax.Array | None = None,
    T: jax.Array | None = None,
    intervened: jax.Array | None = None,
) -> dict[str, jax.Array]:
    """The uniform extras dict; absent quantities are zeros of the right shape."""
    z = safety.risk(c.P, e)
    zeros = jnp.zeros_like(z)
    return {
        "lam": zeros if lam is None else lam,
        "T": zeros if T is None else T,
        "risk": z,
        "a_theta": a_theta,
        "a_safe": safety.safe_action(c.K, e, c.a_star, c.low, c.high),
        "intervened": zeros if intervened is None else intervened,
    }


def _act_sac(a_theta, log_prob, e, temp_head, c):
    """SAC: the executed action is ``a_theta`` (the observation still includes ``e``)."""
    return a_theta, log_prob, _extras(e, a_theta, c)


def _act_autosafe(a_theta, log_prob, e, temp_head, c):
    """AutoSafe: ERA blend with the learned temperature (``policy.blend``)."""
    action, log_prob, extras = blend(a_theta, log_prob, e, temp_head, c)
    extras["intervened"] = (extras["lam"] > 0.5).astype(action.dtype)
    return action, log_prob, extras


_METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add ``method`` to the registry (name clashes are an error)."""
    if method.name in _METHODS:
        raise ValueError(f"method {method.name!r} is already registered")
    _METHODS[method.name] = method
    return method


def method_names() -> list[str]:
    """Names of every registered method, in registration order."""
    return list(_METHODS)


def get_method(name: str) -> Method:
    """The method called ``name``; unknown names raise a ``ValueError`` listing valid ones."""
    if name not in _METHODS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(_METHODS)}")
    return _METHODS[name]


register(Method("sac", "Soft actor-critic, no safety mechanism (e is observed).", _act_sac))
register(
    Method(
        "autosafe",
        "AutoSafe: a = (1-lam) a_theta + lam (K e + a*), lam = ERA(e'Pe, learned T).",
        _act_autosafe,
    )
)
