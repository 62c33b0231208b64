"""Actor and twin-critic networks (flax.linen), MLPs with ReLU as in Table 1.

The hidden layers' products run in ``matmul_dtype``: float32 (the default), or bfloat16
operands with float32 accumulation and float32 parameters, activations and gradients
(``bf16_dot``). The output heads stay float32: they are thin, and bfloat16 is slower there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from autosafe_jax.config import MATMUL_DTYPES


@jax.custom_vjp
def bf16_dot(x: jax.Array, w: jax.Array) -> jax.Array:
    """``x (..., k) @ w (k, n) -> (..., n)`` float32, from bfloat16 operands.

    All three products of a dense layer (this one and the two of its gradient) take bfloat16
    operands and accumulate in float32, which CPUs with AVX512-BF16 or AMX run at about twice
    the float32 rate; parameters, activations and the gradients returned stay float32.
    """
    return _bf16_dot_fwd(x, w)[0]


def _bf16_dot_fwd(x: jax.Array, w: jax.Array) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    return jnp.dot(xb, wb, preferred_element_type=jnp.float32), (xb, wb)


def _bf16_dot_bwd(
    residuals: tuple[jax.Array, jax.Array], grad: jax.Array
) -> tuple[jax.Array, jax.Array]:
    xb, wb = residuals
    gb = grad.astype(jnp.bfloat16)
    contract_n = (((gb.ndim - 1,), (1,)), ((), ()))
    dx = jax.lax.dot_general(gb, wb, contract_n, preferred_element_type=jnp.float32)
    k, n = wb.shape
    # A product contracting both operands' leading (batch) axis misses the CPU's fast bfloat16
    # path; the barrier keeps XLA from folding this explicit transpose back into the product.
    x_t = jax.lax.optimization_barrier(xb.reshape(-1, k).T)
    dw = jnp.dot(x_t, gb.reshape(-1, n), preferred_element_type=jnp.float32)
    return dx, dw


bf16_dot.defvjp(_bf16_dot_fwd, _bf16_dot_bwd)


def hidden_dot_general(matmul_dtype: str) -> Callable[..., jax.Array]:
    """The ``dot_general`` for a hidden ``nn.Dense`` under ``matmul_dtype`` (MATMUL_DTYPES)."""
    if matmul_dtype == "float32":
        return jax.lax.dot_general
    if matmul_dtype != "bfloat16":
        raise ValueError(f"matmul_dtype must be one of {MATMUL_DTYPES}, got {matmul_dtype!r}")

    def dot_general(x, w, dimension_numbers, precision=None, preferred_element_type=None):
        if dimension_numbers != (((x.ndim - 1,), (0,)), ((), ())):
            raise ValueError(f"bf16 dense: unexpected dimension numbers {dimension_numbers}")
        return bf16_dot(x, w)

    return dot_general


class MLP(nn.Module):
    """Plain MLP: ReLU after every hidden layer, linear output of size ``out``."""

    hidden: Sequence[int]
    out: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dot = hidden_dot_general(self.matmul_dtype)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, dot_general=dot)(x))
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
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        x = obs
        dot = hidden_dot_general(self.matmul_dtype)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, dot_general=dot)(x))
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
    matmul_dtype: str = "float32"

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
        return twin(hidden=self.hidden, out=1, matmul_dtype=self.matmul_dtype)(x)[..., 0]
