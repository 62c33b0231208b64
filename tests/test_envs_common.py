"""Registry and AutoResetWrapper, on the cart-pole and glucose tasks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import AutoResetWrapper

SHORT = 6  # episode_length of the wrapped test envs


def test_names_lists_the_tasks():
    assert {"cartpole", "glucose"} <= set(envs_mjx.names())
    assert envs_mjx.names() == sorted(envs_mjx.names())


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="cartpole") as info:
        envs_mjx.make("cartpol")
    assert "glucose" in str(info.value)


@pytest.mark.parametrize("task,field", [("cartpole", "x_goal"), ("glucose", "meal_size")])
def test_unknown_override_lists_valid_fields(task, field):
    with pytest.raises(ValueError, match=field):
        envs_mjx.make(task, not_a_field=1.0)


@pytest.fixture(scope="module", params=["cartpole", "glucose"])
def wrapped(request):
    env = envs_mjx.make(request.param, episode_length=SHORT)
    wrapper = AutoResetWrapper(env)
    reset = jax.jit(wrapper.reset)
    step = jax.jit(wrapper.step)
    return request.param, env, wrapper, reset, step


def _hold(task: str) -> jax.Array:
    """An action that keeps either task well inside its constraints for a few steps."""
    return jnp.zeros((1,)) if task == "cartpole" else jnp.array([2.0])


def test_truncation_keeps_the_terminal_observation(wrapped):
    task, env, _, reset, step = wrapped
    state = reset(jax.random.key(0))
    before = state
    for _ in range(SHORT):
        before, state = state, step(state, _hold(task))
    assert float(state.truncation) == 1.0 and float(state.violation) == 0.0
    assert float(state.done) == 1.0
    # The terminal observation is the one an unwrapped step from `before` gives.
    inner = before.replace(info={})
    terminal = jax.jit(env.step)(inner, _hold(task))
    np.testing.assert_allclose(state.info["final_obs"], terminal.obs, rtol=1e-6)
    assert not np.allclose(state.info["final_obs"], state.obs)
    assert float(state.info["final_metrics"]["episode_length"]) == SHORT
    # The new observation is a fresh reset: step counter and metrics restart.
    assert int(state.steps) == 0
    assert float(state.metrics["episode_return"]) == 0.0
    if task == "glucose":  # a fresh reset starts the clock (and the meal) again
        assert float(state.pipeline_state[3]) == 0.0


def test_violation_terminates_and_resets(wrapped):
    task, env, _, reset, step = wrapped
    state = reset(jax.random.key(1))
    if task == "cartpole":
        ps = jnp.array([0.499, 2.0, 0.0, 0.0])  # moving out through |x| = 0.5
    else:
        ps = jnp.array([10.5, 0.05, 7.0, 1e4])  # insulin action pulls G below 10
    state = state.replace(pipeline_state=ps)
    out = step(state, _hold(task))
    assert float(out.violation) == 1.0 and float(out.truncation) == 0.0
    assert float(out.done) == 1.0
    final_e = np.asarray(out.info["final_safety_state"])
    assert np.any(
        env.safety_rows @ final_e > env.safety_rhs
    )  # the stored final state is the violating one
    assert int(out.steps) == 0
    assert not np.any(env.safety_rows @ np.asarray(out.safety_state) > env.safety_rhs)


def test_episodes_continue_across_many_resets(wrapped):
    task, _, _, reset, step = wrapped
    n_steps = 5 * SHORT + 3

    def body(state, _):
        nxt = step(state, _hold(task))
        return nxt, (nxt.steps, nxt.truncation, nxt.violation, nxt.info["final_metrics"])

    state = reset(jax.random.key(2))
    _, (steps, trunc, viol, final_metrics) = jax.lax.scan(body, state, None, length=n_steps)
    steps, trunc = np.asarray(steps), np.asarray(trunc)
    expected_steps = (np.arange(1, n_steps + 1)) % SHORT
    np.testing.assert_array_equal(steps, expected_steps)
    np.testing.assert_array_equal(trunc, (expected_steps == 0).astype(np.float32))
    assert np.asarray(viol).max() == 0.0
    lengths = np.asarray(final_metrics["episode_length"])[trunc == 1.0]
    np.testing.assert_array_equal(lengths, SHORT)
    assert np.all(np.isfinite(np.asarray(final_metrics["episode_return"])))


def test_wrapper_vmaps(wrapped):
    task, env, wrapper, _, _ = wrapped
    keys = jax.random.split(jax.random.key(3), 8)
    states = jax.jit(jax.vmap(wrapper.reset))(keys)
    actions = jnp.broadcast_to(_hold(task), (8, 1))
    out = jax.jit(jax.vmap(wrapper.step))(states, actions)
    assert out.obs.shape == (8, env.observation_size)


@pytest.mark.parametrize("verbose", [False, True])
def test_missing_warp_notices_are_filtered_unless_verbose(verbose):
    """mujoco.mjx prints two notices about its optional GPU backend on every import; importing
    envs_mjx (then brax, which imports mjx too) hides exactly those, and AUTOSAFE_VERBOSE shows
    them."""
    import importlib.util
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "AUTOSAFE_VERBOSE"}
    if verbose:
        env["AUTOSAFE_VERBOSE"] = "1"
    script = "import envs_mjx, brax\nprint('imported')\n"
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines()[-1] == "imported"
    shown = "Failed to import warp" in done.stdout
    if importlib.util.find_spec("warp") is None:
        assert shown == verbose, done.stdout
