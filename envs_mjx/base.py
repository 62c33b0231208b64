"""The environment API every task follows (Brax's ``Env`` interface plus safety fields).

A task is a ``SafeEnv``: ``reset(rng, params=None) -> EnvState`` and
``step(state, action, params=None) -> EnvState``, pure and jittable, float32. Physical constants
live in the task's ``params`` (a ``flax.struct`` dataclass), so they can be replaced or vmapped
(model mismatch, disturbances, domain randomisation) by passing ``params`` explicitly.

Every state carries the envelope coordinates ``safety_state = s - s_star`` (in the coordinates of
the task's linear model in ``lmi/models``), a ``violation`` flag (a safety constraint is broken:
the episode terminates, no bootstrap) and a ``truncation`` flag (time limit: the critic
bootstraps). ``done = max(violation, truncation)``.

``metrics`` and ``info`` are shared with wrappers (Brax's ``EpisodeWrapper``, ``EvalWrapper``
and ``AutoResetWrapper`` keep their own keys there): a task's ``step`` updates its own keys into
the incoming dicts with ``with_own_keys`` and leaves every other key as it came, so the pytree a
wrapper's ``lax.scan`` carries keeps its structure.
"""

from __future__ import annotations

import abc
import functools
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

try:  # Brax's own classes; where Brax (or the mujoco it imports) is missing, the same interface
    from brax.base import Base
    from brax.envs.base import Env, Wrapper
except ModuleNotFoundError:  # e.g. a GPU image with no Brax/MJX: the ODE tasks need neither
    from envs_mjx.brax_compat import Base, Env, Wrapper


