"""Actor and twin-critic networks (flax.linen), MLPs with ReLU as in Table 1."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """Plain MLP: ReLU after every hidden layer, linear output of size ``out``."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class Actor(nn.Module):
    """Shared trunk with a Gaussian head (mean, log-std) and a temperature head.

    ``__call__(obs (..., d)) -> (mean (..., m), log_std (..., m), temp_head (...))``; the
    temperature head is the raw pre-tanh value (``safety.temperature`` maps it into
    (T_min, T_max)). Methods that do not use it simply ignore it.
    """

    hidden: Sequence[int]
    action_size: int
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        mean = nn.Dense(self.action_size, name="mean")(x)
        raw_log_std = nn.Dense(self.action_size, name="log_std")(x)
        # Smooth squashing into [log_std_min, log_std_max] (as in CleanRL / SpinningUp).
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            jnp.tanh(raw_log_std) + 1.0
        )
        temp_head = nn.Dense(1, name="temperature")(x)[..., 0]
        return mean, log_std, temp_head


class TwinCritic(nn.Module):
    """Two Q networks evaluated as one batched network (``nn.vmap`` over a leading axis of 2).

    ``__call__(obs (..., d), action (..., m)) -> q (2, ...)``.
    """

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        twin = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        return twin(hidden=self.hidden, out=1)(x)[..., 0]
