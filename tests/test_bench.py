"""The benchmark harness: the numpy cart-pole port used by the peers matches the JAX task, the
pure helpers of ``experiments.bench``, and its sections planned and written from stand-in
measurements. The real measurements run in ``make bench-gpu``'s smoke test and, under
``make test-slow``, in the profile section's end-to-end test."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from experiments import bench
from experiments.cartpole_np import (
    NumpyCartPole,
    NumpyCartPoleParams,
    observation,
    reward,
    rk4_hold,
    violated,
)

# The nominal plant, and the deployment demo's mismatched one (friction and heavier masses).
PLANTS = [{}, {"cart_friction": 10.0, "pole_friction": 0.003, "cart_mass": 1.2, "pole_mass": 0.29}]


@pytest.mark.parametrize("plant", PLANTS)
def test_numpy_cartpole_step_matches_jax_env(plant):
    env = envs_mjx.make("cartpole", **plant)
    port = NumpyCartPole(NumpyCartPoleParams(**plant), seed=0)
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
    assert bench.fraction_of_peak(row, 1e8, peak, of="chain") is None
    peak["by_devices"]["2"]["chain_gflops"] = {"1": 150.0, "3": 200.0}
    assert abs(bench.fraction_of_peak(row, 1e8, peak, of="chain") - 0.3) < 1e-9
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
        "eval_share": 0.234,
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
    assert "the closing evaluation (5 episodes) takes 23% of a chunk" in text


@pytest.mark.slow  # two programs compiled and timed (about 20 s): make bench runs it at size
def test_reset_point_times_both_wrappers_on_a_tiny_run():
    """The worker behind the ``reset`` section, on a tiny cart-pole run whose episodes end
    every 20 steps: both programs train and the ratio is of the rates it reports."""
    small = dict(hidden=(8,), batch_size=8, episode_length=20, buffer_size=200)
    small.update(segment_target_steps=50)
    point = bench.reset_point({"task": "cartpole", "seeds": 1, "rounds": 1, "overrides": small})
    rates = point["seed_steps_per_s"]
    assert point["segment_steps"] == 50 and set(rates) == {"shipped", "every_step"}
    assert all(r > 0 for r in rates.values())
    assert point["speedup"] == rates["shipped"] / rates["every_step"]


def test_reset_report_gives_both_rates_and_the_ratio_or_the_failure():
    rates = {"shipped": 210.0, "every_step": 200.0}
    text = bench.reset_report({"seeds": 2, "seed_steps_per_s": rates, "speedup": 1.05})
    assert "2 seed(s): 210 seed-steps/s resetting only where an episode ended" in text
    assert "200 resetting every seed on every step (1.05x)" in text
    assert "failed: exit 1" in bench.reset_report({"error": "exit 1"})


def test_split_timing_separates_the_evaluation_from_the_segments():
    """The quadruped's evaluation share: the chunk's time and its ``finish`` part, timed on a
    real segmented chunk (a tiny cart-pole one)."""
    from autosafe_jax.config import smoke_config
    from autosafe_jax.runner import SeedParallel
    from autosafe_jax.train import make_train

    config = smoke_config(segment_target_steps=50, eval_episodes=2)
    parallel = SeedParallel(make_train(config))
    program, _ = parallel.compile_segmented(parallel.initial_state())
    assert program.segments == 4
    times, finish = bench.time_split_chunks(program, parallel.initial_state(), 1, 200)
    assert len(times) == len(finish) == 1 and 0.0 < finish[0] < times[0]


def test_grid_programs_and_the_sweep_rate_both_ways():
    methods = bench.PAPER_METHODS.split(",")
    assert bench.sweep_programs("cartpole", methods, grid=True, seeds=5, devices=2) == [
        ["autosafe", "sac"],
        ["simplex", "adalam"],
        ["residual", "lyapunov"],
        ["lagrangian"],
    ]
    assert bench.sweep_programs("cartpole", methods, grid=True, seeds=1, devices=2) == [
        ["autosafe", "sac", "simplex", "adalam", "residual", "lyapunov"],
        ["lagrangian"],
    ]
    assert bench.sweep_programs("cartpole", methods, grid=False) == [[m] for m in methods]

    def point(runs, seconds):
        return {"runs": runs, "chunk_steps": 1000, "chunk_s": [seconds], "compile_s": 1.0}

    # grid: 30 runs x 1000 steps in 60 s; single: 30 runs x 1000 steps in 6 x 15 s.
    numbers = bench.grid_comparison(
        {"grid": [point(25, 50.0), point(5, 10.0)], "single": [point(5, 15.0)] * 6}
    )
    assert numbers["grid_seed_steps_per_s"] == 500.0
    assert numbers["single_seed_steps_per_s"] == 30_000 / 90.0
    assert abs(numbers["grid_speedup"] - 1.5) < 1e-12 and numbers["grid_compile_s"] == 2.0
    failed = bench.grid_comparison({"grid": [{"error": "exit 1"}], "single": [point(5, 1.0)]})
    assert failed["grid_speedup"] is None


def test_the_grid_in_another_dtype_is_compared_with_the_same_float32_sweep(tmp_path, monkeypatch):
    """``--grid-dtypes float32,bfloat16``: the grid's programs are measured a second time with
    bfloat16 products, in turn with the others, and its whole-sweep rate is divided by the
    float32 one-at-a-time sweep's; the issue's keys stay the float32 grid's. A list without
    float32, or with an unknown dtype, is refused before anything is measured."""
    assert bench.grid_modes("float32,bfloat16") == {
        "grid": "float32",
        "single": "float32",
        "grid-bfloat16": "bfloat16",
    }
    for bad in ("bfloat16", "float32,float16"):
        with pytest.raises(SystemExit, match=f"--grid-dtypes '{bad}': expected float32"):
            bench.grid_modes(bad)
    specs = []

    def fake(spec, devices):
        specs.append(spec)
        grid = len(spec["methods"]) > 1
        seconds = {"float32": 2.0, "bfloat16": 1.6}[spec["matmul_dtype"]] if grid else 1.5
        runs = len(spec["methods"]) * spec["seeds"]
        return {**spec, "runs": runs, "chunk_s": [seconds], "compile_s": 3.0}

    monkeypatch.setattr(bench, "measure", fake)
    out = tmp_path / "bench.json"
    bench.main(
        ["--quick", "--only", "grid", "--grid-dtypes", "float32,bfloat16", "--out", str(out)]
    )
    assert [(s["methods"], s["matmul_dtype"]) for s in specs] == [
        (["autosafe", "sac"], "float32"),
        (["autosafe"], "float32"),
        (["autosafe", "sac"], "bfloat16"),
        (["sac"], "float32"),
    ]
    result = json.loads(out.read_text())
    assert result["grid_speedup"] == pytest.approx(1.5)
    other = result["grid"]["cartpole"]["by_dtype"]["bfloat16"]
    assert other["grid_speedup"] == pytest.approx(1.5 * 2.0 / 1.6)
    assert other["grid_seed_steps_per_s"] == pytest.approx(4 * 100 / 1.6)
    with pytest.raises(SystemExit, match="--grid-dtypes"):
        bench.main(["--quick", "--only", "grid", "--grid-dtypes", "bf16", "--out", str(out)])
    assert len(specs) == 4


def test_the_cost_critics_make_sac_lagrangians_update_dearer_by_xlas_count():
    """The per-method count: SAC-Lagrangian's twin cost critics (a target, a loss and the
    actor's gradient through them) add most of the reward critics' work again, where AutoSafe's
    blend adds almost nothing to SAC's; AutoSafe's count is the one the flops section times."""
    autosafe = bench.method_update_flops("cartpole", "autosafe")
    sac = bench.method_update_flops("cartpole", "sac")
    lagrangian = bench.method_update_flops("cartpole", "lagrangian")
    assert 1.0 <= autosafe / sac < 1.01
    assert 1.5 < lagrangian / sac < 2.0


def test_the_two_sweeps_programs_are_measured_in_turn():
    """grid, single, grid, single, ..., then the longer sweep's rest: a machine slowing down
    midway (it did, by a quarter, in a run that measured all grid programs first) then weighs
    on both sweeps alike."""
    sweeps = {"grid": [["a", "b"], ["c"]], "single": [["a"], ["b"], ["c"]]}
    assert bench.alternated(sweeps) == [
        ("grid", ["a", "b"]),
        ("single", ["a"]),
        ("grid", ["c"]),
        ("single", ["b"]),
        ("single", ["c"]),
    ]
    assert sweeps["single"] == [["a"], ["b"], ["c"]]  # the caller's lists are left alone


def test_the_grid_table_lists_both_sweeps_programs_and_their_ratio(tmp_path):
    """publish's ``grid`` kind, on a bench file named as its source: every program of both
    sweeps with its runs (padded), compile time and rate, then the two whole sweeps' rates and
    compile times (summed over their programs) and the ratio."""
    from experiments.publish import render

    def point(methods, runs, padded, seconds):
        rate = runs * 1000 / seconds
        timing = dict(chunk_s=[seconds], compile_s=1.0, seed_steps_per_s=rate)
        return dict(methods=methods, runs=runs, padded_runs=padded, chunk_steps=1000, **timing)

    grid = [point(["autosafe", "sac"], 10, 10, 25.0)]
    single = [point(["autosafe"], 5, 6, 20.0), point(["sac"], 5, 6, 20.0)]
    numbers = bench.grid_comparison({"grid": grid, "single": single})
    (tmp_path / "bench.json").write_text(json.dumps({"grid": {"cartpole": numbers}}))
    lines = render(tmp_path.parent, f"{tmp_path.name}/bench.json", "grid").splitlines()[2:]
    assert lines == [
        "| cartpole | grid | AutoSafe + SAC | 10 (10) | 1.0 | 400 |",
        "| cartpole | one method at a time | AutoSafe | 5 (6) | 1.0 | 250 |",
        "| cartpole | one method at a time | SAC | 5 (6) | 1.0 | 250 |",
        "| cartpole | grid | **whole sweep** |  | 1.0 | **400** |",
        "| cartpole | one method at a time | **whole sweep** |  | 2.0 | **250** |",
        "| cartpole | grid / one at a time |  |  |  | **1.60x** |",
    ]


def test_quick_grid_section_writes_the_issue_keys_and_keeps_other_sections(
    tmp_path, monkeypatch, capsys
):
    """``--quick --only grid``: the grid's program and each method's alone are measured at the
    quick sizes (the measurement itself, ``program_point`` in a worker, is what
    ``make bench-gpu``'s smoke test runs), the issue's keys are written at the top level from
    their ratio, and the sections measured before are kept."""
    specs = []

    def fake(spec, devices):
        specs.append(spec)
        runs = len(spec["methods"]) * spec["seeds"]
        seconds = 2.0 if len(spec["methods"]) > 1 else 1.5  # the grid: 1.5x the single rate
        timed = [seconds] * spec["timed_chunks"]
        return {**spec, "runs": runs, "chunk_s": timed, "compile_s": 3.0}

    monkeypatch.setattr(bench, "measure", fake)
    out = tmp_path / "bench.json"
    out.write_text(json.dumps({"meta": {"when": "earlier"}, "peak": {"kept": True}}))
    bench.main(["--quick", "--only", "grid", "--out", str(out)])
    assert [s["methods"] for s in specs] == [["autosafe", "sac"], ["autosafe"], ["sac"]]
    assert all(s["kind"] == "program" and s["task"] == "cartpole" for s in specs)
    assert {(s["seeds"], s["chunk_steps"], s["timed_chunks"], s["buffer_size"]) for s in specs} == {
        (2, 100, 1, 1000)
    }
    result = json.loads(out.read_text())
    assert result["peak"] == {"kept": True} and result["meta"]["when"] == "earlier"
    assert result["grid_speedup"] == pytest.approx(1.5) and result["grid_seed_steps_per_s"] == 200
    assert result["single_seed_steps_per_s"] == pytest.approx(400 / 3)
    assert "grid" in result["meta"]["measured"] and "grid_speedup" in capsys.readouterr().out
    assert bench.WORKERS["program"] is bench.program_point


def test_the_scaling_table_of_another_task_trains_that_task_at_its_paper_buffer(monkeypatch):
    """``--scale-task quadrotor``: every scaling point trains the quadrotor at its own paper
    buffer (Table 2: 10^6), one point per seed count; an unknown task is refused by name."""
    specs = []
    monkeypatch.setattr(bench, "measure", lambda spec, devices: specs.append(spec) or {})
    argv = ["--only", "scaling", "--scale-task", "quadrotor", "--scale-seeds", "2,4,6"]
    result = bench.run_sections(bench.build_parser().parse_args(argv))
    assert [(s["task"], s["seeds"]) for s in specs] == [("quadrotor", n) for n in (2, 4, 6)]
    assert {s["buffer_size"] for s in specs} == {1_000_000} and len(result["scaling"]) == 3
    args = bench.build_parser().parse_args(["--only", "scaling", "--scale-task", "cartpol"])
    with pytest.raises(SystemExit, match="--scale-task 'cartpol' is not a task; valid: cartpole"):
        bench.run_sections(args)


def test_the_scaling_table_measures_each_product_dtype_at_every_point(monkeypatch):
    """``--scale-dtypes float32,bfloat16``: every seed count once per dtype, the bfloat16
    points asking for bfloat16 products and the float32 ones for the default (so they are the
    points other sections measure); the table marks the bfloat16 rows; a typo is refused."""
    specs = []
    monkeypatch.setattr(bench, "measure", lambda spec, devices: specs.append(spec) or {})
    argv = ["--only", "scaling", "--scale-task", "quadrotor", "--scale-seeds", "2,6"]
    bench.run_sections(
        bench.build_parser().parse_args([*argv, "--scale-dtypes", "float32,bfloat16"])
    )
    dtypes = [(s["seeds"], s.get("matmul_dtype")) for s in specs]
    assert dtypes == [(2, None), (6, None), (2, "bfloat16"), (6, "bfloat16")]
    point = dict(specs[2], buffer_size=10**6, devices=2, compile_s=1.0, steps_per_s_per_seed=1.0)
    point.update(seed_steps_per_s=2.0, peak_rss_mb=1.0)
    assert bench.train_rows([point], None, None)[0][:2] == ["quadrotor (bfloat16)", 2]
    with pytest.raises(SystemExit, match="--scale-dtypes 'bf16' is not a dtype; valid: float32"):
        bench.run_sections(bench.build_parser().parse_args([*argv, "--scale-dtypes", "bf16"]))


def test_the_precision_section_times_both_dtypes_of_one_program_side_by_side(monkeypatch):
    """Each task's program is measured once per matmul dtype with everything else equal; the
    ratio and the loop's GFLOP/s (seed-steps/s x the update's analytic FLOPs) follow."""
    specs = []

    def fake(spec, devices):
        specs.append(spec)
        if spec["kind"] == "chain":
            return {"chain_gflops": {"float32": 150.0, "bfloat16": 240.0}}
        return {
            "seeds": spec["seeds"],
            "seed_steps_per_s": 130.0 if "bf" in spec["matmul_dtype"] else 100.0,
        }

    monkeypatch.setattr(bench, "measure", fake)
    args = bench.build_parser().parse_args(["--only", "precision", "--precision-tasks", "cartpole"])
    section = bench.run_sections(args)["precision"]
    programs = [s for s in specs if s["kind"] == "program"]
    assert [s["matmul_dtype"] for s in programs] == ["float32", "bfloat16"]
    assert [{**s, "matmul_dtype": None} for s in programs][0] == {
        **programs[1],
        "matmul_dtype": None,
    }
    numbers = section["tasks"]["cartpole"]
    assert abs(numbers["speedup"] - 1.3) < 1e-12 and section["chain_gflops"]["bfloat16"] == 240.0
    flops = numbers["update_matmul_flops"]
    assert flops > 1e8 and abs(numbers["bfloat16"]["loop_gflops"] - 130.0 * flops / 1e9) < 1e-9
    assert "bfloat16 / float32" in bench.precision_report(section)


def test_the_meta_names_the_cpus_matrix_instruction_sets():
    """The same model name has come with AMX and without it: the meta records the flags."""
    from autosafe_jax.host import matrix_flags

    cpuinfo = "model name\t: AMD EPYC\nflags\t\t: fpu sse avx2 fma avx512f avx512_bf16 amx_tile\n"
    assert matrix_flags(cpuinfo) == ["avx2", "fma", "avx512f", "avx512_bf16", "amx_tile"]
    assert matrix_flags("model name\t: x\nflags : fpu sse\n") == [] == matrix_flags("")
    meta = bench.machine_meta(bench.build_parser().parse_args(["--only", "grid"]))
    assert isinstance(meta["cpu_flags"], list) and len(meta["host_fingerprint"]) == 12


def test_the_side_by_side_section_times_two_runs_in_each_layout_and_sums_each_pair(monkeypatch):
    from autosafe_jax import host

    specs = []

    def fake(spec, devices):
        specs.append((spec, devices))
        rate = {None: 60.0, "0": 110.0, "1": 100.0}[spec.get("cpus")] * spec["seeds"]
        return {"seeds": spec["seeds"], "seed_steps_per_s": rate}

    monkeypatch.setattr(bench, "measure", fake)
    monkeypatch.setattr(host, "split_cpus", lambda parts: ["0", "1"])
    args = bench.build_parser().parse_args(["--only", "side-by-side", "--side-tasks", "quadruped"])
    section = bench.run_sections(args)["side-by-side"]["quadruped"]
    one, pinned, free = bench.SIDE_BY_SIDE_LAYOUTS
    assert section["seed_steps_per_s"] == {one: 120.0, pinned: 210.0, free: 120.0}
    assert section["against_one_program"][pinned] == pytest.approx(1.75)
    program = [(s, d) for s, d in specs if s["seeds"] == 2]
    assert len(program) == 1 and program[0][1] == 2 and "cpus" not in program[0][0]
    pairs = [(s, d) for s, d in specs if s["seeds"] == 1]
    assert sorted(str(s["cpus"]) for s, _ in pairs) == ["0", "1", "None", "None"]
    assert {d for _, d in pairs} == {1} and all(s["parties"] == 2 for s, _ in pairs)
    barriers = {s["cpus"] is None: s["barrier"] for s, _ in pairs}
    assert len({s["barrier"] for s, _ in pairs}) == 2 == len(barriers)  # one barrier a pair


def test_a_worker_waits_at_the_barrier_until_its_partner_is_ready(tmp_path):
    import threading

    spec = {"barrier": str(tmp_path), "parties": 2}
    done = threading.Event()
    worker = threading.Thread(target=lambda: (bench.wait_for_partners(spec), done.set()))
    worker.start()
    assert not done.wait(0.5)  # alone, it waits
    (tmp_path / "ready-partner").touch()
    assert done.wait(10)
    worker.join()
    assert len(list(tmp_path.glob("ready-*"))) == 2
    bench.wait_for_partners({})  # without a barrier it returns at once


def test_the_side_by_side_section_is_left_out_with_fewer_than_two_cores(monkeypatch, capsys):
    from autosafe_jax import host

    monkeypatch.setattr(host, "split_cpus", lambda parts: None)
    monkeypatch.setattr(bench, "measure", lambda spec, devices: pytest.fail("measured"))
    args = bench.build_parser().parse_args(["--only", "side-by-side"])
    assert bench.run_sections(args)["side-by-side"] == {}
    assert "fewer than two CPU cores" in capsys.readouterr().err