@struct.dataclass
class EnvState(Base):
    """One environment's state (unbatched shapes; vmap adds a leading axis).

    A drop-in for ``brax.envs.base.State``: the same attributes (``pipeline_state``, ``obs``,
    ``reward``, ``done``, ``metrics``, ``info``) and tree methods (``brax.base.Base``), plus the
    safety fields. It does not subclass ``State`` because that would move the extra fields
    after ``info`` and so reorder the pytree leaves (checkpoints and pinned digests hash them).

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


def with_own_keys(
    state: EnvState,
    metrics: dict[str, jax.Array] | None = None,
    info: dict[str, Any] | None = None,
) -> EnvState:
    """``state`` with ``metrics`` and ``info`` updated into (fresh copies of) its dicts.

    The one way a task or wrapper writes the keys it owns: every key it does not name (one a
    wrapper added, e.g. Brax's ``metrics["reward"]`` or ``info["steps"]``) survives unchanged.
    Shapes are whatever the entries have (unbatched or batched alike).
    """
    return state.replace(
        metrics={**state.metrics, **(metrics or {})}, info={**state.info, **(info or {})}
    )


class SafeEnv(Env, abc.ABC):
    """Base class of every task.

    Subclasses set ``name`` and ``params_type``, implement ``reset``/``step`` and the action
    limits, and either set ``model_name`` (a model shipped in ``lmi/models``) or pass their
    ``lmi.LinearModel`` to ``__init__`` (a task of the user's own: docs/adding-a-task.md).
    Attributes available on every instance:
      params: the task's default parameters (``params_type`` instance).
      model: the task's linear model (its ``s_star``, ``a_star`` and safety rows).
      action_low, action_high: (m,) float32 numpy action limits in physical units.
      s_star, a_star: (n,), (m,) float32 numpy equilibrium of the linear model.
    ``observation_size`` and ``action_size`` are read off ``reset`` and the action limits.
    """

    name: ClassVar[str]
    params_type: ClassVar[type]
    model_name: ClassVar[str | None] = None
    # Model parameter name -> params field, where the model's declared uncertain range
    # (``UNCERTAIN`` in lmi/models/<model>.py) names a parameter otherwise (envs_mjx.randomise).
    uncertain_fields: ClassVar[dict[str, str]] = {}

    def __init__(self, params: Any, model: Any = None) -> None:
        from lmi.models import load_model  # numpy only; no cvxpy import

        if model is None and self.model_name is None:
            raise TypeError(
                f"{type(self).__name__}: give the task's lmi.LinearModel (model=...) or set "
                "model_name to a model in lmi/models"
            )
        self.params = params
        self.model = load_model(self.model_name) if model is None else model
        self.s_star = np.asarray(self.model.s_star, dtype=np.float32)
        self.a_star = np.asarray(self.model.a_star, dtype=np.float32)

    @functools.cached_property
    def observation_size(self) -> int:
        """Length of the observation ``reset`` returns (traced for its shape, not run)."""
        return int(jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1])

    @property
    def action_size(self) -> int:
        """m, the length of the action (from the action limits)."""
        return int(np.asarray(self.action_low).shape[-1])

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


class AutoResetWrapper(Wrapper):
    """Resets an episode as soon as it ends, for training (a ``brax.envs.base.Wrapper``).

    After a step that ended an episode, the returned state already holds the next episode's first
    observation, and ``info`` keeps what the transition needs:
      info["final_obs"]: (obs_dim,) observation the step ended in (before the reset),
      info["final_safety_state"]: (n,) its envelope coordinates,
      info["final_metrics"]: the finished episode's metrics (equal to ``metrics`` when not done).
    ``reward``, ``done``, ``violation`` and ``truncation`` describe the transition that was taken,
    so a learner bootstraps from ``final_obs`` with discount ``1 - violation``.

    Unlike Brax's own ``AutoResetWrapper`` (which puts back only ``pipeline_state`` and ``obs``
    of the first reset), the whole episode state restarts from a fresh ``reset``; keys that an
    outer wrapper keeps in ``metrics`` / ``info`` pass through unchanged. Unbatched states: vmap
    the wrapped env for a batch.
    """

    env: SafeEnv

    def __getattr__(self, name: str) -> Any:
        # Before ``__init__`` has set ``env`` (unpickling, copying) there is nothing to forward to.
        if name in ("env", "__setstate__"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, rng: jax.Array, params: Any = None) -> EnvState:
        """Reset; the wrapper's key for later resets is split off ``rng``."""
        rng, reset_rng = jax.random.split(rng)
        state = self.env.reset(reset_rng, params)
        return with_own_keys(state, info=_wrapper_info(rng, state))

    def step(self, state: EnvState, action: jax.Array, params: Any = None) -> EnvState:
        """Step, and where the episode ended, start a fresh one from the wrapper's key."""
        # ``done`` of a just-restarted state describes the transition that ended the last
        # episode; the fresh episode is running (a done inner state would be held as terminal).
        inner = state.replace(
            info={k: v for k, v in state.info.items() if k not in _WRAPPER_KEYS},
            done=jnp.zeros_like(state.done),
        )
        after = self.env.step(inner, action, params)
        rng, reset_rng = jax.random.split(state.info["reset_rng"])
        restarted = self.restart(after.done > 0.5, reset_rng, after, params)
        return with_own_keys(restarted, info=_wrapper_info(rng, after))

    def restart(
        self, ended: jax.Array, reset_rng: jax.Array, after: EnvState, params: Any = None
    ) -> EnvState:
        """``after`` with a fresh episode where ``ended`` (``restart_ended``)."""
        return restart_ended(self.env, ended, reset_rng, after, params)


_WRAPPER_KEYS = ("reset_rng", "final_obs", "final_safety_state", "final_metrics")


def _wrapper_info(rng: jax.Array, state: EnvState) -> dict[str, Any]:
    """The ``AutoResetWrapper``'s info keys: its next reset key and ``state``'s final values."""
    return {
        "reset_rng": rng,
        "final_obs": state.obs,
        "final_safety_state": state.safety_state,
        "final_metrics": state.metrics,
    }


def restart_ended(
    env: SafeEnv, ended: jax.Array, reset_rng: jax.Array, after: EnvState, params: Any = None
) -> EnvState:
    """``restart_where(ended, env.reset(reset_rng, params), after)``, computing the reset only
    when it is used: unbatched under ``lax.cond``; vmapped, by a batching rule that resets the
    whole batch, then picks per member, on the steps where some member ended and skips the
    reset on every other step (plain ``vmap`` would reset every member on every step, which
    made the quadruped's training segment 1.09x slower: ``make bench``'s ``reset`` section).
    The values are the same either way, bit for bit in the cart-pole and quadrotor training
    programs; XLA compiles a reset in its own branch and may round its arithmetic differently
    by an ulp (the quadruped's training numbers changed at that level with this rule).

    ended: () bool (a leading batch axis under vmap); reset_rng: a PRNG key; after: the
    stepped state; params: the task's params or None."""

    def fresh_where_ended(ended, reset_rng, after, params):
        return restart_where(ended, env.reset(reset_rng, params), after)

    @jax.custom_batching.custom_vmap
    def restart(ended, reset_rng, after, params):
        return jax.lax.cond(
            ended, fresh_where_ended, lambda *_: after, ended, reset_rng, after, params
        )

    @restart.def_vmap
    def restart_batch(axis_size, in_batched, ended, reset_rng, after, params):
        def batched(leaf: jax.Array, is_batched: bool) -> jax.Array:
            return leaf if is_batched else jnp.broadcast_to(leaf, (axis_size, *jnp.shape(leaf)))

        args = jax.tree.map(batched, (ended, reset_rng, after, params), tuple(in_batched))
        # Under an outer vmap ``any`` is batched too and the cond becomes a select: the same
        # states, to float rounding, with no reset saved.
        out = jax.lax.cond(jnp.any(args[0]), jax.vmap(fresh_where_ended), lambda *_: args[2], *args)
        return out, jax.tree.map(lambda _: True, out)

    return restart(ended, reset_rng, after, params)


def restart_where(ended: jax.Array, fresh: EnvState, after: EnvState) -> EnvState:
    """``after`` with the episode state replaced by ``fresh``'s where ``ended`` (() bool).

    The physics, ``obs``, ``safety_state``, ``steps`` and the task's own ``metrics`` / ``info``
    keys (those ``fresh``, a new ``reset``, has) restart; ``reward``, ``done``, ``violation``,
    ``truncation`` and every other key keep ``after``'s values (the transition taken).
    """

    def pick(fresh_leaf: jax.Array, after_leaf: jax.Array) -> jax.Array:
        return jnp.where(ended, fresh_leaf, after_leaf)

    def picked(fresh_dict: dict[str, Any], after_dict: dict[str, Any]) -> dict[str, Any]:
        return jax.tree.map(pick, fresh_dict, {k: after_dict[k] for k in fresh_dict})

    restarted = after.replace(
        pipeline_state=jax.tree.map(pick, fresh.pipeline_state, after.pipeline_state),
        obs=pick(fresh.obs, after.obs),
        safety_state=pick(fresh.safety_state, after.safety_state),
        steps=pick(fresh.steps, after.steps),
    )
    return with_own_keys(
        restarted,
        metrics=picked(fresh.metrics, after.metrics),
        info=picked(fresh.info, after.info),
    )
