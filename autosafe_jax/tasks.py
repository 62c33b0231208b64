"""Tasks as training sees them, in one registry: how to build the environment, where its
verified safety envelope comes from (if it has one), and its default configuration.

    env, constants = build_task(paper_config("quadrotor"))

The four shipped tasks are registered below with the paper's Table 2 settings. A user's own task
is one ``register_task(TaskSpec(...))`` call in the user's code, with no file in this package
(docs/adding-a-task.md): ``sac`` and ``lagrangian`` train on it without any envelope; the other
methods need the envelope ``lmi.solve`` finds for the user's linear model.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np

from autosafe_jax.config import TrainConfig
from autosafe_jax.policy import SafetyConstants, make_constants


class Task(NamedTuple):
    """env: the task's ``SafeEnv``; constants: its envelope and action limits (jit constants)."""

    env: Any
    constants: SafetyConstants


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A task the trainer can run.

    Attributes:
      name: the ``--task`` / ``TrainConfig.task`` name.
      make_env: TrainConfig -> the environment, a ``envs_mjx.SafeEnv`` (Brax ``Env`` API with
        ``safety_state`` (n,) and ``violation`` on every state). It should honour
        ``config.episode_length`` and ``config.env_overrides``.
      envelope: () -> the verified ``lmi.Envelope`` of the task's linear model (``lmi.solve``
        or ``lmi.load_envelope``); ``None`` when the task has none (model-free methods only).
      defaults: TrainConfig fields this task changes (the paper's Table 2 for shipped tasks).
      robust_envelope: () -> the envelope certified over the task's uncertain range (used when
        ``config.robust_envelope``); ``None`` when the task has none.
    """

    name: str
    make_env: Callable[[TrainConfig], Any]
    envelope: Callable[[], Any] | None = None
    defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    robust_envelope: Callable[[], Any] | None = None


_TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec, replace: bool = False) -> TaskSpec:
    """Add ``spec`` to the registry; a second task of the same name is an error unless
    ``replace`` (a notebook re-running its cell). Unknown default fields are an error."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(spec.defaults) - fields)
    if unknown:
        raise ValueError(f"task {spec.name!r}: unknown config field(s) {unknown} in its defaults")
    if spec.name in _TASKS and not replace:
        raise ValueError(f"task {spec.name!r} is already registered (pass replace=True)")
    _TASKS[spec.name] = spec
    return spec


def task_names() -> list[str]:
    """Names of every registered task, shipped ones first, in registration order."""
    return list(_TASKS)


def get_task(name: str) -> TaskSpec:
    """The task called ``name``; an unknown name raises a ``ValueError`` naming the known."""
    if name not in _TASKS:
        raise ValueError(
            f"unknown task {name!r}; known tasks: {', '.join(_TASKS)} (a task of your own is "
            "registered with autosafe_jax.tasks.register_task: docs/adding-a-task.md)"
        )
    return _TASKS[name]


def make_env(config: TrainConfig) -> Any:
    """The environment of ``config.task`` (its registered ``make_env``)."""
    return get_task(config.task).make_env(config)


def build_task(config: TrainConfig, needs_envelope: bool = False) -> Task:
    """The environment of ``config.task`` and the constants of its verified envelope, with the
    run's ERA temperature range, density floor and CBF gain. A task without an envelope gets
    ``model_free_constants``; ``needs_envelope`` makes that an error naming the method."""
    spec = get_task(config.task)
    env = spec.make_env(config)
    if config.randomise_plant:
        env = randomised_env(env, config)
    if config.robust_envelope:
        return Task(env, frozen_constants(env, config, robust_envelope_of(spec)))
    if spec.envelope is None:
        if needs_envelope:
            raise ValueError(
                f"method {config.method!r} needs a safety envelope, and task {config.task!r} "
                "has none; train it with sac or lagrangian, or give its TaskSpec an envelope "
                "(lmi.solve of its linear model: docs/adding-a-task.md)"
            )
        return Task(env, model_free_constants(env, config))
    return Task(env, frozen_constants(env, config, spec.envelope()))


