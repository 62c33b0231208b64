"""The AutoSafe safety pieces: Safety Evaluation Module, ERA, Safety Correction Module.

All functions are pure, unbatched in the shapes below, and vmap/jit cleanly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def risk(P: jax.Array, e: jax.Array) -> jax.Array:
    """Safety Evaluation Module: ``z = e' P e``. P: (n, n), e: (..., n) -> (...)."""
    return jnp.einsum("...i,ij,...j->...", e, P, e)


def temperature(head: jax.Array, t_min: float, t_max: float) -> jax.Array:
    """Temperature head output (any shape) mapped by tanh into (t_min, t_max)."""
    return t_min + 0.5 * (jnp.tanh(head) + 1.0) * (t_max - t_min)


def era(z: jax.Array, T: jax.Array) -> jax.Array:
    """Exponential Ramping Activation ``lam = (exp(z T) - 1) / (exp(T) - 1)``.

    ``z`` is clipped to [0, 1] first, so ``lam`` is capped at 1 outside the envelope
    (App. D.1.2), ``lam(0) = 0`` and ``lam(1) = 1`` exactly. ``expm1`` keeps small ``z T``
    accurate; T is expected to be >= about 1e-3 (the temperature head guarantees T >= t_min).
    z, T: broadcastable arrays -> lam of the broadcast shape.
    """
    z = jnp.clip(z, 0.0, 1.0)
    return jnp.expm1(z * T) / jnp.expm1(T)


def safe_action(
    K: jax.Array, e: jax.Array, a_star: jax.Array, low: jax.Array, high: jax.Array
) -> jax.Array:
    """Safety Correction Module: ``a_safe = clip(K e + a_star, low, high)``.

    K: (m, n), e: (..., n), a_star/low/high: (m,) -> (..., m).
    """
    return jnp.clip(jnp.einsum("ij,...j->...i", K, e) + a_star, low, high)
