"""The exported policy (autosafe_jax.deploy): numpy alone reproduces the JAX policy's
deterministic path for every exported method, inside, on and outside the envelope, and runs in
a process where JAX cannot be imported."""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax.config import smoke_config
from autosafe_jax.deploy import COMPOSE, NumpyPolicy, export_arrays, main
from autosafe_jax.inference import make_policy
from autosafe_jax.methods import method_of
from autosafe_jax.networks import Actor
from autosafe_jax.runner import run


def probe_states(env, P: np.ndarray, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` (obs, e) pairs whose risk e'Pe spans 0 to 4: inside, on and outside the
    envelope (a third each), with observations from real env states around them."""
    rng = np.random.default_rng(seed)
    n = P.shape[0]
    directions = rng.normal(size=(count, n))
    directions /= np.sqrt(np.einsum("bi,ij,bj->b", directions, P, directions))[:, None]
    levels = np.concatenate([rng.uniform(0, 1, count // 3), np.ones(count // 3)])
    levels = np.concatenate([levels, rng.uniform(1, 4, count - len(levels))])
    e = (directions * np.sqrt(levels)[:, None]).astype(np.float32)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), count))
    obs = np.asarray(state.obs) + rng.normal(scale=0.1, size=state.obs.shape).astype(np.float32)
    return obs.astype(np.float32), e


@pytest.mark.parametrize("method", sorted(COMPOSE))
def test_numpy_policy_matches_the_jax_policy_on_states_inside_on_and_outside(tmp_path, method):
    config = smoke_config("cartpole", method, hidden=(32, 32))
    features = 9 + method_of(config).obs_extra
    params = Actor(hidden=(32, 32), action_size=1).init(jax.random.PRNGKey(1), jnp.zeros(features))
    # Weights scaled up so the temperature head and the mean move across their ranges.
    params = jax.tree.map(lambda x: 3.0 * x, params)
    path = tmp_path / "policy.npz"
    np.savez(path, **export_arrays(config, params))
    fn, env, constants = make_policy(config)
    obs, e = probe_states(env, np.asarray(constants.P), 10_000)
    action, extras = jax.jit(fn, static_argnums=4)(params, obs, e, jax.random.PRNGKey(0), True)
    got, got_extras = NumpyPolicy(path)(obs, e)
    # The numpy path is float64, so these are the JAX float32 path's own rounding: actions to
    # 1e-5 of the action range (60 N here; through tanh at +-30 N it is ~1e-4 N), lam to 3e-5
    # (at T = 25 a rounding of e'Pe near 1 moves lam by 25 lam times it), T and risk to 1e-5.
    span = float(np.max(np.asarray(constants.high - constants.low)))
    for name in ("a_theta", "a_safe"):
        np.testing.assert_allclose(got_extras[name], np.asarray(extras[name]), atol=1e-5 * span)
    # Simplex switches at e'Pe = 1 exactly: on the boundary float32 and float64 may fall on
    # either side, so there the action must be one of the two it switches between.
    decided = np.abs(np.asarray(extras["risk"]) - 1.0) > 1e-5
    decided |= method != "simplex"
    np.testing.assert_allclose(
        np.where(decided[..., None], got, np.asarray(action)), np.asarray(action), atol=1e-5 * span
    )
    if method == "simplex":
        either = np.isclose(got, got_extras["a_safe"]) | np.isclose(got, got_extras["a_theta"])
        assert np.all(either) and np.sum(~decided) < len(decided) // 2
    np.testing.assert_allclose(got_extras["lam"], np.asarray(extras["lam"]), atol=3e-5)
    for name in ("T", "risk"):
        np.testing.assert_allclose(got_extras[name], np.asarray(extras[name]), rtol=1e-5, atol=1e-6)
    if method.startswith("autosafe"):  # the probes reach lam 0 < lam < 1 and lam = 1
        lam = got_extras["lam"]
        assert np.any((lam > 0.01) & (lam < 0.99)) and np.any(lam == 1.0)


def test_a_trained_run_exports_and_runs_where_jax_cannot_be_imported(tmp_path):
    config = smoke_config("cartpole", "adalam-learned", eval_episodes=1)
    run(config, tmp_path / "run", log=lambda _: None)
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "out")]) == 0
    script = (
        "import sys\n"
        "sys.modules['jax'] = None  # any import of jax now fails\n"
        "import numpy as np\n"
        "from autosafe_jax.deploy import NumpyPolicy\n"
        f"policy = NumpyPolicy({str(tmp_path / 'out' / 'policy.npz')!r})\n"
        "action, extras = policy(np.zeros(9, np.float32), np.zeros(4, np.float32))\n"
        "print(action.shape, float(extras['lam']), 'jax' in sys.modules and sys.modules['jax'])\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    shape, lam, jax_loaded = done.stdout.split(")")[0] + ")", *done.stdout.split(")")[1].split()
    assert shape == "(1,)" and 0.0 < float(lam) <= 1.0 and jax_loaded == "None"


def test_the_cbf_filter_and_a_missing_run_are_one_line_errors(tmp_path, capsys):
    config = smoke_config("cartpole", "cbf")
    params = Actor(hidden=(16, 16), action_size=1).init(jax.random.PRNGKey(0), jnp.zeros(9))
    with pytest.raises(ValueError, match="method 'cbf' has no numpy export"):
        export_arrays(config, params)
    assert main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "out")]) == 1
    assert "is not a run directory" in capsys.readouterr().err
