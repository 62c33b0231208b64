"""A pure functional ring replay buffer (one per seed; vmap adds the seed axis).

Shape follows flashbax: ``init(example, capacity) -> BufferState``, ``add_block``, ``sample``
(explicit key), ``can_sample``. No Python-side counters: position and size live in the state.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class BufferState:
    """Ring storage: every leaf of ``data`` has a leading axis of length ``capacity``.

    position: () int32 slot the next item goes to; size: () int32 number of valid items.
    """

    data: Any
    position: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return int(jax.tree.leaves(self.data)[0].shape[0])


def init(example: Any, capacity: int) -> BufferState:
    """Empty buffer for items shaped like ``example`` (a pytree of arrays)."""
    if capacity < 1:
        raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example
    )
    return BufferState(data=data, position=jnp.int32(0), size=jnp.int32(0))


def add_block(state: BufferState, items: Any) -> BufferState:
    """Write a block of items (every leaf with a leading axis L) at ``position`` in one slice.

    Requires ``capacity % L == 0`` and that every write is a block of the same L, so a block
    never wraps around the end of the ring (``TrainConfig`` checks this).
    """
    length = int(jax.tree.leaves(items)[0].shape[0])
    capacity = state.capacity
    if capacity % length:
        # A block across the ring's end would be moved back by dynamic_update_slice, not wrapped.
        raise ValueError(f"a block of {length} items cannot fill a ring of {capacity} evenly")
    data = jax.tree.map(
        lambda buf, x: jax.lax.dynamic_update_slice_in_dim(buf, x, state.position, 0),
        state.data,
        items,
    )
    return BufferState(
        data=data,
        position=(state.position + length) % capacity,
        size=jnp.minimum(state.size + length, capacity),
    )


def sample(state: BufferState, key: jax.Array, batch_size: int) -> Any:
    """Uniformly sample ``batch_size`` stored items (with replacement). Needs ``size >= 1``.

    Call it on the state returned by ``add_block`` (write, then read): XLA then updates the ring in
    place; reading first makes it copy the whole buffer every step of a scan (measured: 1.1 ms
    per step at 200k x 10 floats).
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf.at[idx].get(mode="promise_in_bounds"), state.data)


def can_sample(state: BufferState, batch_size: int) -> jax.Array:
    """() bool: at least ``batch_size`` items are stored."""
    return state.size >= batch_size
