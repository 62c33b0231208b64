"""Stand-ins for the three Brax classes ``envs_mjx.base`` builds on, used only where Brax (or
the ``mujoco`` that ``brax.base`` imports) is not installed, e.g. an image with a newer jax and
no Brax, MuJoCo or MJX. The pure-JAX ODE tasks (cart-pole, glucose, quadrotor) then run
unchanged; the quadruped (MuJoCo MJX) still needs ``mujoco`` and ``mujoco-mjx``.

Where Brax is installed, ``envs_mjx.base`` uses Brax's own classes and never imports this
module. The stand-ins keep Brax's interface: ``Env`` (the abstract reset / step / sizes /
backend / unwrapped), ``Wrapper`` (forwards to ``env``) and ``Base`` (elementwise tree
arithmetic on a ``flax.struct`` dataclass). A state's pytree is defined by its dataclass
fields alone, so states, checkpoints and digests are the same with either.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp


class Base:
    """``brax.base.Base``'s tree methods for a ``flax.struct`` dataclass (leaf by leaf)."""

    def __add__(self, o: Any) -> Any:
        return jax.tree.map(lambda x, y: x + y, self, o)

    def __sub__(self, o: Any) -> Any:
        return jax.tree.map(lambda x, y: x - y, self, o)

    def __mul__(self, o: Any) -> Any:
        return jax.tree.map(lambda x: x * o, self)

    def __neg__(self) -> Any:
        return jax.tree.map(lambda x: -x, self)

    def __truediv__(self, o: Any) -> Any:
        return jax.tree.map(lambda x: x / o, self)

    def reshape(self, shape: Sequence[int]) -> Any:
        return jax.tree.map(lambda x: x.reshape(shape), self)

    def select(self, o: Any, cond: jax.Array) -> Any:
        return jax.tree.map(lambda x, y: (x.T * cond + y.T * (1 - cond)).T, self, o)

    def slice(self, beg: int, end: int) -> Any:
        return jax.tree.map(lambda x: x[beg:end], self)

    def take(self, i: Any, axis: int = 0) -> Any:
        return jax.tree.map(lambda x: jnp.take(x, i, axis=axis, mode="wrap"), self)

    def concatenate(self, *others: Any, axis: int = 0) -> Any:
        return jax.tree.map(lambda *x: jnp.concatenate(x, axis=axis), self, *others)

    def index_set(self, idx: Any, o: Any) -> Any:
        return jax.tree.map(lambda x, y: x.at[idx].set(y), self, o)

    def index_sum(self, idx: Any, o: Any) -> Any:
        return jax.tree.map(lambda x, y: x.at[idx].add(y), self, o)

    @property
    def T(self) -> Any:  # noqa: N802 (Brax's name)
        return jax.tree.map(lambda x: x.T, self)


class Env(abc.ABC):
    """``brax.envs.base.Env``: the interface for driving training and inference."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> Any:
        """Resets the environment to an initial state."""

    @abc.abstractmethod
    def step(self, state: Any, action: jax.Array) -> Any:
        """Runs one timestep of the environment's dynamics."""

    @property
    @abc.abstractmethod
    def observation_size(self) -> Any:
        """The size of the observation vector returned in step and reset."""

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """The size of the action vector expected by step."""

    @property
    @abc.abstractmethod
    def backend(self) -> str:
        """The physics backend that this env was instantiated with."""

    @property
    def unwrapped(self) -> Env:
        return self


class Wrapper(Env):
    """``brax.envs.base.Wrapper``: wraps an environment, forwarding what it does not change."""

    def __init__(self, env: Env) -> None:
        self.env = env

    def reset(self, rng: jax.Array) -> Any:
        return self.env.reset(rng)

    def step(self, state: Any, action: jax.Array) -> Any:
        return self.env.step(state, action)

    @property
    def observation_size(self) -> Any:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    @property
    def backend(self) -> str:
        return self.unwrapped.backend

    def __getattr__(self, name: str) -> Any:
        if name == "__setstate__":
            raise AttributeError(name)
        return getattr(self.env, name)
