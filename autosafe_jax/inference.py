"""The trained policy as a pure function, importable without the trainer.

    from autosafe_jax import load_policy
    policy = load_policy("runs/cartpole/autosafe")          # bound to seed 0's weights
    action, extras = policy(obs, safety_state, key, True)   # extras: lam, T, risk, a_theta, a_safe

``make_policy(config)`` gives the unbound ``policy(params, obs, safety_state, key,
deterministic) -> (action, extras)`` for any method's config. ``obs`` is always the env's
observation; a method that appends features for its networks (AdaLam's lam) does so inside.
Stateful methods are bound to a method state and a training progress: ``load_policy`` uses the
state checkpointed with the weights (AdaLam's learned lam) and progress 1 (the schedules' final
values: AdaLam's scheduled lam, the temperature ablations' T); ``make_policy`` defaults to the
initial state and progress 1.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from autosafe_jax.ckpt_digest import usable_steps
from autosafe_jax.config import TrainConfig, read_run_config
from autosafe_jax.methods import method_of
from autosafe_jax.networks import Actor
from autosafe_jax.policy import PolicyFn, policy_action
from autosafe_jax.tasks import build_task, make_env


def make_policy(
    config: TrainConfig, method_state: Any = None, progress: float = 1.0
) -> tuple[PolicyFn, Any, Any]:
    """The method's pure policy for ``config`` and the (env, constants) it closes over.

    ``policy(params, obs (..., d), safety_state (..., n), key, deterministic)`` returns
    ``(action (..., m), extras)`` with ``extras`` = lam, T, risk, a_theta, a_safe (+ intervened).
    ``method_state`` (default: the method's initial state) and ``progress`` in [0, 1] (default
    1, the end of training) are bound for stateful or scheduled methods.
    """
    method = method_of(config)
    env, constants = build_task(config, method.needs_envelope)
    actor = Actor(
        hidden=config.hidden, matmul_dtype=config.matmul_dtype, action_size=int(env.action_size)
    )
    state = method.init_state() if method_state is None else method_state

    def policy(
        params: Any,
        obs: jax.Array,
        safety_state: jax.Array,
        key: jax.Array,
        deterministic: bool | jax.Array = True,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        features = method.observe(obs, state, jnp.float32(progress))
        action, _, extras, _ = policy_action(
            actor,
            method,
            constants,
            params,
            features,
            safety_state,
            key,
            deterministic,
            state,
            progress,
        )
        return action, extras

    return policy, env, constants


class LoadedPolicy:
    """A trained policy bound to its weights: ``policy(obs, safety_state, key, deterministic)``.

    Attributes: ``config`` (TrainConfig), ``env`` (the task, for rollouts), ``params`` (the
    actor's weights), ``fn`` (the unbound pure policy), ``method_state`` (the checkpointed
    state of a stateful method, AdaLam's learned lam; ``None`` for the others).
    """

    def __init__(
        self, fn: PolicyFn, params: Any, config: TrainConfig, env: Any, method_state: Any = None
    ) -> None:
        self.fn, self.params, self.config, self.env = fn, params, config, env
        self.method_state = method_state
        self._jitted = jax.jit(fn, static_argnums=4)

    def __call__(
        self, obs: jax.Array, safety_state: jax.Array, key: jax.Array, deterministic: bool = True
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        return self._jitted(self.params, obs, safety_state, key, bool(deterministic))


def newest_verified_step(manager: ocp.CheckpointManager) -> int:
    """The newest checkpoint whose files match their digest (or that predates digests); errors
    name the run when it has none, or none that verifies. Read-only: nothing is moved."""
    directory = Path(str(manager.directory))
    verdicts = usable_steps(directory, list(manager.all_steps()))
    if not verdicts:
        raise FileNotFoundError(f"{directory.parent} has no checkpoint yet")
    for verdict in verdicts:
        if verdict.usable:
            return verdict.step
    reasons = "; ".join(f"checkpoint {v.step}: {v.problem}" for v in verdicts)
    raise ValueError(f"no checkpoint in {directory} verifies ({reasons})")


def load_policy(run_dir: str | Path, seed_index: int = 0) -> LoadedPolicy:
    """Load the latest checkpointed policy of ``run_dir`` for seed ``seed_index``.

    Errors name the problem: no run there, a damaged config, no checkpoint yet, a seed index out
    of range, a checkpoint of another task or method, or one whose shapes do not match.
    """
    run_dir = Path(run_dir)
    config = read_run_config(run_dir)
    if not 0 <= seed_index < config.seeds:
        raise ValueError(f"seed_index {seed_index} out of range: the run has {config.seeds} seeds")
    method = method_of(config)
    env = make_env(config)
    manager = ocp.CheckpointManager((run_dir / "checkpoints").absolute())
    step = newest_verified_step(manager)
    actor = Actor(
        hidden=config.hidden, matmul_dtype=config.matmul_dtype, action_size=int(env.action_size)
    )
    obs_size = int(env.observation_size) + method.obs_extra
    one = jax.eval_shape(actor.init, jax.random.PRNGKey(0), jnp.zeros(obs_size))
    # The checkpoint stores every (padded) seed; the metadata says how many.
    meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    padded = int(meta["padded_seeds"])
    saved = meta.get("config", {})
    theirs = (saved.get("task", config.task), saved.get("method", config.method))
    if theirs != (config.task, config.method):
        manager.close()
        raise ValueError(
            f"{run_dir}: config.json describes a {config.task}/{config.method} run, but "
            f"checkpoint {step} holds a {theirs[0]}/{theirs[1]} run; the run directory mixes "
            "two runs' files"
        )
    # Read onto this process's first device: the checkpoint's own sharding names the devices
    # of the process that saved it (a sweep's 2 host devices; a notebook has 1).
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    batched = lambda tree: jax.tree.map(  # noqa: E731
        lambda s: jax.ShapeDtypeStruct((padded, *s.shape), s.dtype, sharding=here), tree
    )
    items = {"policy": ocp.args.StandardRestore(batched(one))}
    state_shapes = jax.eval_shape(method.init_state)
    if jax.tree.leaves(state_shapes):
        items["method_state"] = ocp.args.StandardRestore(batched(state_shapes))
    try:
        restored = manager.restore(step, args=ocp.args.Composite(**items))
    except (ValueError, KeyError) as err:
        raise ValueError(
            f"checkpoint {step} in {run_dir} does not match its config: {err}"
        ) from err
    finally:
        manager.close()
    params = jax.tree.map(lambda x: x[seed_index], restored["policy"])
    method_state = None
    if "method_state" in items:
        method_state = jax.tree.map(lambda x: x[seed_index], restored["method_state"])
    fn, env, _ = make_policy(config, method_state)
    return LoadedPolicy(fn, params, config, env, method_state)
