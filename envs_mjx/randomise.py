"""Plants drawn per episode from a task's declared uncertain range (domain randomisation).

    base = envs_mjx.make("cartpole")
    env = RandomisedPlant(base, declared_ranges(base))
    state = env.reset(key)        # the episode's plant is drawn from key, kept in state.info
    state = env.step(state, a)    # steps with that episode's plant

The range is the one the robust envelope is certified over: ``UNCERTAIN`` in
``lmi/models/<task>.py`` (``lmi.robust.uncertainty``), one home for both. Each reset draws every
uncertain parameter independently and uniformly from its interval (uniform over the box) and
stores the draw in ``state.info["plant"]`` ((k,) float32, in the order of the ranges), so the
draw is part of the env state: vmapped over seeds, checkpointed and restored with it, and an
``AutoResetWrapper`` around this one restarts it with every fresh episode.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from envs_mjx.base import EnvState, SafeEnv, Wrapper, with_own_keys

PLANT_KEY = "plant"


def declared_ranges(env: SafeEnv) -> dict[str, tuple[float, float]]:
    """``{params field: (low, high)}`` of the range ``env``'s linear model declares.

    The model's parameter names map to the env's params fields through the task's
    ``uncertain_fields`` (e.g. glucose's ``n_decay`` is its ``n``; the same name otherwise). A
    task whose model declares no range is a ``ValueError`` saying so."""
    from lmi.robust import uncertainty

    name = getattr(env, "model_name", None)
    if name is None:
        raise ValueError(
            f"task {env.name!r} has no shipped linear model, so no declared uncertain range"
        )
    _, ranges = uncertainty(name)
    rename = dict(getattr(env, "uncertain_fields", {}))
    return {rename.get(k, k): (float(lo), float(hi)) for k, (lo, hi) in ranges.items()}


def check_ranges(params: Any, ranges: Mapping[str, tuple[float, float]]) -> None:
    """One-line ``ValueError`` unless every range names a float field of ``params`` and has
    finite ``low <= high``."""
    fields = {f.name: f for f in dataclasses.fields(params)}
    for name, (low, high) in ranges.items():
        if name not in fields or not isinstance(getattr(params, name), float):
            floats = [n for n in fields if isinstance(getattr(params, n), float)]
            raise ValueError(
                f"uncertain parameter {name!r} is not a float field of "
                f"{type(params).__name__}; expected one of {', '.join(floats)}"
            )
        if not (math.isfinite(low) and math.isfinite(high) and low <= high):
            raise ValueError(f"range of {name!r} is ({low}, {high}); expected finite low <= high")


def draw_plant(key: jax.Array, ranges: Mapping[str, tuple[float, float]]) -> jax.Array:
    """(k,) float32 values uniform in the box of ``ranges`` (k intervals, in their order)."""
    low = jnp.asarray([lo for lo, _ in ranges.values()], jnp.float32)
    high = jnp.asarray([hi for _, hi in ranges.values()], jnp.float32)
    return low + (high - low) * jax.random.uniform(key, low.shape, jnp.float32)


def plant_params(params: Any, ranges: Mapping[str, Any], values: jax.Array) -> Any:
    """``params`` with the fields named in ``ranges`` set to ``values`` (k,)."""
    return params.replace(**{name: values[i] for i, name in enumerate(ranges)})


class RandomisedPlant(Wrapper):
    """A ``SafeEnv`` whose every episode runs on a plant drawn from ``ranges`` (see the module
    docstring). Unbatched states; vmap for a batch. Every other attribute is the env's."""

    env: SafeEnv

    def __init__(self, env: SafeEnv, ranges: Mapping[str, tuple[float, float]]) -> None:
        check_ranges(env.params, ranges)
        super().__init__(env)
        self.ranges = dict(ranges)

    def __getattr__(self, name: str) -> Any:
        if name in ("env", "ranges", "__setstate__"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, rng: jax.Array, params: Any = None) -> EnvState:
        """Draw the episode's plant from ``rng``, then reset the env on it. ``params``: the
        base the draws replace fields of (default the env's)."""
        plant_key, reset_key = jax.random.split(rng)
        values = draw_plant(plant_key, self.ranges)
        base = self.env.params if params is None else params
        state = self.env.reset(reset_key, plant_params(base, self.ranges, values))
        return with_own_keys(state, info={PLANT_KEY: values})

    def step(self, state: EnvState, action: jax.Array, params: Any = None) -> EnvState:
        """Step on the episode's plant (``state.info["plant"]`` over ``params`` or the env's)."""
        base = self.env.params if params is None else params
        plant = plant_params(base, self.ranges, state.info[PLANT_KEY])
        return self.env.step(state, action, plant)
