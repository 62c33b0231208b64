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
from autosafe_jax.deploy import COMPOSE, NumpyPolicy, OnnxPolicy, export_arrays, export_onnx, main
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
    # Jitted: the quadruped's MJX reset op by op takes a minute, compiled a few seconds.
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), count))
    obs = np.asarray(state.obs) + rng.normal(scale=0.1, size=state.obs.shape).astype(np.float32)
    return obs.astype(np.float32), e


def probe_setup(method: str):
    """A cart-pole config for ``method``, actor weights scaled up so the temperature head and
    the mean move across their ranges, the JAX policy's outputs on 10^4 probe states."""
    config = smoke_config("cartpole", method, hidden=(32, 32))
    features = 9 + method_of(config).obs_extra
    params = Actor(hidden=(32, 32), action_size=1).init(jax.random.PRNGKey(1), jnp.zeros(features))
    params = jax.tree.map(lambda x: 3.0 * x, params)
    fn, env, constants = make_policy(config)
    # 2500 states (ONNX Runtime solves their QPs in some 3 s; 10^4 took 11 s).
    obs, e = probe_states(env, np.asarray(constants.P), 2500)
    action, extras = jax.jit(fn, static_argnums=4)(params, obs, e, jax.random.PRNGKey(0), True)
    return config, params, constants, (obs, e), (np.asarray(action), extras)


def assert_same_policy(method, constants, got, got_extras, action, extras, lam_atol=3e-5):
    """An exported policy's outputs against the JAX policy's, to float32 rounding: actions to
    1e-5 of the action range (60 N here; through tanh at +-30 N it is ~1e-4 N), lam to
    ``lam_atol`` (at T = 25 a rounding of e'Pe near 1 moves lam by 25 lam times it), T and
    the risk to 1e-5 relative."""
    span = float(np.max(np.asarray(constants.high - constants.low)))
    # The CBF filter's closed form picks the best of its pieces; where two pieces' objectives
    # tie to float32 precision, float32 and float64 may pick either (up to ~2e-4 of the range).
    action_tol = (1e-3 if method == "cbf" else 1e-5) * span
    for name in ("a_theta", "a_safe"):
        np.testing.assert_allclose(got_extras[name], np.asarray(extras[name]), atol=1e-5 * span)
    # Simplex switches at e'Pe = 1 exactly: on the boundary the two roundings may fall on
    # either side, so there the action must be one of the two it switches between.
    decided = np.abs(np.asarray(extras["risk"]) - 1.0) > 1e-5
    decided |= method != "simplex"
    np.testing.assert_allclose(np.where(decided[..., None], got, action), action, atol=action_tol)
    if method == "simplex":
        either = np.isclose(got, got_extras["a_safe"]) | np.isclose(got, got_extras["a_theta"])
        assert np.all(either) and np.sum(~decided) < len(decided) // 2
    np.testing.assert_allclose(got_extras["lam"], np.asarray(extras["lam"]), atol=lam_atol)
    for name in ("T", "risk"):
        np.testing.assert_allclose(got_extras[name], np.asarray(extras[name]), rtol=1e-5, atol=1e-6)
    if method.startswith("autosafe"):  # the probes reach lam 0 < lam < 1 and lam = 1
        lam = got_extras["lam"]
        assert np.any((lam > 0.01) & (lam < 0.99)) and np.any(lam == 1.0)


@pytest.mark.parametrize("method", sorted(COMPOSE))
def test_numpy_policy_matches_the_jax_policy_on_states_inside_on_and_outside(tmp_path, method):
    config, params, constants, (obs, e), (action, extras) = probe_setup(method)
    path = tmp_path / "policy.npz"
    np.savez(path, **export_arrays(config, params))
    got, got_extras = NumpyPolicy(path)(obs, e)
    # The numpy path is float64, so the differences are the JAX float32 path's own rounding.
    assert_same_policy(method, constants, got, got_extras, action, extras)


def test_the_numpy_policy_explores_like_the_jax_policy_with_the_same_noise(tmp_path):
    config, params, constants, (obs, e), (deterministic, _) = probe_setup("autosafe")
    fn, _, _ = make_policy(config)
    key = jax.random.PRNGKey(3)
    action, extras = jax.jit(fn, static_argnums=4)(params, obs, e, key, False)
    noise = np.asarray(jax.random.normal(key, (len(obs), 1)))  # the policy's own draw
    path = tmp_path / "policy.npz"
    np.savez(path, **export_arrays(config, params))
    got, got_extras = NumpyPolicy(path)(obs, e, noise)
    assert_same_policy("autosafe", constants, got, got_extras, np.asarray(action), extras)
    assert np.mean(np.abs(got - deterministic)) > 1e-2  # the noise moved the actions


@pytest.mark.parametrize("method", sorted(COMPOSE))
def test_onnx_policy_matches_the_jax_policy_on_states_inside_on_and_outside(tmp_path, method):
    config, params, constants, (obs, e), (action, extras) = probe_setup(method)
    path = tmp_path / "policy.onnx"
    path.write_bytes(export_onnx(config, params))
    policy = OnnxPolicy(path)
    got, got_extras = policy(obs, e)
    assert got.dtype == np.float32 and got.shape == action.shape
    # onnxruntime's float32 kernels round differently from XLA's: the same bounds hold.
    assert_same_policy(method, constants, got, got_extras, action, extras)
    one, one_extras = policy(obs[0], e[0])  # one observation per control step, unbatched
    assert one.shape == (1,) and one_extras["lam"].shape == ()
    np.testing.assert_allclose(one, got[0], rtol=1e-6, atol=1e-6)


