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


class _CountingResets:
    """A task whose ``reset`` reports each time it is executed (a host callback), to see
    which resets a compiled step really runs."""

    def __init__(self, env):
        self.env, self.calls = env, 0

    def _count(self, key_data):
        # One per member, whether vmap hands the callback the batch or one member at a time.
        self.calls += np.asarray(key_data).reshape(-1, 2).shape[0]

    def reset(self, rng, params=None):
        jax.debug.callback(self._count, jax.random.key_data(rng))
        return self.env.reset(rng, params)


def _restart_case(batch: int, ended: list[bool]):
    """``batch`` stepped cart-pole states, their reset keys and ``ended`` as an array."""
    env = envs_mjx.make("cartpole", episode_length=SHORT)
    keys = jax.random.split(jax.random.key(4), batch)
    after = jax.vmap(env.step)(jax.vmap(env.reset)(keys), jnp.ones((batch, 1)))
    reset_keys = jax.random.split(jax.random.key(5), batch)
    return env, jnp.array(ended), reset_keys, after


@pytest.mark.parametrize(
    "ended", [[False, False, False, False], [False, True, False, False], [True] * 4]
)
def test_restart_ended_equals_resetting_every_member_and_runs_only_needed_resets(ended):
    from envs_mjx.base import restart_ended, restart_where

    env, ended_arr, reset_keys, after = _restart_case(4, ended)
    counting = _CountingResets(env)
    got = jax.jit(jax.vmap(lambda e, k, a: restart_ended(counting, e, k, a)))(
        ended_arr, reset_keys, after
    )
    jax.effects_barrier()
    want = jax.jit(jax.vmap(lambda e, k, a: restart_where(e, env.reset(k), a)))(
        ended_arr, reset_keys, after
    )
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    # The whole batch is reset, but only on a step where some member ended.
    assert counting.calls == (4 if any(ended) else 0)


def test_restart_ended_unbatched_and_under_nested_vmap():
    from envs_mjx.base import restart_ended, restart_where

    env, ended_arr, reset_keys, after = _restart_case(4, [False, True, True, False])
    args = (ended_arr, reset_keys, after)
    plain_fn = lambda e, k, a: restart_where(e, env.reset(k), a)  # noqa: E731
    new_fn = lambda e, k, a: restart_ended(env, e, k, a)  # noqa: E731
    grid = lambda x: x.reshape(2, 2, *x.shape[1:])  # noqa: E731
    twice = jax.tree.map(grid, args)
    plain = jax.jit(jax.vmap(jax.vmap(plain_fn)))(*twice)
    nested = jax.jit(jax.vmap(jax.vmap(new_fn)))(*twice)
    # Under two vmaps the rule's cond is a select and XLA fuses the reset's arithmetic into
    # another kernel than the plain program's: the same values up to float32 rounding.
    for p, n in zip(jax.tree.leaves(plain), jax.tree.leaves(nested), strict=True):
        np.testing.assert_allclose(np.asarray(p), np.asarray(n), rtol=1e-6, atol=1e-7)
    counting = _CountingResets(env)
    one_plain = jax.jit(plain_fn)
    one = jax.jit(lambda e, k, a: restart_ended(counting, e, k, a))
    for i in range(4):
        member = jax.tree.map(lambda x, i=i: x[i], args)
        want, got = one_plain(*member), one(*member)
        for w, g in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
            np.testing.assert_array_equal(np.asarray(w), np.asarray(g))
    jax.effects_barrier()
    assert counting.calls == 2  # members 1 and 2 ended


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
