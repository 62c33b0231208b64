"""The environment API every task follows (Brax's ``Env`` interface plus safety fields).

A task is a ``SafeEnv``: ``reset(rng, params=None) -> EnvState`` and
``step(state, action, params=None) -> EnvState``, pure and jittable, float32. Physical constants
live in the task's ``params`` (a ``flax.struct`` dataclass), so they can be replaced or vmapped
(model mismatch, disturbances, domain randomisation) by passing ``params`` explicitly.

Every state carries the envelope coordinates ``safety_state = s - s_star`` (in the coordinates of
the task's linear model in ``lmi/models``), a ``violation`` flag (a safety constraint is broken:
the episode terminates, no bootstrap) and a ``truncation`` flag (time limit: the critic
bootstraps). ``done = max(violation, truncation)``.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from flax import struct


@struct.dataclass
class EnvState:
    """One environment's state (unbatched shapes; vmap adds a leading axis).

    Attributes:
      pipeline_state: physics state: a flat array for the ODE tasks, ``mjx.Data`` for MJX tasks.
      obs: (obs_dim,) float32 observation (the task's observation with ``safety_state`` appended).
      safety_state: (n,) float32 envelope coordinates ``e = s - s_star``.
      reward: () float32 reward of the last transition.
      done: () float32, 1.0 when the episode ended at the last transition.
      violation: () float32, 1.0 when a safety constraint was broken (true termination).
      truncation: () float32, 1.0 when the time limit was reached without a violation.
      steps: () int32 steps taken in this episode.
      metrics: per-episode running metrics, e.g. ``episode_return`` () float32.
      info: extra per-state data (wrappers keep their keys here).
    """

    pipeline_state: Any
    obs: jax.Array
    safety_state: jax.Array
    reward: jax.Array
    done: jax.Array
    violation: jax.Array
    truncation: jax.Array
    steps: jax.Array
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)


class SafeEnv(Env, abc.ABC):
    """Base class of every task.

    Subclasses set ``name``, ``params_type`` and ``model_name`` and implement ``reset``/``step``.
    Attributes available on every instance:
      params: the task's default parameters (``params_type`` instance).
      action_low, action_high: (m,) float32 numpy action limits in physical units.
      s_star, a_star: (n,), (m,) float32 numpy equilibrium of the linear model.
    """

    name: ClassVar[str]
    params_type: ClassVar[type]
    model_name: ClassVar[str]

    def __init__(self, params: Any) -> None:
        from lmi.models import load_model  # numpy only; no cvxpy import

        self.params = params
        self.model = load_model(self.model_name)
        self.s_star = np.asarray(self.model.s_star, dtype=np.float32)
        self.a_star = np.asarray(self.model.a_star, dtype=np.float32)

    @property
    @abc.abstractmethod
    def action_low(self) -> np.ndarray:
        """(m,) lower action limits."""

    @property
    @abc.abstractmethod
    def action_high(self) -> np.ndarray:
        """(m,) upper action limits."""

    @property
    def safety_size(self) -> int:
        """Dimension n of ``safety_state``."""
        return int(self.s_star.shape[0])

    @property
    def episode_length(self) -> int:
        """Steps per episode (every params dataclass has an ``episode_length`` field)."""
        return int(self.params.episode_length)

    @property
    def backend(self) -> str:
        return "jax"

    @abc.abstractmethod
    def reset(self, rng: jax.Array, params: Any = None) -> EnvState:
        """Start an episode. rng: PRNG key. Returns an unbatched ``EnvState``."""

    @abc.abstractmethod
    def step(self, state: EnvState, action: jax.Array, params: Any = None) -> EnvState:
        """Advance one control step. action: (m,) in physical units (clipped to the limits)."""


class AutoResetWrapper(Env):
    """Resets an episode as soon as it ends, for training.

    After a step that ended an episode, the returned state already holds the next episode's first
    observation, and ``info`` keeps what the transition needs:
      info["final_obs"]: (obs_dim,) observation the step ended in (before the reset),
      info["final_safety_state"]: (n,) its envelope coordinates,
      info["final_metrics"]: the finished episode's metrics (equal to ``metrics`` when not done).
    ``reward``, ``done``, ``violation`` and ``truncation`` describe the transition that was taken,
    so a learner bootstraps from ``final_obs`` with discount ``1 - violation``.
    """

    def __init__(self, env: SafeEnv) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        return self.env.backend

    @property
    def unwrapped(self) -> SafeEnv:
        return self.env

    def reset(self, rng: jax.Array, params: Any = None) -> EnvState:
        """Reset; the wrapper's key for later resets is split off ``rng``."""
        rng, reset_rng = jax.random.split(rng)
        state = self.env.reset(reset_rng, params)
        info = dict(state.info)
        info["reset_rng"] = rng
        info["final_obs"] = state.obs
        info["final_safety_state"] = state.safety_state
        info["final_metrics"] = state.metrics
        return state.replace(info=info)

    def step(self, state: EnvState, action: jax.Array, params: Any = None) -> EnvState:
        """Step, and where the episode ended, start a fresh one from the wrapper's key."""
        wrapper_info = {k: state.info[k] for k in _WRAPPER_KEYS}
        # ``done`` of a just-restarted state describes the transition that ended the last
        # episode; the fresh episode is running (a done inner state would be held as terminal).
        inner = state.replace(
            info={k: v for k, v in state.info.items() if k not in _WRAPPER_KEYS},
            done=jnp.zeros_like(state.done),
        )
        after = self.env.step(inner, action, params)
        rng, reset_rng = jax.random.split(wrapper_info["reset_rng"])
        fresh = self.env.reset(reset_rng, params)
        ended = after.done > 0.5

        def pick(fresh_leaf: jax.Array, after_leaf: jax.Array) -> jax.Array:
            return jnp.where(ended, fresh_leaf, after_leaf)

        restarted = after.replace(
            pipeline_state=jax.tree.map(pick, fresh.pipeline_state, after.pipeline_state),
            obs=pick(fresh.obs, after.obs),
            safety_state=pick(fresh.safety_state, after.safety_state),
            steps=pick(fresh.steps, after.steps),
            metrics=jax.tree.map(pick, fresh.metrics, after.metrics),
            info=jax.tree.map(pick, fresh.info, after.info),
        )
        info = dict(restarted.info)
        info["reset_rng"] = rng
        info["final_obs"] = after.obs
        info["final_safety_state"] = after.safety_state
        info["final_metrics"] = after.metrics
        return restarted.replace(info=info)


_WRAPPER_KEYS = ("reset_rng", "final_obs", "final_safety_state", "final_metrics")
