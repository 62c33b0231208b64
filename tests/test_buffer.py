"""The ring replay buffer (``autosafe_jax.buffer``): wrap-around, block writes, and sampling
only what was written. Every field of an item carries its step number, so an item landing in
the wrong slot, or a field of one item paired with another's, is caught."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax import buffer as replay
from autosafe_jax.config import smoke_config


def item(step: int) -> dict[str, jax.Array]:
    """One transition-like item whose every field encodes ``step`` (steps start at 1, so an
    untouched zero slot never looks like a written item)."""
    return {
        "obs": jnp.array([step, 10 * step, 100 * step], jnp.float32),
        "step": jnp.int32(step),
        "reward": jnp.float32(-0.5 * step),
    }


def block(first: int, length: int) -> dict[str, jax.Array]:
    """Items ``first, first + 1, ..., first + length - 1`` stacked on a leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *[item(first + i) for i in range(length)])


def assert_item_fields_agree(data: dict[str, jax.Array]) -> None:
    """Every slot's fields describe one and the same step."""
    step = np.asarray(data["step"])
    np.testing.assert_array_equal(
        np.asarray(data["obs"]), np.stack([step, 10 * step, 100 * step], -1)
    )
    np.testing.assert_array_equal(np.asarray(data["reward"]), -0.5 * step)


def test_init_is_empty_with_zeroed_storage_of_the_items_shape():
    # An empty buffer: size 0, position 0, leaves of (capacity, *item shape) and item dtype.
    state = replay.init(item(1), 5)
    assert state.capacity == 5 and int(state.size) == 0 and int(state.position) == 0
    assert state.data["obs"].shape == (5, 3) and state.data["step"].dtype == jnp.int32
    assert not bool(replay.can_sample(state, 1))
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        replay.init(item(1), 0)


def test_single_adds_wrap_around_overwriting_the_oldest_in_order():
    # Adding past capacity overwrites the oldest items in insertion order, the size saturates at
    # capacity and the insert position wraps modulo capacity.
    capacity = 6
    state = replay.init(item(1), capacity)
    add = jax.jit(replay.add_block)
    for step in range(1, 15):
        state = add(state, block(step, 1))
        assert int(state.size) == min(step, capacity)
        assert int(state.position) == step % capacity
    # Item s sits in slot (s - 1) % capacity: steps 13, 14 overwrote 7, 8, and 9..12 remain.
    np.testing.assert_array_equal(np.asarray(state.data["step"]), [13, 14, 9, 10, 11, 12])
    assert_item_fields_agree(state.data)


def test_block_add_fills_consecutive_slots_and_wraps_at_the_ring_end():
    # A block of L items goes into L consecutive slots from ``position``; the block that fills the
    # last slots wraps the position to 0, and the next block overwrites the oldest block.
    capacity, length = 12, 4
    state = replay.init(item(1), capacity)
    add = jax.jit(replay.add_block)

    state = add(state, block(1, length))
    np.testing.assert_array_equal(np.asarray(state.data["step"]), [1, 2, 3, 4] + [0] * 8)
    assert int(state.position) == 4 and int(state.size) == 4

    state = add(add(state, block(5, length)), block(9, length))  # fills the ring exactly
    np.testing.assert_array_equal(np.asarray(state.data["step"]), np.arange(1, 13))
    assert int(state.position) == 0 and int(state.size) == capacity

    state = add(state, block(13, length))  # across the wrap point: back to slot 0
    np.testing.assert_array_equal(
        np.asarray(state.data["step"]), [13, 14, 15, 16, 5, 6, 7, 8, 9, 10, 11, 12]
    )
    assert int(state.position) == 4 and int(state.size) == capacity

    state = add(add(state, block(17, length)), block(21, length))  # second lap completes
    np.testing.assert_array_equal(np.asarray(state.data["step"]), np.arange(13, 25))
    assert int(state.position) == 0 and int(state.size) == capacity
    assert_item_fields_agree(state.data)


def test_block_adds_match_the_same_items_added_one_by_one():
    # Writing items in blocks leaves the ring exactly as writing them one at a time.
    capacity, length, total = 8, 4, 20
    blocks = replay.init(item(1), capacity)
    singles = replay.init(item(1), capacity)
    for first in range(1, total + 1, length):
        blocks = replay.add_block(blocks, block(first, length))
    for step in range(1, total + 1):
        singles = replay.add_block(singles, block(step, 1))
    for a, b in zip(jax.tree.leaves(blocks), jax.tree.leaves(singles), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_config_rejects_an_insert_block_that_would_straddle_the_ring_end():
    # add_block needs capacity % L == 0 (a block never straddles the end of the ring); the run's
    # config is where that is enforced.
    with pytest.raises(ValueError, match="insert_block"):
        smoke_config(buffer_size=1010, insert_block=50)


@pytest.mark.parametrize("written", [1, 3, 7])
def test_sampling_a_partly_filled_buffer_returns_only_written_items(written):
    # For a partly filled buffer, sampled items are only ever written ones (never an empty slot),
    # whole (all fields of one item), and over many keys every written item turns up with
    # roughly uniform frequency.
    capacity, batch = 16, 64
    state = replay.init(item(1), capacity)
    for step in range(1, written + 1):
        state = replay.add_block(state, block(step, 1))
    keys = jax.random.split(jax.random.PRNGKey(3), 200)
    samples = jax.jit(jax.vmap(lambda k: replay.sample(state, k, batch)))(keys)
    steps = np.asarray(samples["step"]).ravel()
    assert set(steps.tolist()) == set(range(1, written + 1))
    assert_item_fields_agree(jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), samples))
    counts = np.bincount(steps, minlength=written + 1)[1:]
    expected = steps.size / written
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))


def test_sampling_after_wrap_returns_only_the_newest_capacity_items():
    # Once the ring has wrapped, samples come from the newest ``capacity`` items only (the
    # overwritten ones are gone) and every one of them can be drawn.
    capacity = 8
    state = replay.init(item(1), capacity)
    for first in range(1, 21, 4):  # items 1..20; 13..20 survive
        state = replay.add_block(state, block(first, 4))
    keys = jax.random.split(jax.random.PRNGKey(5), 100)
    samples = jax.vmap(lambda k: replay.sample(state, k, 32))(keys)
    assert set(np.asarray(samples["step"]).ravel().tolist()) == set(range(13, 21))
    assert bool(replay.can_sample(state, capacity)) and not bool(
        replay.can_sample(state, capacity + 1)
    )


def test_a_block_that_would_straddle_the_ring_end_is_refused():
    # capacity 8, blocks of 6: the second block would cross the end of the ring, so none is taken.
    state = replay.init(item(0), 8)
    with pytest.raises(ValueError, match="a block of 6 items cannot fill a ring of 8"):
        replay.add_block(state, block(1, 6))