def test_a_trained_run_exports_and_runs_where_jax_cannot_be_imported(tmp_path):
    config = smoke_config("cartpole", "adalam-learned", eval_episodes=1)
    run(config, tmp_path / "run", log=lambda _: None)
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "out")]) == 0
    script = (
        "import sys\n"
        "sys.modules['jax'] = None  # any import of jax now fails\n"
        "import numpy as np\n"
        "from autosafe_jax.deploy import NumpyPolicy, OnnxPolicy\n"
        f"policy = NumpyPolicy({str(tmp_path / 'out' / 'policy.npz')!r})\n"
        f"onnx = OnnxPolicy({str(tmp_path / 'out' / 'policy.onnx')!r})\n"
        "action, extras = policy(np.zeros(9, np.float32), np.zeros(4, np.float32))\n"
        "same, _ = onnx(np.zeros(9, np.float32), np.zeros(4, np.float32))\n"
        "assert np.allclose(action, same, atol=1e-4), (action, same)\n"
        "print(action.shape, float(extras['lam']), 'jax' in sys.modules and sys.modules['jax'])\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    shape, lam, jax_loaded = done.stdout.split(")")[0] + ")", *done.stdout.split(")")[1].split()
    assert shape == "(1,)" and 0.0 < float(lam) <= 1.0 and jax_loaded == "None"


def cbf_objective(a, a_theta, G, r) -> np.ndarray:
    """The CBF filter's penalised objective in float64; a, a_theta (B, m), r (B, p) -> (B,)."""
    slack = np.maximum(a @ G.T - r, 0.0).sum(-1)
    return 0.5 * np.sum((a - a_theta) ** 2, -1) + 100.0 * slack


# The quadruped's case takes 80 s (its MJX reset compiled, its filter exported) for the path
# the quadrotor's already takes: ``slow``, run with `-m slow` (or AUTOSAFE_SLOW=1).
@pytest.mark.parametrize("task", ["quadrotor", pytest.param("quadruped", marks=pytest.mark.slow)])
def test_the_multi_d_cbf_policy_exports_to_onnx_and_numpy(tmp_path, task):
    """The CBF filter with 4-D (quadrotor, 24 rows) and 6-D (quadruped, 18 rows) actions: the
    ONNX policy runs the JAX filter itself; the numpy policy the float64 port."""
    config = smoke_config(task, "cbf", hidden=(16, 16))
    fn, env, constants = make_policy(config)
    actor = Actor(hidden=(16, 16), action_size=int(env.action_size))
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros(int(env.observation_size)))
    params = jax.tree.map(lambda x: 3.0 * x, params)  # actions across the box
    (tmp_path / "policy.onnx").write_bytes(export_onnx(config, params))
    np.savez(tmp_path / "policy.npz", **export_arrays(config, params))
    # 2500 states (ONNX Runtime solves their QPs in some 3 s; 10^4 took 11 s).
    obs, e = probe_states(env, np.asarray(constants.P), 2500)
    action, extras = jax.jit(fn, static_argnums=4)(params, obs, e, jax.random.PRNGKey(0), True)
    action, a_theta = np.asarray(action), np.asarray(extras["a_theta"], np.float64)
    span = float(np.max(np.asarray(constants.high - constants.low)))
    onnx_action, _ = OnnxPolicy(tmp_path / "policy.onnx")(obs, e)
    np.testing.assert_allclose(onnx_action, action, rtol=0.0, atol=1e-5 * span)
    numpy_action, _ = NumpyPolicy(tmp_path / "policy.npz")(obs, e)
    G, r0, R = (
        np.asarray(x, np.float64) for x in (constants.cbf_G, constants.cbf_r0, constants.cbf_R)
    )
    r = r0 + e.astype(np.float64) @ R.T
    # Float32 against the float64 optimum: we measured 1 of the quadrotor's 10^4 states beyond
    # 1e-5 of the range (2.6e-5) and none of the quadruped's; at most 3 of 2500 may be. The
    # objective is never worse than the optimum's by more than its change over one float32
    # rounding of the action (its slope reaches rho |G| = 8e3 on the quadrotor's largest rows;
    # we measured at most 0.14 of that).
    off = np.max(np.abs(numpy_action - action), axis=-1) > 1e-5 * span
    assert np.sum(off) <= 3, np.flatnonzero(off)
    np.testing.assert_allclose(numpy_action, action, rtol=0.0, atol=1e-4 * span)
    value, optimum = (cbf_objective(a, a_theta, G, r) for a in (action, numpy_action))
    slope = np.linalg.norm(numpy_action - a_theta, axis=-1) + 100.0 * np.abs(G).sum()
    bound = np.max(np.abs(np.concatenate([constants.low, constants.high])))
    assert np.all(value <= optimum + slope * np.finfo(np.float32).eps * bound)
    assert np.all(optimum <= value + 1e-9 * (1.0 + optimum))
    assert np.mean(np.abs(numpy_action - a_theta).max(-1) > 1e-3 * span) > 0.01  # it acted


def test_exporting_a_missing_run_is_an_error(tmp_path, capsys):
    assert main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "out")]) == 1
    assert "is not a run directory" in capsys.readouterr().err