def randomised_env(env: Any, config: TrainConfig) -> Any:
    """``env`` with every episode's plant drawn from its model's declared range
    (``envs_mjx.randomise.RandomisedPlant``); a task that declares none, or an ``--env``
    override of a drawn parameter, is a one-line ``ValueError``."""
    from envs_mjx.randomise import RandomisedPlant, declared_ranges

    try:
        ranges = declared_ranges(env)
    except ValueError as error:
        raise ValueError(f"randomise_plant needs a declared range, and {error}") from None
    fixed = sorted(set(ranges) & {name for name, _ in config.env_overrides})
    if fixed:
        raise ValueError(
            f"randomise_plant draws {', '.join(fixed)} per episode; drop the env override(s) "
            f"of {', '.join(fixed)} or the randomisation"
        )
    return RandomisedPlant(env, ranges)


def frozen_constants(env: Any, config: TrainConfig, envelope: Any) -> SafetyConstants:
    """``envelope`` and the env's action limits as jit constants, with the run's ERA
    temperature range, density floor and CBF gain."""
    return make_constants(
        envelope,
        env.action_low,
        env.action_high,
        config.t_min,
        config.t_max,
        config.min_keep,
        config.cbf_k,
    )


def robust_envelope_of(spec: TaskSpec) -> Any:
    """The task's robust envelope, or a ``ValueError`` saying it has none."""
    if spec.robust_envelope is None:
        raise ValueError(
            f"task {spec.name!r} has no robust envelope (robust_envelope=True); a shipped task "
            "gets one from `python -m lmi solve TASK --robust` (docs/envelopes.md)"
        )
    return spec.robust_envelope()


def model_free_constants(env: Any, config: TrainConfig) -> SafetyConstants:
    """Constants for a task without an envelope: P = 0 and K = 0 (risk 0, no safe controller),
    the env's action limits, and ``has_envelope=False`` (the Lagrangian's cost becomes the env's
    violation instead of an envelope exit)."""
    n, m = int(env.safety_size), int(np.asarray(env.action_low).shape[0])
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return SafetyConstants(
        P=f32(np.zeros((n, n))),
        K=f32(np.zeros((m, n))),
        a_star=f32(np.zeros(m)),
        low=f32(env.action_low),
        high=f32(env.action_high),
        t_min=float(config.t_min),
        t_max=float(config.t_max),
        min_keep=float(config.min_keep),
        has_envelope=False,
    )


def shipped_task(name: str, defaults: Mapping[str, Any]) -> TaskSpec:
    """The spec of a task shipped in ``envs_mjx`` with its envelope in ``lmi/envelopes``."""

    def build_env(config: TrainConfig) -> Any:
        import envs_mjx

        return envs_mjx.make(
            name, episode_length=config.episode_length, **dict(config.env_overrides)
        )

    def envelope(suffix: str = "") -> Any:
        from lmi.envelope import load_envelope

        return load_envelope(name + suffix)

    robust = functools.partial(envelope, "-robust")
    return TaskSpec(name, build_env, envelope, dict(defaults), robust_envelope=robust)


# Table 2 of the paper (replay size, entropy coefficient, steps, episode length), plus our
# per-task warm-up choice.
register_task(
    shipped_task(
        "cartpole",
        dict(buffer_size=200_000, alpha=0.1, total_steps=200_000, episode_length=500),
    )
)
register_task(
    shipped_task(
        "glucose",
        dict(buffer_size=100_000, alpha=0.2, total_steps=100_000, episode_length=200),
    )
)
register_task(
    shipped_task(
        "quadrotor",
        dict(
            buffer_size=1_000_000,
            alpha=0.005,
            total_steps=1_000_000,
            episode_length=1000,
            warmup_actions="policy",  # not in Table 2: see TrainConfig.warmup_actions
        ),
    )
)
# Table 2 lists a 5e6 buffer for 5e5 steps: a FIFO buffer larger than the run never wraps, so
# 5e5 trains identically, without 9 GB of RAM (6 padded seeds) and of every checkpoint. Table 2
# gives 3000 steps per episode at 200 Hz: the same 15 s are 750 steps of our 50-Hz policy
# (envs_mjx.quadruped: the policy holds its action for 4 controller steps).
register_task(
    shipped_task(
        "quadruped",
        dict(buffer_size=500_000, alpha=0.005, total_steps=500_000, episode_length=750),
    )
)
