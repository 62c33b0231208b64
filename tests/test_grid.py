"""Several methods in one program: the stacked method dispatches exactly, a member's numbers
agree with its run alone, and the per-method run directories behave as single-method ones
(resume as a grid or alone, load_policy, done.json naming the program)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax import load_policy
from autosafe_jax.config import smoke_config
from autosafe_jax.grid import GridParallel, group_runs, run_grid, split_by_capacity
from autosafe_jax.methods import (
    MethodContext,
    get_method,
    grid_key,
    narrow_to,
    stack_methods,
    widen_to,
)
from autosafe_jax.runner import read_metrics, run
from autosafe_jax.train import make_train

GRID = ("autosafe", "sac", "simplex", "residual", "lyapunov")


def test_grid_keys_put_the_papers_methods_into_two_programs():
    keys = {name: grid_key(get_method(name)) for name in (*GRID, "adalam", "adalam-exp")}
    assert len(set(keys.values())) == 1  # AdaLam's extra input no longer keeps it apart
    others = ("lagrangian", "cbf", "adalam-learned")
    assert all(grid_key(get_method(n)) != keys["sac"] for n in others)
    assert len({grid_key(get_method(n)) for n in others}) == len(others)
    with pytest.raises(ValueError, match="cannot share a program"):
        stack_methods((get_method("sac"), get_method("lagrangian")))


def test_stacked_method_is_each_member_exactly():
    methods = tuple(get_method(n) for n in GRID)
    grid = stack_methods(methods)
    c = make_train(smoke_config("cartpole")).constants
    runs, batch = len(GRID), 16
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    a_theta = jax.random.uniform(keys[0], (runs, batch, 1), minval=-30.0, maxval=30.0)
    log_prob = jax.random.normal(keys[1], (runs, batch))
    e = 0.3 * jax.random.normal(keys[2], (runs, batch, 4))
    temp = jax.random.normal(keys[3], (runs, batch))
    states = {"member": jnp.arange(runs, dtype=jnp.int32), "state": {}}
    progress = jnp.float32(0.4)

    def composed(a, lp, e_, t, member):
        return grid.compose(a, lp, e_, t, c, {"member": member, "state": {}}, progress)

    stacked = jax.jit(jax.vmap(composed))(a_theta, log_prob, e, temp, states["member"])
    for m, method in enumerate(methods):
        alone = method.compose(a_theta[m], log_prob[m], e[m], temp[m], c, {}, progress)
        for got, want in zip(jax.tree.leaves(stacked), jax.tree.leaves(alone), strict=True):
            # 1e-6: e'Pe is a product, which vmapped XLA may sum in another order.
            np.testing.assert_allclose(got[m], want, rtol=1e-6, atol=1e-6, err_msg=method.name)
        shaped = grid.shape_reward(
            jnp.float32(1.0), e[m, 0], e[m, 1], c, {"member": jnp.int32(m), "state": {}}
        )
        want = method.shape_reward(jnp.float32(1.0), e[m, 0], e[m, 1], c, {})
        np.testing.assert_allclose(shaped, want, rtol=1e-6, err_msg=method.name)
    assert float(get_method("lyapunov").shape_reward(1.0, e[0, 0], e[0, 1], c, {})) != 1.0


def test_a_member_that_sees_fewer_features_gets_zeros_in_front_and_narrows_back():
    lyapunov, adalam = get_method("lyapunov"), get_method("adalam")
    grid = stack_methods((lyapunov, adalam))
    assert grid.obs_extra == 1
    obs = jnp.arange(8.0).reshape(2, 4) + 1.0
    progress = jnp.float32(0.5)
    seen = [grid.observe(obs, {"member": jnp.int32(m), "state": {}}, progress) for m in (0, 1)]
    np.testing.assert_array_equal(seen[0], np.concatenate([np.zeros((2, 1)), obs], axis=1))
    np.testing.assert_array_equal(seen[1], adalam.observe(obs, {}, progress))
    # A kernel (in, out) widened for the zero input and narrowed back is the same array, and
    # the zero rows face the zero features: the product is unchanged.
    kernel = np.arange(12.0, dtype=np.float32).reshape(4, 3)
    wide = widen_to(kernel, (5, 3))
    np.testing.assert_array_equal(wide[0], 0.0)
    np.testing.assert_array_equal(narrow_to(wide, (4, 3)), kernel)
    np.testing.assert_allclose(np.asarray(seen[0]) @ wide, np.asarray(obs) @ kernel)
    assert widen_to(kernel, (4, 3)) is kernel
    with pytest.raises(ValueError, match=r"cannot widen shape \(4, 3\) to \(3, 3\)"):
        widen_to(kernel, (3, 3))


def test_stacked_state_update_and_cost_weight_follow_the_member():
    learned = get_method("adalam-learned")
    grid = stack_methods((learned, learned))
    ctx = MethodContext(
        q=lambda a: -jnp.sum((a - 1.0) ** 2, axis=-1),
        a_theta=jnp.zeros((4, 1)),
        a_safe=jnp.ones((4, 1)),
        e=jnp.zeros((4, 2)),
        cost_value=jnp.zeros(4),
        progress=jnp.float32(0.0),
        gamma=0.99,
    )
    state = {"member": jnp.int32(1), "state": {"lam": jnp.float32(0.5)}}
    new = grid.update_state(state, ctx)
    assert int(new["member"]) == 1
    np.testing.assert_allclose(new["state"]["lam"], learned.update_state({"lam": 0.5}, ctx)["lam"])


# Both run tests train these sizes, so AutoSafe's run alone is compiled once (conftest's cache).
CHUNKS = dict(total_steps=200, chunk_steps=100)


def _configs(names, **overrides):
    return [smoke_config("cartpole", n, seeds=2, **overrides) for n in names]


# Lyapunov sees one feature fewer than AdaLam (its lam): in the grid it is fed a zero in front.
MEMBERS = ("lyapunov", "adalam", "autosafe")


def test_a_member_in_the_grid_agrees_with_its_run_alone(tmp_path):
    """Lyapunov (SAC's update with a shaped reward, its input widened) and AdaLam over a whole
    smoke run (150 updates, two chunks) agree to float rounding; AutoSafe agrees over its first
    chunk (50 updates) and stays without violations."""
    names = MEMBERS
    configs = _configs(names, **CHUNKS)
    grid = run_grid(configs, [tmp_path / "grid" / n for n in names], log=print)
    keys = ("eval_return", "lam_mean", "critic_loss", "train_return", "actor_loss")
    for m, name in enumerate(names):
        alone = run(configs[m], tmp_path / "alone" / name, log=print)
        for g, a in zip(grid[m], alone, strict=True):
            assert g["step"] == a["step"] and g["seed"] == a["seed"]
            assert g["train_violations"] == a["train_violations"], name
            if name != "autosafe":
                rtol, compared = 1e-3, keys
            elif g["step"] == 100:
                # AutoSafe's states slide along the envelope's boundary, where rounding decides
                # which side a step lands on: its runs part after a few dozen updates (seen,
                # after 50: losses and evaluation within 0.2 %, the blend weight's mean within
                # 2.3 %, 12 % after 150), so only the first chunk is compared, and not lam.
                rtol, compared = 1e-2, ("eval_return", "critic_loss", "actor_loss")
            else:
                rtol, compared = None, ()
            for key in compared:
                np.testing.assert_allclose(
                    g[key], a[key], rtol=rtol, atol=1e-6, err_msg=f"{name} {key} {g['step']}"
                )
            if name == "autosafe":
                assert g["lam_mean"] > 0 and a["lam_mean"] > 0


def test_grid_run_directories_resume_alone_or_as_grid_and_load(tmp_path):
    # The grid and the first member alone are the test above's programs (the cache holds them).
    names = MEMBERS
    configs = _configs(names, **CHUNKS)
    dirs = [tmp_path / n for n in names]
    run_grid(configs, dirs, log=lambda _: None, max_chunks=1)
    assert [len(read_metrics(d)) for d in dirs] == [2, 2, 2]
    assert group_runs(configs, dirs, per_device=6) == [[0, 1, 2]]  # all after chunk 0
    # One member finishes alone: a grid-made checkpoint holds only its seeds (2, not padded)
    # and its own input size (Lyapunov's widened kernels narrowed back).
    alone = run(configs[0], dirs[0], log=lambda _: None)
    assert [r["step"] for r in alone] == [100, 100, 200, 200]
    assert group_runs(configs, dirs, per_device=6) == [[1, 2]]
    run_grid(configs[1:], dirs[1:], log=lambda _: None)  # the other two resume as a grid
    done = json.loads((dirs[2] / "done.json").read_text())
    assert done["program"] == "adalam+autosafe" and "program" not in json.loads(
        (dirs[0] / "done.json").read_text()
    )
    for run_dir in dirs[:2]:  # both input sizes load as trained alone
        policy = load_policy(run_dir, seed_index=1)
        state = policy.env.reset(jax.random.PRNGKey(0))
        action, _ = policy(state.obs, state.safety_state, jax.random.PRNGKey(1))
        assert action.shape == (1,) and np.isfinite(float(action[0]))
    policy = load_policy(dirs[2], seed_index=1)
    state = policy.env.reset(jax.random.PRNGKey(0))
    action, extras = policy(state.obs, state.safety_state, jax.random.PRNGKey(1))
    assert action.shape == (1,) and np.isfinite(float(extras["risk"]))


def test_programs_hold_at_most_the_runs_per_device_that_measured_fastest():
    seeds = [5, 5, 5, 2, 20]
    assert split_by_capacity([0, 1, 2, 3, 4], seeds, 10) == [[0, 1], [2, 3], [4]]
    assert split_by_capacity([0, 1, 2], seeds, 4) == [[0], [1], [2]]
    assert split_by_capacity([3, 3, 3], seeds, 10) == [[3, 3, 3]]


def test_the_sweeps_runs_per_device_is_capped_on_cpu_only_and_checked():
    from autosafe_jax.grid import RUNS_PER_DEVICE
    from experiments.sweep import build_parser, runs_per_device

    assert runs_per_device(None, "cpu") == RUNS_PER_DEVICE
    assert runs_per_device(None, "gpu") > 1000 and runs_per_device(3, "gpu") == 3
    with pytest.raises(SystemExit, match="--runs-per-device 0: expected a positive count"):
        runs_per_device(0, "cpu")
    assert build_parser().parse_args(["--task", "cartpole"]).runs_per_device is None


def test_grid_pads_only_to_the_device_count_and_keeps_seeds():
    configs = _configs(("sac", "autosafe", "simplex"))
    parallel = GridParallel(configs)
    assert parallel.runs == 6 and parallel.padded % parallel.num_devices == 0
    assert parallel.padded - parallel.runs < parallel.num_devices
    keys = np.asarray(parallel.keys())
    np.testing.assert_array_equal(keys[0], keys[2])  # seed 0 of sac and of autosafe
    assert list(parallel.member[: parallel.runs]) == [0, 0, 1, 1, 2, 2]
