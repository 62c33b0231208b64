"""Our tasks are Brax envs the way Brax's own wrappers and trainers use them.

Keys a wrapper adds to ``metrics`` / ``info`` survive ``step`` and an auto-reset step; Brax's
``wrap`` (Vmap, Episode, AutoReset) and ``EvalWrapper`` step every task; Brax's SAC and PPO
train on them for a few hundred env steps (tiny networks) and report finite metrics: each
trainer on cart-pole, and each other task under one of them.

The quadruped's (MJX) runs are ``@pytest.mark.slow`` and skipped by default: run them with
``pytest -m slow tests/test_brax_api.py`` or ``AUTOSAFE_SLOW=1 pytest tests/test_brax_api.py``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper
from brax.envs.wrappers.training import EvalWrapper, wrap
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo
from brax.training.agents.sac import networks as sac_networks
from brax.training.agents.sac import train as sac

import envs_mjx
from envs_mjx.base import AutoResetWrapper, EnvState, with_own_keys

SLOW = pytest.mark.slow
TASKS = ["cartpole", "glucose", "quadrotor", pytest.param("quadruped", marks=SLOW)]
EPISODE = 5  # the task's and Brax's episode length in the wrapper tests
TRAIN_EPISODE = 20  # ... in the trainer runs (Brax's evaluator unrolls a whole episode)


def add_foreign_keys(state: EnvState) -> EnvState:
    """``state`` (any batch shape) with one metric and one info entry no task owns."""
    zero = jnp.zeros_like(state.reward)
    return with_own_keys(
        state, metrics={"foreign": zero + 7.0}, info={"foreign": zero[..., None] + jnp.arange(3.0)}
    )


def assert_foreign_keys(state: EnvState) -> None:
    """The entries of ``add_foreign_keys`` are there with their values."""
    np.testing.assert_array_equal(state.metrics["foreign"], 7.0)
    np.testing.assert_array_equal(
        state.info["foreign"], np.broadcast_to(np.arange(3.0), state.info["foreign"].shape)
    )


def hover_action(env: envs_mjx.SafeEnv) -> jax.Array:
    """(m,) the task's equilibrium action ``a*`` (inside the action limits)."""
    return jnp.clip(jnp.asarray(env.a_star), env.action_low, env.action_high)


@pytest.mark.parametrize("task", TASKS)
def test_foreign_keys_survive_a_step_and_an_auto_reset(task):
    """A plain step, an auto-reset wrapper's ordinary step and its restarting step."""
    env = envs_mjx.make(task, episode_length=2)
    auto = AutoResetWrapper(env)
    assert isinstance(auto, Wrapper) and auto.unwrapped is env
    action = hover_action(env)

    def run(key: jax.Array) -> tuple[EnvState, EnvState, EnvState]:
        plain = env.step(add_foreign_keys(env.reset(key)), action)
        first = auto.step(add_foreign_keys(auto.reset(key)), action)
        return plain, first, auto.step(first, action)

    plain, first, restarted = jax.jit(run)(jax.random.PRNGKey(0))
    for state in (plain, first, restarted):
        assert_foreign_keys(state)
    assert float(first.done) == 0.0 and int(first.steps) == 1
    # The second step hit the time limit: the wrapper restarted the episode.
    assert float(restarted.truncation) == 1.0 and int(restarted.steps) == 0
    assert float(restarted.metrics["episode_return"]) == 0.0
    assert float(restarted.info["final_metrics"]["episode_length"]) == 2.0
    assert restarted.info.keys() == first.info.keys()


@pytest.mark.parametrize("task", TASKS)
def test_brax_wrappers_step_our_tasks(task):
    """Brax's training stack (its AutoReset puts back only physics and ``obs``) with its eval
    wrapper: the carry keeps its structure and the task's step count restarts with Brax's."""
    env = envs_mjx.make(task, episode_length=EPISODE)
    brax_env = EvalWrapper(wrap(env, episode_length=EPISODE))
    actions = jnp.broadcast_to(hover_action(env), (2, env.action_size))

    def body(state, _):
        nxt = brax_env.step(state, actions)
        return nxt, (nxt.info["steps"], nxt.steps, nxt.done, nxt.reward)

    def run(key: jax.Array):
        return jax.lax.scan(body, brax_env.reset(jax.random.split(key, 2)), None, 2 * EPISODE + 2)

    final, (brax_steps, steps, done, reward) = jax.jit(run)(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(brax_steps), np.asarray(steps, np.float32))
    assert np.asarray(done).sum() >= 2 * 2  # every env ended at least two episodes
    assert np.all(np.asarray(steps) <= EPISODE)
    assert np.all(np.isfinite(np.asarray(reward)))
    assert "reward" in final.metrics and "eval_metrics" in final.info


def sac_run(env: envs_mjx.SafeEnv) -> dict:
    """Brax's SAC for 256 env steps on ``env`` (4 envs, 8-unit networks); its final metrics."""
    _, _, metrics = sac.train(
        environment=env,
        num_timesteps=256,
        episode_length=TRAIN_EPISODE,
        num_envs=4,
        num_eval_envs=4,
        batch_size=16,
        min_replay_size=32,
        max_replay_size=512,
        num_evals=2,
        max_devices_per_host=1,
        network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(8,)),
    )
    return metrics


def ppo_run(env: envs_mjx.SafeEnv) -> dict:
    """Brax's PPO for 256 env steps on ``env`` (4 envs, 8-unit networks); its final metrics."""
    _, _, metrics = ppo.train(
        environment=env,
        num_timesteps=256,
        episode_length=TRAIN_EPISODE,
        num_envs=4,
        num_eval_envs=4,
        unroll_length=8,
        batch_size=4,
        num_minibatches=4,
        num_updates_per_batch=1,
        num_evals=2,
        max_devices_per_host=1,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=(8,),
            value_hidden_layer_sizes=(8,),
        ),
    )
    return metrics


# Every task already goes through Brax's wrappers above; here each ODE task runs under one
# trainer and each trainer on one of them (PPO on cart-pole and glucose, SAC on the quadrotor),
# which covers every task and every trainer's path without compiling all six pairs (SAC on
# cart-pole and the quadruped under both are slow).
PAIRS = [
    pytest.param("cartpole", sac_run, marks=SLOW),
    ("cartpole", ppo_run),
    ("glucose", ppo_run),
    ("quadrotor", sac_run),
    pytest.param("quadruped", sac_run, marks=SLOW),
    pytest.param("quadruped", ppo_run, marks=SLOW),
]


@pytest.mark.parametrize(
    ("task", "trainer"), PAIRS, ids=lambda v: v if isinstance(v, str) else v.__name__[:3]
)
def test_brax_trainers_run_on_our_tasks(task, trainer):
    """Brax's trainer, wrapping the task itself (``wrap``), finishes with finite metrics."""
    metrics = trainer(envs_mjx.make(task, episode_length=TRAIN_EPISODE))
    for name in ("eval/episode_reward", "eval/avg_episode_length"):
        assert np.isfinite(float(metrics[name])), f"{name} = {metrics[name]}"
    assert 1.0 <= float(metrics["eval/avg_episode_length"]) <= TRAIN_EPISODE
