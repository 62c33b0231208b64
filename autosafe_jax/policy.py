"""The stochastic policy pieces shared by every method, and the AutoSafe blend.

``SafetyConstants`` are the envelope matrices and action limits frozen in as constants.
``squashed_gaussian`` draws the learned action ``a_theta``; a method (``autosafe_jax.methods``)
turns it, the envelope state ``e`` and the temperature head into the executed action and its
log-density. ``make_policy`` binds a method and an actor into the notebook-facing pure function
``policy(params, obs, safety_state, key, deterministic) -> (action, extras)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autosafe_jax import safety

if TYPE_CHECKING:
    from autosafe_jax.methods import Method

LOG_2PI = float(np.log(2.0 * np.pi))


class SafetyConstants(NamedTuple):
    """Envelope and limits as float32 arrays (closed over by jitted code).

    P: (n, n), K: (m, n), a_star: (m,), low/high: (m,) action limits,
    t_min/t_max: ERA temperature range, min_keep: floor on ``1 - lam`` in the log-density.
    cbf_G (p, m), cbf_r0 (p,), cbf_R (p, n): the CBF filter's rows ``cbf_G a <= cbf_r0 + cbf_R e``
    (``autosafe_jax.cbf.cbf_rows``); ``None`` for hand-built constants (the filter then only
    clips to the action box). has_envelope: static; False for a task without an envelope
    (``autosafe_jax.tasks.model_free_constants``: P and K are zeros).
    """

    P: jax.Array
    K: jax.Array
    a_star: jax.Array
    low: jax.Array
    high: jax.Array
    t_min: float
    t_max: float
    min_keep: float
    cbf_G: jax.Array | None = None
    cbf_r0: jax.Array | None = None
    cbf_R: jax.Array | None = None
    has_envelope: bool = True


def make_constants(
    envelope: Any,
    low: np.ndarray,
    high: np.ndarray,
    t_min: float = 1.0,
    t_max: float = 25.0,
    min_keep: float = 1e-3,
    cbf_k: float = 0.5,
) -> SafetyConstants:
    """Freeze an ``lmi.Envelope`` and the env's action limits into ``SafetyConstants``.

    The CBF rows (class-K gain ``cbf_k``) are built from the envelope's linear model when it
    has one (``envelope.A`` / ``envelope.B``), else left ``None``.
    """
    from autosafe_jax.cbf import cbf_rows

    f32 = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype=jnp.float32)  # noqa: E731
    rows = (None, None, None)
    if getattr(envelope, "A", None) is not None and getattr(envelope, "B", None) is not None:
        rows = tuple(
            f32(x)
            for x in cbf_rows(
                envelope.A,
                envelope.B,
                envelope.state_rows,
                envelope.state_rhs,
                envelope.a_star,
                cbf_k,
                discrete=envelope.time == "discrete",
            )
        )
    return SafetyConstants(
        P=f32(envelope.P),
        K=f32(envelope.K),
        a_star=f32(envelope.a_star),
        low=f32(low),
        high=f32(high),
        t_min=float(t_min),
        t_max=float(t_max),
        min_keep=float(min_keep),
        cbf_G=rows[0],
        cbf_r0=rows[1],
        cbf_R=rows[2],
    )


def squashed_gaussian(
    mean: jax.Array,
    log_std: jax.Array,
    key: jax.Array,
    low: jax.Array,
    high: jax.Array,
    deterministic: bool | jax.Array = False,
) -> tuple[jax.Array, jax.Array]:
    """Draw ``a_theta = low + (tanh(u) + 1)/2 (high - low)``, ``u ~ N(mean, exp(log_std)^2)``.

    Reparameterised (differentiable in mean and log_std). Deterministic mode uses ``u = mean``.
    mean, log_std: (..., m); low, high: (m,). Returns a_theta (..., m) and its log-density
    log pi_theta(a_theta) (...), including the tanh and scaling Jacobians.
    """
    std = jnp.exp(log_std)
    if deterministic is True:  # no draw at all: the traced graph then has no batch-shaped RNG
        noise = jnp.zeros_like(mean)  # (ONNX export, shape-polymorphic batches)
    else:
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        noise = jnp.where(deterministic, jnp.zeros_like(noise), noise)
    u = mean + std * noise
    squashed = jnp.tanh(u)
    half_range = 0.5 * (high - low)
    a_theta = low + (squashed + 1.0) * half_range
    gauss = -0.5 * (noise**2 + LOG_2PI) - log_std
    # log(1 - tanh(u)^2) written stably: 2 (log 2 - u - softplus(-2u)).
    tanh_jac = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    log_prob = jnp.sum(gauss - tanh_jac - jnp.log(half_range), axis=-1)
    return a_theta, log_prob


def blend(
    a_theta: jax.Array,
    log_prob_theta: jax.Array,
    e: jax.Array,
    temp_head: jax.Array,
    c: SafetyConstants,
) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
    """AutoSafe: ``a = (1 - lam) a_theta + lam a_safe`` with ``lam = ERA(e'Pe, T)``.

    The blend is affine in ``a_theta`` with Jacobian ``(1 - lam) I``, so
    ``log pi_lam(a) = log pi_theta(a_theta) - m log(1 - lam)``; ``1 - lam`` is floored at
    ``c.min_keep`` so the density stays finite at and beyond the envelope boundary.
    a_theta: (..., m), log_prob_theta: (...), e: (..., n), temp_head: (...).
    Returns (action (..., m), log_prob (...), extras with lam, T, risk, a_theta, a_safe).
    """
    T = safety.temperature(temp_head, c.t_min, c.t_max)
    return blend_with_temperature(a_theta, log_prob_theta, e, T, c)


def blend_with_temperature(
    a_theta: jax.Array,
    log_prob_theta: jax.Array,
    e: jax.Array,
    T: jax.Array,
    c: SafetyConstants,
) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
    """``blend`` with the ERA temperature ``T`` (broadcastable to ``e.shape[:-1]``) given."""
    z = safety.risk(c.P, e)
    T = jnp.broadcast_to(T, z.shape)
    lam = safety.era(z, T)
    a_safe = safety.safe_action(c.K, e, c.a_star, c.low, c.high)
    action, log_prob = affine_blend(a_theta, log_prob_theta, a_safe, lam, c.min_keep)
    extras = {"lam": lam, "T": T, "risk": z, "a_theta": a_theta, "a_safe": a_safe}
    return action, log_prob, extras


def blend_actions(a_theta: jax.Array, a_safe: jax.Array, lam: jax.Array) -> jax.Array:
    """``(1 - lam) a_theta + lam a_safe``: a_theta, a_safe (..., m), lam () or (...)."""
    return affine_blend(a_theta, jnp.zeros(()), a_safe, lam, 1.0)[0]


def affine_blend(
    a_theta: jax.Array,
    log_prob_theta: jax.Array,
    a_safe: jax.Array,
    lam: jax.Array,
    min_keep: float,
) -> tuple[jax.Array, jax.Array]:
    """The one blend of AutoSafe, its scheduled variants and AdaLam, with its log-density.

    ``a = (1 - lam) a_theta + lam a_safe`` is affine in ``a_theta`` with Jacobian
    ``(1 - lam) I``, so ``log pi(a) = log pi_theta(a_theta) - m log(1 - lam)``, with ``1 - lam``
    floored at ``min_keep`` (the density stays finite where the safe controller takes over).
    a_theta, a_safe (..., m), log_prob_theta (...), lam () or (...) -> (a (..., m), log_prob (...)).
    """
    lam = jnp.asarray(lam)
    # One ``1 - lam`` for both outputs, taken before the broadcast: XLA's fused kernels, and so
    # the trained numbers' last bits, depend on this order (tests/test_pinned.py).
    keep = 1.0 - lam
    action = keep[..., None] * a_theta + lam[..., None] * a_safe
    m = a_theta.shape[-1]
    log_prob = log_prob_theta - m * jnp.log(jnp.maximum(keep, min_keep))
    return action, log_prob


def policy_action(
    actor: Any,
    method: Method,
    constants: SafetyConstants,
    actor_params: Any,
    features: jax.Array,
    safety_state: jax.Array,
    key: jax.Array,
    deterministic: bool | jax.Array = False,
    method_state: Any = None,
    progress: jax.Array | float = 0.0,
    warmup: tuple[jax.Array, jax.Array] | None = None,
) -> tuple[jax.Array, jax.Array, dict[str, jax.Array], dict[str, jax.Array]]:
    """The policy: actor -> ``a_theta`` -> the method's executed action. Training, exploration
    and ``load_policy`` all act through this one function.

    features (..., d): what the networks see (the env's observation after ``method.observe``);
    safety_state (..., n). ``warmup = (uniform (..., m), warming_up ())`` replaces ``a_theta`` by
    ``uniform`` while ``warming_up`` (the method still composes it, so AutoSafe stays safe).
    ``method_state`` defaults to the method's initial state. Returns (action (..., m),
    log_prob (...), extras with the uniform keys, step metrics).
    """
    mean, log_std, temp_head = actor.apply(actor_params, features)
    a_theta, log_prob = squashed_gaussian(
        mean, log_std, key, constants.low, constants.high, deterministic
    )
    if warmup is not None:
        uniform, warming_up = warmup
        a_theta = jnp.where(warming_up, uniform, a_theta)
    state = method.init_state() if method_state is None else method_state
    return method.compose(
        a_theta,
        log_prob,
        safety_state,
        temp_head,
        constants,
        state,
        jnp.asarray(progress, jnp.float32),
    )


PolicyFn = Callable[[Any, jax.Array, jax.Array, jax.Array, bool], tuple[jax.Array, dict]]
