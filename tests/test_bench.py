"""The benchmark harness: the numpy cart-pole port used by the peers matches the JAX task, and
the pure helpers of ``experiments.bench`` (no torch, no subprocesses, a few seconds)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from experiments import bench
from experiments.cartpole_np import NumpyCartPole, observation, reward, rk4_hold, violated


def test_numpy_cartpole_step_matches_jax_env():
    env = envs_mjx.make("cartpole")
    port = NumpyCartPole(seed=0)
    step = jax.jit(env.step)
    rng = np.random.default_rng(0)
    start = env.reset(jax.random.PRNGKey(0))
    for _ in range(8):
        s = port.sample_start()
        force = rng.uniform(-40.0, 40.0)  # beyond the limit too: both clip to +-30 N
        state = start.replace(pipeline_state=jnp.asarray(s, jnp.float32))
        nxt = step(state, jnp.array([force], jnp.float32))
        clipped = float(np.clip(force, -30.0, 30.0))
        s_np = rk4_hold(port.params, s, clipped)
        np.testing.assert_allclose(np.asarray(nxt.pipeline_state), s_np, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(nxt.obs), observation(s_np), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(float(nxt.reward), reward(port.params, s_np, clipped), atol=1e-5)
        assert bool(nxt.violation > 0.5) == violated(port.params, s_np)


def test_numpy_cartpole_episode_flags():
    port = NumpyCartPole(seed=1)
    obs, _ = port.reset()
    assert obs.shape == (9,) and obs.dtype == np.float32
    # Pushing hard one way breaks a safety constraint well before the time limit.
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = port.step(np.array([30.0]))
    assert terminated and not truncated and port.steps < 100


def test_analytic_flops_match_the_design_estimate():
    # shared/DESIGN.md section 5: ~283 MFLOP per update at the paper's sizes.
    flops = bench.analytic_update_flops(obs=9, act=1, hidden=(256, 256), batch=128)
    assert 2.7e8 < flops < 2.9e8


def test_helpers():
    assert bench.parse_ints("1e5,2e5, 10") == [100_000, 200_000, 10]
    assert "--xla_force_host_platform_device_count=3" in bench.xla_flags(3)
    table = bench.format_table(["a", "bb"], [[1, 2.5], [None, "x"]])
    assert table.splitlines()[0].split() == ["a", "bb"] and "-" in table.splitlines()[3]
    row = {"devices": 2, "padded_seeds": 6, "steps_per_s_per_seed": 100.0}
    peak = {"by_devices": {"2": {"mix_gflops": 100.0}}}
    assert abs(bench.fraction_of_peak(row, 1e8, peak) - 0.6) < 1e-9
    args = bench.build_parser().parse_args(["--quick"])
    bench.apply_quick(args)
    assert args.chunk_steps % 50 == 0 and args.tasks == "cartpole"


def test_quadruped_report_and_paper_budget():
    point = {
        "task": "quadruped",
        "seeds": 5,
        "buffer_size": 500_000,
        "devices": 2,
        "padded_seeds": 6,
        "compile_s": 60.0,
        "steps_per_s_per_seed": 50.0,
        "seed_steps_per_s": 250.0,
        "peak_rss_mb": 3000.0,
        "chunk_steps": 10_000,
    }
    # 5e5 steps x 5 seeds at 250 seed-steps/s: 10^4 s per method.
    assert abs(bench.paper_budget_hours(point, 1) - 1e4 / 3600) < 1e-9
    assert bench.paper_budget_hours({**point, "error": "exit 1"}, 1) is None
    section = {
        "env_step": [{"batch": 1, "compile_s": 40.0, "env_steps_per_s": 900.0}],
        "train": [point],
    }
    text = bench.quadruped_report(section, None, None)
    assert "5 seed(s) x 5e+05 steps" in text and "900" in text
    assert "2.8 h per method, 19.4 h for the 7 paper methods" in text
