"""Fixed-step integrators for the ODE tasks (pure, jittable)."""

from __future__ import annotations

from collections.abc import Callable

import jax


def rk4_step(f: Callable[[jax.Array], jax.Array], s: jax.Array, h: float | jax.Array) -> jax.Array:
    """One classical Runge-Kutta step of ``ds/dt = f(s)`` with step ``h``. s: (n,)."""
    k1 = f(s)
    k2 = f(s + 0.5 * h * k1)
    k3 = f(s + 0.5 * h * k2)
    k4 = f(s + h * k3)
    return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def integrate(
    f: Callable[[jax.Array], jax.Array], s: jax.Array, dt: float | jax.Array, substeps: int
) -> jax.Array:
    """Advance ``ds/dt = f(s)`` by ``dt`` with ``substeps`` RK4 steps (a ``lax.fori_loop``)."""
    h = dt / substeps
    return jax.lax.fori_loop(0, substeps, lambda _, x: rk4_step(f, x, h), s)


def zero_order_hold(
    dynamics: Callable[[jax.Array, jax.Array], jax.Array],
    s: jax.Array,
    a: jax.Array,
    dt: float | jax.Array,
    substeps: int,
) -> jax.Array:
    """Integrate ``ds/dt = dynamics(s, a)`` over one control period with ``a`` held constant."""
    return integrate(lambda x: dynamics(x, a), s, dt, substeps)


__all__ = ["integrate", "rk4_step", "zero_order_hold"]
