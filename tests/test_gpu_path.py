"""The GPU path: the package without brax and mujoco (the GPU image has neither), and
``experiments.bench_gpu`` (``make bench-gpu``) at a tiny size on the CPU.

Where brax, mujoco, qpax, cvxpy and clarabel cannot be imported, the pure-JAX ODE tasks reset,
step and train one grid chunk on ``envs_mjx.brax_compat``'s stand-ins, their rollout is
bit-identical to the one on Brax's own classes, and the quadruped says in one line which
package is missing.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import bench_gpu

ROOT = Path(__file__).resolve().parents[1]
# What the GPU image lacks among our dependencies (mujoco.mjx goes with mujoco).
BLOCKED = ("brax", "mujoco", "qpax", "cvxpy", "clarabel")
ODE_TASKS = ("cartpole", "glucose", "quadrotor")


def rollout_digest(task: str, steps: int = 40) -> str:
    """sha256 of a jitted ``steps``-step rollout of ``AutoResetWrapper(task)`` under fixed
    pseudo-random actions (every leaf of every state, in pytree order)."""
    import envs_mjx
    from envs_mjx.base import AutoResetWrapper

    env = AutoResetWrapper(envs_mjx.make(task))
    low, high = np.asarray(env.action_low), np.asarray(env.action_high)

    def body(state, key):
        action = jax.random.uniform(key, low.shape, minval=low, maxval=high)
        state = env.step(state, action)
        return state, state

    keys = jax.random.split(jax.random.PRNGKey(7), steps)
    _, states = jax.jit(lambda: jax.lax.scan(body, env.reset(jax.random.PRNGKey(3)), keys))()
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(states):
        digest.update(np.asarray(leaf).tobytes())
    return digest.hexdigest()


def run_blocked(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter at the repository root where ``BLOCKED`` cannot be
    imported (``sys.modules[name] = None`` makes ``import name`` raise)."""
    prelude = f"import sys\nfor name in {BLOCKED!r}:\n    sys.modules[name] = None\n"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # one host device
    return subprocess.run(
        [sys.executable, "-c", prelude + textwrap.dedent(code)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )


def test_ode_tasks_run_and_train_without_brax_and_mujoco():
    done = run_blocked(f"""
        import json
        import jax, numpy as np
        import envs_mjx
        from envs_mjx import base, brax_compat
        from tests.test_gpu_path import rollout_digest
        from autosafe_jax.config import paper_config
        from autosafe_jax.grid import GridParallel

        assert base.Env is brax_compat.Env and base.Wrapper is brax_compat.Wrapper
        digests = {{task: rollout_digest(task) for task in {ODE_TASKS!r}}}
        configs = [
            paper_config("quadrotor", m, seeds=1, chunk_steps=100, total_steps=100,
                         buffer_size=1000, eval_episodes=1)
            for m in ("autosafe", "sac")
        ]
        parallel = GridParallel(configs)
        state = parallel.initial_state()
        compiled, _ = parallel.compile(state)
        state, metrics = compiled(state)
        returns = np.asarray(metrics["eval_return"])
        assert returns.shape == (2,) and np.all(np.isfinite(returns)), returns
        assert int(np.asarray(state.step)[0]) == 100
        try:
            envs_mjx.make("quadruped")
        except ModuleNotFoundError as error:
            message = str(error)
        loaded = sorted(k for k, v in sys.modules.items()
                        if v is not None and k.split(".")[0] in {BLOCKED!r})
        print(json.dumps({{"digests": digests, "message": message, "loaded": loaded}}))
    """)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["loaded"] == []
    # The stand-ins change no number: the same rollouts as on Brax's own classes, here.
    assert out["digests"] == {task: rollout_digest(task) for task in ODE_TASKS}
    message = out["message"]
    assert "\n" not in message and "'quadruped'" in message and "'mujoco'" in message
    assert "mujoco-mjx" in message


def test_the_brax_classes_are_used_where_brax_is_installed():
    from brax.envs.base import Env, Wrapper

    from envs_mjx import base

    assert base.Env is Env and base.Wrapper is Wrapper


def test_a_missing_module_of_another_kind_is_not_renamed(monkeypatch):
    import envs_mjx
    from envs_mjx import registry

    def broken(name, **overrides):
        raise ModuleNotFoundError("No module named 'somethingelse'", name="somethingelse")

    monkeypatch.setattr(registry, "make", broken)
    try:
        envs_mjx.make("cartpole")
    except ModuleNotFoundError as error:
        assert error.name == "somethingelse" and "cannot run here" not in str(error)
    else:
        raise AssertionError("no error")


def test_the_gpu_grid_puts_every_compatible_method_in_one_program():
    programs = bench_gpu.plan_programs("quadrotor", bench_gpu.PAPER_METHODS.split(","), 20)
    assert sorted(m for p in programs for m in p) == sorted(bench_gpu.PAPER_METHODS.split(","))
    assert len(programs) == 2 and ["lagrangian"] in programs and "adalam" in programs[0]


def test_grid_summary_is_the_sweeps_rate_and_none_unless_complete():
    rows = [
        dict(runs=10, chunk_steps=100, chunk_s=[1.0, 1.0], compile_s=3.0),
        dict(runs=5, chunk_steps=100, chunk_s=[0.5], compile_s=2.0),
    ]
    summary = bench_gpu.grid_summary(rows)
    assert summary == dict(runs=15, compile_s=5.0, complete=True, seed_steps_per_s=2500 / 2.5)
    failed = bench_gpu.grid_summary([*rows, dict(error="exit 1")])
    assert failed["seed_steps_per_s"] is None and not failed["complete"]


def run_bench_gpu(tmp_path: Path, *extra: str) -> tuple[dict, str]:
    """``python -m experiments.bench_gpu --smoke`` on the CPU -> (its JSON, its stdout)."""
    out = tmp_path / "gpu.json"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run(
        [sys.executable, "-m", "experiments.bench_gpu", "--smoke", "--out", str(out), *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(out.read_text()), done.stdout


@pytest.mark.slow  # make bench-gpu end to end on the CPU: run make test-slow before a GPU run
def test_bench_gpu_smoke_writes_every_figure(tmp_path):
    """The quadrotor alone (the panel's figure); every task goes through the same code."""
    result, stdout = run_bench_gpu(tmp_path, "--tasks", "quadrotor")
    assert result["complete"] is True
    assert result["device"] and result["jax_version"] == jax.__version__
    assert result["meta"]["platform"] == "cpu"
    assert result["quadrotor_grid_seed_steps_per_s"] > 0
    assert result["quadrotor_grid_compile_s"] > 0 and "cartpole" not in result["grids"]
    grid = result["grids"]["quadrotor"]["2"]
    assert grid["runs"] == 4 and grid["complete"]
    for program in grid["programs"]:
        assert program["seed_steps_per_s"] > 0 and program["compile_s"] > 0
    rate = result["quadrotor_grid_seed_steps_per_s"]
    assert np.isclose(result["quadrotor_panel_hours"], 3.5e7 / rate / 3600)
    assert "quadrotor Figure-4 panel" in stdout and "seed-steps/s" in stdout


def test_bench_gpu_time_guard_writes_what_it_has(tmp_path):
    result, stdout = run_bench_gpu(tmp_path, "--budget-s", "0")
    assert result["complete"] is False and result["quadrotor_panel_hours"] is None
    rows = [p for t in result["grids"].values() for g in t.values() for p in g["programs"]]
    assert rows and all(p["error"].startswith("skipped") for p in rows)
    assert "not measured" in stdout
