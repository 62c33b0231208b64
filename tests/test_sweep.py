"""The sweep CLI's checks and its device setting (no training: that is test_train's job)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.sweep import PAPER_METHODS, main, parse_methods


def test_methods_default_to_the_papers_and_unknown_names_list_the_valid_ones():
    assert parse_methods(None) == list(PAPER_METHODS)
    assert PAPER_METHODS[:3] == ("autosafe", "sac", "simplex") and len(PAPER_METHODS) == 7
    assert parse_methods(" simplex, cbf ") == ["simplex", "cbf"]
    with pytest.raises(SystemExit, match=r"unknown method\(s\) \['simplx'\].*simplex"):
        parse_methods("sac,simplx")


def test_unknown_task_and_bad_device_count_are_errors_naming_the_value():
    with pytest.raises(SystemExit, match="unknown task 'cartpol'.*cartpole"):
        main(["--task", "cartpol"])
    with pytest.raises(SystemExit, match="positive device count, got 0"):
        main(["--task", "cartpole", "--devices", "0"])


def test_devices_option_splits_the_cpu_before_jax_starts():
    # A fresh interpreter: this one's JAX backend is already running with one device. Importing
    # the package must not start JAX (no array work at import), or the setting comes too late.
    script = (
        "import autosafe_jax, autosafe_jax.runner, autosafe_jax.train\n"
        "from experiments.sweep import use_cpu_devices\n"
        "use_cpu_devices(3)\n"
        "import jax\n"
        "print(len(jax.devices('cpu')))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=600
    )
    assert result.stdout.strip().splitlines()[-1] == "3"


def test_cli_overrides_reach_the_config_and_short_runs_warn_that_they_never_update():
    from experiments.sweep import build_parser, sweep_config, warmup_warning

    parse = build_parser().parse_args
    paper = sweep_config(parse(["--task", "cartpole"]), "simplex")
    assert (paper.total_steps, paper.warmup_steps, paper.seeds) == (200_000, 1000, 5)
    assert warmup_warning(paper) is None
    smoke = sweep_config(parse(["--task", "glucose", "--steps", "400", "--seeds", "2"]), "sac")
    assert (smoke.total_steps, smoke.chunk_steps) == (400, 400)
    assert "400 env steps per seed do not exceed the 1000 warm-up steps" in warmup_warning(smoke)
    args = parse(["--task", "glucose", "--steps", "400", "--warmup-steps", "100"])
    assert sweep_config(args, "sac").warmup_steps == 100
    assert warmup_warning(sweep_config(args, "sac")) is None
    with pytest.raises(SystemExit, match="warmup_steps must be >= 0, got -1"):
        sweep_config(parse(["--task", "glucose", "--warmup-steps", "-1"]), "sac")
    with pytest.raises(SystemExit, match="multiple of chunk_steps"):
        sweep_config(parse(["--task", "glucose", "--steps", "15000"]), "sac")


def test_warmup_actions_default_to_the_tasks_and_the_option_overrides_them(capsys):
    from experiments.sweep import build_parser, sweep_config

    parse = build_parser().parse_args
    assert sweep_config(parse(["--task", "cartpole"]), "residual").warmup_actions == "uniform"
    assert sweep_config(parse(["--task", "quadrotor"]), "sac").warmup_actions == "policy"
    args = parse(["--task", "cartpole", "--warmup-actions", "policy"])
    assert sweep_config(args, "residual").warmup_actions == "policy"
    args = parse(["--task", "quadrotor", "--warmup-actions", "uniform"])
    assert sweep_config(args, "sac").warmup_actions == "uniform"
    with pytest.raises(SystemExit):
        parse(["--task", "cartpole", "--warmup-actions", "zero"])
    assert "invalid choice: 'zero'" in capsys.readouterr().err


def test_seed_steps_left_count_what_a_resumed_or_finished_run_still_needs(tmp_path):
    from autosafe_jax.config import paper_config
    from experiments.sweep import seed_steps_left

    config = paper_config("glucose", "sac", seeds=3)
    assert seed_steps_left(config, tmp_path / "new") == 3 * 100_000
    resumed = tmp_path / "resumed"
    resumed.mkdir()
    rows = [{"chunk": c, "seed_index": 0, "step": 10_000 * (c + 1)} for c in range(4)]
    (resumed / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert seed_steps_left(config, resumed) == 3 * 60_000
    (resumed / "done.json").write_text("{}")
    assert seed_steps_left(config, resumed) == 0


def test_empty_or_repeated_method_entries_are_refused():
    with pytest.raises(SystemExit, match=r"'autosafe,,sac' has an empty entry \(number 2\)"):
        parse_methods("autosafe,,sac")
    with pytest.raises(SystemExit, match="'sac,autosafe,sac' names sac more than once"):
        parse_methods("sac,autosafe,sac")


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--seeds", "0"], "seeds must be >= 1, got 0"),
        (["--steps", "-5"], "total_steps must be >= 1, got -5"),
    ],
)
def test_bad_numbers_are_refused_before_anything_is_written(tmp_path, option, message):
    out = tmp_path / "results"
    with pytest.raises(SystemExit, match=message):
        main(["--task", "glucose", "--methods", "sac", "--out", str(out), *option])
    assert not out.exists()


def test_an_unwritable_results_root_is_one_line_naming_it(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(SystemExit) as raised:
        main(["--task", "glucose", "--methods", "sac", "--out", str(blocker / "runs")])
    text = str(raised.value)
    assert "\n" not in text and f"--out '{blocker / 'runs'}'" in text
    assert "expected a writable directory" in text


def test_env_settings_reach_the_env_are_recorded_and_name_the_run_directory():
    from autosafe_jax.config import TrainConfig
    from autosafe_jax.tasks import make_env
    from experiments.sweep import build_parser, run_name, sweep_config

    args = build_parser().parse_args(
        ["--task", "cartpole", "--env", "x_goal=0.2", "--env", "cart_mass=2"]
    )
    config = sweep_config(args, "autosafe")
    assert config.env_overrides == (("cart_mass", 2.0), ("x_goal", 0.2))
    assert TrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert make_env(config).params.x_goal == 0.2 and make_env(config).params.cart_mass == 2.0
    assert run_name(config) == "autosafe@cart_mass=2.0@x_goal=0.2"
    other = sweep_config(
        build_parser().parse_args(["--task", "cartpole", "--env", "x_goal=0.3"]), "autosafe"
    )
    assert run_name(other) != run_name(config)
    assert run_name(sweep_config(build_parser().parse_args(["--task", "cartpole"]), "sac")) == "sac"
    tuple_args = build_parser().parse_args(["--task", "quadrotor", "--env", "goal=1,1,2"])
    goal = sweep_config(tuple_args, "sac")
    assert (
        goal.env_overrides == (("goal", (1.0, 1.0, 2.0)),)
        and run_name(goal) == "sac@goal=1.0_1.0_2.0"
    )
    assert TrainConfig.from_dict(json.loads(json.dumps(goal.to_dict()))) == goal


@pytest.mark.parametrize(
    "task, setting, message",
    [
        ("cartpole", "x_gol=1", "'x_gol' is not a cartpole parameter; valid: cart_mass"),
        ("cartpole", "x_goal=far", "--env x_goal='far': expected float"),
        ("cartpole", "x_goal", "expected KEY=VALUE"),
        ("cartpole", "episode_length=9", "use --set episode_length=N"),
        ("quadrotor", "goal=1,2", "expected 3 comma-separated numbers"),
        ("quadruped", "control=1", "'control' is not a quadruped parameter"),
    ],
)
def test_bad_env_settings_are_one_line_errors_naming_them(task, setting, message):
    from experiments.sweep import build_parser, sweep_config

    args = build_parser().parse_args(["--task", task, "--env", setting])
    with pytest.raises(SystemExit, match=message):
        sweep_config(args, "sac")


def test_the_compile_cache_is_the_option_else_the_variable_else_under_out(monkeypatch, tmp_path):
    from experiments.sweep import CACHE_VARIABLE, compile_cache_dir

    monkeypatch.delenv(CACHE_VARIABLE, raising=False)
    assert compile_cache_dir(None, tmp_path) == tmp_path / ".jax_cache"
    assert compile_cache_dir("none", tmp_path) is None
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "shared"))
    assert compile_cache_dir(None, tmp_path) == tmp_path / "shared"
    assert compile_cache_dir("mine", tmp_path) == Path("mine")
    monkeypatch.setenv(CACHE_VARIABLE, "none")
    assert compile_cache_dir(None, tmp_path) is None


def test_a_changed_config_of_a_later_program_is_refused_before_the_first_trains(
    tmp_path, monkeypatch
):
    """``check_runs``: every run's config is checked before any program trains, so a sweep
    whose third run was started with other settings stops at once, naming it."""
    import experiments.sweep as sweep
    from autosafe_jax.config import paper_config

    configs = [paper_config("glucose", m, seeds=1) for m in ("sac", "autosafe", "simplex")]
    dirs = [tmp_path / c.method for c in configs]
    dirs[2].mkdir()
    changed = paper_config("glucose", "simplex", seeds=2).to_dict()
    (dirs[2] / "config.json").write_text(json.dumps(changed))
    trained = []
    monkeypatch.setattr(sweep, "train_program", lambda members, *_: trained.append(members))
    with pytest.raises(
        SystemExit, match=r"simplex holds a run with a different config \(seeds: st"
    ):
        sweep.run_programs([[0], [1, 2]], configs, dirs, [0, 0, 0], [])
    assert trained == [] and (dirs[0] / "config.json").exists()


def test_a_stop_outside_a_chunk_is_named_with_the_command_that_resumes(monkeypatch, capsys):
    """A stop that no chunk located (while a program compiles, say) says which sweep stopped
    and that no finished chunk is lost; a located one is printed as the training loop said."""
    import experiments.sweep as sweep
    from autosafe_jax.config import paper_config
    from autosafe_jax.stop import RunInterrupted

    configs = [paper_config("glucose", "sac", seeds=1)]
    monkeypatch.setattr(sweep, "check_runs", lambda *_: None)
    for where, expected in (
        ("", "sweep glucose stopped by SIGTERM; no finished chunk is lost"),
        (
            "[glucose/sac] stopped by SIGTERM inside chunk 3",
            "[glucose/sac] stopped by SIGTERM inside chunk 3",
        ),
    ):

        def stop(*_, where=where):
            raise RunInterrupted(15, where)

        monkeypatch.setattr(sweep, "train_program", stop)
        assert (
            sweep.run_programs([[0]], configs, [Path("unused")], [0], ["--task", "glucose"]) == 143
        )
        lines = capsys.readouterr().err.strip().splitlines()
        assert lines[0] == expected
        assert lines[1].endswith("-m experiments.sweep --task glucose")


def test_a_ctrl_c_while_the_figure_is_drawn_loses_only_the_figure(monkeypatch, capsys, tmp_path):
    """The runs are finished when the figure is drawn: a Ctrl-C then ends the sweep with 130
    and one line that says so and gives the command that draws the figure."""
    import argparse
    import time

    import experiments.plot as plot
    import experiments.sweep as sweep

    def interrupted(*_):
        raise KeyboardInterrupt

    monkeypatch.setattr(plot, "plot_task", interrupted)
    args = argparse.Namespace(task="glucose", seeds=5)
    code = sweep.finish_with_figure(args, ["sac"], tmp_path, time.perf_counter())
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 130 and lines[0].startswith("sweep glucose: sac x 5 seeds done in ")
    assert "every run is finished" in lines[1]
    assert lines[1].endswith(f"python -m experiments.plot --task glucose --out {tmp_path}")


def test_cpus_are_parsed_as_cores_and_ranges_and_bad_values_are_one_line_errors():
    from autosafe_jax.host import parse_cpus, pin_to_cpus

    assert parse_cpus("0") == {0} and parse_cpus("0, 2-3") == {0, 2, 3}
    for bad in ("a", "1-x", "", "3-1"):
        with pytest.raises(SystemExit, match=f"--cpus '{bad}'"):
            parse_cpus(bad)
    with pytest.raises(SystemExit, match=r"names core\(s\) \[4096\] this process may not use"):
        pin_to_cpus("4096")


def test_the_cores_split_into_equal_consecutive_shares_or_none(monkeypatch):
    import os

    from autosafe_jax.host import split_cpus

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    assert split_cpus(2) == ["0,1", "2,3"] and split_cpus(3) == ["0", "1", "2"]
    assert split_cpus(1) == ["0,1,2,3"] and split_cpus(5) is None


PINNED_THREADS = """
import os, threading, time
from autosafe_jax.host import pin_to_cpus
core = min(os.sched_getaffinity(0))
waiting = threading.Event()
earlier = threading.Thread(target=waiting.wait)
earlier.start()
pin_to_cpus(str(core))
later = threading.Thread(target=waiting.wait)
later.start()
seen = [os.sched_getaffinity(t.native_id) for t in (earlier, later)]
waiting.set()
print(seen == [{core}, {core}], os.sched_getaffinity(0) == {core})
"""


def test_pinning_holds_for_the_threads_a_process_had_before_and_starts_after():
    if not hasattr(__import__("os"), "sched_setaffinity"):
        pytest.skip("no os.sched_setaffinity (not Linux)")
    result = subprocess.run(
        [sys.executable, "-c", PINNED_THREADS], capture_output=True, text=True, timeout=120
    )
    assert result.stdout.split() == ["True", "True"], result.stderr


# Slow: two paper-size sweeps in processes of their own (about 70 s); that pinning holds for
# every thread of a process is checked above.
@pytest.mark.slow
def test_a_sweep_pinned_to_one_core_repeats_the_numbers_of_one_on_all(tmp_path):
    """Paper sizes, so XLA's products are big enough to be split over threads: the pinned
    process has one core for its thread pool, the other all of them."""
    import os

    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("no os.sched_setaffinity (not Linux)")
    core = str(min(os.sched_getaffinity(0)))
    args = ["--task", "cartpole", "--methods", "autosafe", "--seeds", "1", "--devices", "1"]
    args += ["--steps", "1200", "--chunk-steps", "600", "--warmup-steps", "600", "--no-plot"]
    rows = {}
    for name, pinned in (("all", []), ("one", ["--cpus", core])):
        out = tmp_path / name
        command = [sys.executable, "-m", "experiments.sweep", *args, *pinned, "--out", str(out)]
        result = subprocess.run(command, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr[-2000:]
        lines = (out / "cartpole" / "autosafe" / "metrics.jsonl").read_text().splitlines()
        rows[name] = [json.loads(line) for line in lines]
    assert len(rows["all"]) == 2 and rows["all"] == rows["one"]
    assert rows["all"][-1]["critic_loss"] != rows["all"][0]["critic_loss"]  # it learned


def test_cpus_with_a_cluster_is_refused():
    with pytest.raises(SystemExit, match="--cpus pins a sweep on this machine"):
        main(["--task", "cartpole", "--cluster", "local-ray", "--cpus", "0"])
