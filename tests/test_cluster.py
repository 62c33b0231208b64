"""The sweep on a Ray cluster (``experiments.cluster``): the driver's pure parts, and a real
cluster of two nodes (a head and a worker node, separate raylets on 127.0.0.1) started here,
on which a two-method sweep gives exactly the local sweep's metrics, a killed worker is
retried and resumes, and a killed driver's rerun skips what is finished."""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from autosafe_jax.runlock import RunLockedError, writer_lock
from autosafe_jax.runner import read_metrics
from experiments import cluster as cl
from experiments.sweep import build_parser, main

ROOT = Path(__file__).parent.parent
TASK = "cartpole"
# Smoke sizes (autosafe_jax.config.SMOKE_SIZES) and 10 chunks, so that a run is still going
# when the tests below kill its worker or its driver after the first checkpoint (each chunk
# takes some 0.4 s, most of it the checkpoint's write).
SWEEP = [
    "--task", TASK, "--seeds", "1", "--steps", "2000", "--chunk-steps", "200",
    "--warmup-steps", "50", "--devices", "1", "--one-method-at-a-time", "--no-plot",
    "--set", "hidden=16,16", "--set", "batch_size=16", "--set", "buffer_size=1000",
    "--set", "eval_episodes=2", "--set", "episode_length=100", "--set", "insert_block=50",
]  # fmt: skip
METHODS = ("sac", "autosafe")
NO_RAY = (
    "import sys\n"
    "sys.modules['ray'] = None  # importing ray now fails\n"
    "from experiments.sweep import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)
HOLD = """
import sys, time
from autosafe_jax.runlock import writer_lock
with writer_lock(sys.argv[1]):
    print("holding", flush=True)
    time.sleep(600)
"""


# --- The driver's parts, without Ray ---------------------------------------------------------


def test_the_childs_options_are_the_drivers_less_the_clusters(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    parser = build_parser()
    given = [
        "--task", "glucose", "--seeds", "3", "--ste", "400", "--warmup-steps=100", "--seed", "7",
        "--set", "gamma=0.9", "--set", "hidden=8,8", "--env", "meal_size=2.5", "--verbose",
        "--compile-cache", "cache", "--cluster", "10.0.0.1:6379", "--cluster-cpus", "4",
        "--methods", "sac,autosafe,simplex", "--out", "results",
    ]  # fmt: skip
    args = parser.parse_args(given)
    argv = cl.child_argv(parser, args, ["sac", "autosafe"], Path(args.out))
    assert "--cluster" not in argv and "--cluster-cpus" not in argv
    child = vars(parser.parse_args(argv))
    assert child.pop("methods") == "sac,autosafe" and child.pop("out") == str(tmp_path / "results")
    assert child.pop("compile_cache") == str(tmp_path / "cache") and child.pop("no_plot")
    cluster_options = ("cluster", "cluster_cpus", "cluster_gpus")
    assert [child.pop(name) for name in cluster_options] == [None, 2, 0]
    driver = vars(args)
    for name in ("methods", "out", "compile_cache", "no_plot", *cluster_options):
        driver.pop(name)
    assert child == driver  # every other option reaches the child as the driver parsed it


def test_cluster_options_are_checked_in_one_line_before_anything_runs(tmp_path, monkeypatch):
    out = tmp_path / "results"
    base = ["--task", "glucose", "--methods", "sac", "--out", str(out)]
    with pytest.raises(SystemExit, match=r"^error: --cluster-cpus must be a positive CPU count"):
        main([*base, "--cluster", "local-ray", "--cluster-cpus", "0"])
    with pytest.raises(SystemExit, match=r"^error: --cluster-gpus must be >= 0, got -1$"):
        main([*base, "--cluster", "local-ray", "--cluster-gpus", "-1"])
    with pytest.raises(SystemExit, match=r"need --cluster ADDRESS$"):
        main([*base, "--cluster-cpus", "1"])
    assert not out.exists()
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(SystemExit, match=r"^error: --cluster needs Ray: pip install -e '\.\["):
        cl.connect("local-ray", 1)
    with pytest.raises(SystemExit, match=r"^error: nothing answers at --cluster 127.0.0.1:1 "):
        cl.check_reachable("127.0.0.1:1")


def _metrics(run_dir: Path, steps: list[int]) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    rows = [{"chunk": i, "seed_index": 0, "step": s} for i, s in enumerate(steps)]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_the_progress_view_reads_steps_rates_and_etas_from_the_run_directories(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    watches = [cl.RunWatch("[t/a]", 2, 1000, a), cl.RunWatch("[t/b]", 1, 1000, b)]
    for now, steps in ((0.0, []), (5.0, [100]), (15.0, [100, 200])):
        _metrics(a, steps)
        watches[0].observe(now)
        watches[1].observe(now)  # b has no metrics.jsonl: step 0, no rate
    assert cl.run_line(watches[0]) == "[t/a] step 200/1000 (20%) | 20 seed-steps/s | ETA 1m20s"
    assert cl.run_line(watches[1]).endswith(
        "step 0/1000 (0%) | queued, compiling or in its first chunks"
    )
    assert cl.overall_line(watches, 75.0) == (
        "sweep (1m15s in): 0/2 runs finished | 400/3000 seed-steps (13%) | 20 seed-steps/s | "
        "ETA 2m10s"
    )
    b.mkdir()
    (b / "done.json").write_text("{}")
    watches[1].observe(20.0)
    assert cl.run_line(watches[1]) == "[t/b] finished (1000 steps x 1 seeds)"
    assert cl.overall_line(watches, 80.0).startswith("sweep (1m20s in): 1/2 runs finished | 1400/")


def test_resource_warning_and_failure_reasons_are_one_line():
    nodes = [{"Alive": True, "Resources": {"CPU": 1.0}}, {"Alive": False, "Resources": {"CPU": 8}}]
    assert cl.resource_warning(nodes, 1, 0) is None
    warning = cl.resource_warning(nodes, 2, 0)
    assert "no node of the cluster has 2 CPUs and 0 GPUs" in warning and "1 CPUs/0 GPUs" in warning

    class Wrapped(Exception):
        cause = cl.ProgramFailed("[t/sac] exited with code 1 on h: error: boom (log: x)")

    assert cl.failure_reason(Wrapped("traceback\n...")) == str(Wrapped.cause)
    assert cl.failure_reason(RuntimeError("worker died\nmore")) == "RuntimeError: worker died"


def test_the_lock_mark_is_what_a_locked_run_says(tmp_path):
    with writer_lock(tmp_path):
        with pytest.raises(RunLockedError) as raised:
            with writer_lock(tmp_path):
                pass
    assert cl.LOCKED_MARK in str(raised.value)


PARENT = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], stdout=subprocess.PIPE, text=True)
print(child.pid, child.stdout.readline().strip(), flush=True)
time.sleep(600)
"""
CHILD = """
import os, time
from experiments.cluster import die_with_parent
die_with_parent(os.getppid())
print("armed", flush=True)
time.sleep(600)
"""


def test_the_training_child_dies_with_its_parent(tmp_path):
    """``die_with_parent`` alone, without Ray (whose raylet also ends a dead worker's process
    group): the parent killed with SIGKILL, its child is gone at once rather than orphaned."""
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, CHILD], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    pid, state = parent.stdout.readline().split()
    assert state == "armed" and not _dead(int(pid))
    parent.kill()
    parent.wait(timeout=30)
    try:
        _wait(lambda: _dead(int(pid)), 10, f"the child {pid} to die with its parent")
    finally:
        if not _dead(int(pid)):
            os.kill(int(pid), signal.SIGKILL)


def test_a_failing_program_raises_with_the_childs_last_line_and_its_log(tmp_path):
    log = tmp_path / "logs" / "x.log"
    with pytest.raises(cl.ProgramFailed) as raised:
        cl.train_program(["--task", "nope"], str(ROOT), str(log), "[nope/sac]")
    text = str(raised.value)
    assert text.startswith("[nope/sac] exited with code 1 on ") and "\n" not in text
    assert "error: unknown task 'nope'" in text and f"(log: {log})" in text
    assert re.search(
        r"^--- attempt on .*: ray worker pid \d+, training pid \d+$", log.read_text(), re.M
    )


# --- A real cluster ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """One XLA compile cache for every sweep of this file (the same programs each time)."""
    return tmp_path_factory.mktemp("jax-cache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache) -> tuple[Path, subprocess.CompletedProcess]:
    """The two-method sweep run locally, with Ray made unimportable."""
    out = tmp_path_factory.mktemp("local")
    argv = [
        *SWEEP,
        "--methods",
        ",".join(METHODS),
        "--compile-cache",
        str(cache),
        "--out",
        str(out),
    ]
    done = subprocess.run(
        [sys.executable, "-c", NO_RAY, *argv], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    return out, done


@pytest.fixture(scope="module")
def cluster():
    """A head and a worker node of one CPU each on 127.0.0.1, stopped at the end whatever
    happens (``local_cluster``'s finally: each node's process group, by id)."""
    pytest.importorskip(
        "ray", reason="needs the extra .[cluster] (ray==2.61.0; make test installs it)"
    )
    with cl.local_cluster(nodes=2, cpus_per_node=1, timeout_s=90) as running:
        yield running


def _driver(running: cl.LocalCluster, out: Path, methods: str, cache: Path) -> subprocess.Popen:
    argv = [*SWEEP, "--methods", methods, "--compile-cache", str(cache), "--out", str(out)]
    argv += ["--cluster", running.address, "--cluster-cpus", "1"]
    return subprocess.Popen(
        [sys.executable, "-m", "experiments.sweep", *argv],
        cwd=ROOT,
        env=running.env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        time.sleep(0.05)


def _rows(run_dir: Path) -> list[dict]:
    try:
        return read_metrics(run_dir)
    except (OSError, ValueError):
        return []


def _attempts(log: Path) -> list[tuple[int, int]]:
    """(Ray worker pid, training pid) of each attempt in a program's log."""
    found = re.findall(r"ray worker pid (\d+), training pid (\d+)", log.read_text())
    return [(int(w), int(c)) for w, c in found]


def _dead(pid: int) -> bool:
    try:
        return "State:\tZ" in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return True


def _finish(proc: subprocess.Popen, timeout_s: float = 240) -> str:
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"the driver ran past {timeout_s} s: {err[-2000:]}")
    assert proc.returncode == 0, err[-3000:]
    return err


def test_a_killed_training_child_is_started_again_and_resumes(reference, cache, tmp_path):
    """The task's own retry, without Ray: SIGKILL to the training process alone (as the
    kernel's OOM killer would) after its first checkpoint; ``train_program`` starts a new
    child, which resumes and ends with the uninterrupted run's rows."""
    run_dir, log = tmp_path / TASK / "sac", tmp_path / "sac.log"
    command = [*SWEEP, "--methods", "sac", "--compile-cache", str(cache), "--out", str(tmp_path)]
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        task = pool.submit(cl.train_program, command, str(ROOT), str(log), f"[{TASK}/sac]")
        _wait(lambda: _rows(run_dir) or task.done(), 180, "the first checkpoint")
        _, child = _attempts(log)[-1]
        assert not (run_dir / "done.json").exists(), "the run finished before the kill"
        os.kill(child, signal.SIGKILL)
        assert task.result(timeout=240).startswith(f"sweep {TASK}: sac x 1 seeds done in ")
    assert len(_attempts(log)) == 2
    assert "resuming after chunk" in log.read_text().split("--- attempt")[-1]
    assert read_metrics(run_dir) == read_metrics(reference[0] / TASK / "sac")


def test_without_cluster_the_sweep_never_imports_ray(reference):
    out, done = reference
    assert done.returncode == 0, done.stderr[-3000:]
    assert all((out / TASK / m / "done.json").exists() for m in METHODS)


def test_a_sweep_on_the_cluster_gives_the_local_sweeps_metrics_exactly(
    cluster, reference, cache, tmp_path
):
    """Both programs as Ray tasks, one per node: each run's metrics.jsonl rows equal the local
    sweep's exactly (the same command line in the child, the same device count on the same
    machine, so the same XLA program and the same bits)."""
    err = _finish(_driver(cluster, tmp_path, ",".join(METHODS), cache))
    for method in METHODS:
        rows = read_metrics(tmp_path / TASK / method)
        assert len(rows) == 10 and rows == read_metrics(reference[0] / TASK / method), method
        assert len(_attempts(tmp_path / TASK / ".cluster" / f"{method}.log")) == 1
    assert "sweep (" in err and "2/2 runs finished | 4000/4000 seed-steps (100%)" in err


def test_a_killed_worker_is_retried_and_the_run_ends_with_the_uninterrupted_metrics(
    cluster, reference, cache, tmp_path
):
    """SIGKILL to the Ray worker running the task, after the run's first checkpoint: its
    training child dies with it, Ray retries the task, which resumes from the checkpoint and
    ends with exactly the uninterrupted run's rows."""
    run_dir, log = tmp_path / TASK / "sac", tmp_path / TASK / ".cluster" / "sac.log"
    driver = _driver(cluster, tmp_path, "sac", cache)
    _wait(lambda: _rows(run_dir), 180, "the first checkpoint")
    worker, child = _attempts(log)[-1]
    assert not (run_dir / "done.json").exists(), "the run finished before the kill"
    os.kill(worker, signal.SIGKILL)
    _wait(lambda: _dead(child), 30, f"training pid {child} to die with its worker {worker}")
    _finish(driver)
    attempts = _attempts(log)
    assert len(attempts) == 2 and attempts[1][0] != worker
    assert "resuming after chunk" in log.read_text().split("--- attempt")[-1]
    assert read_metrics(run_dir) == read_metrics(reference[0] / TASK / "sac")


@pytest.mark.slow  # two drivers, a kill and Ray's restart pause: about a minute
def test_a_killed_drivers_rerun_skips_finished_runs_and_resumes_the_others(
    cluster, reference, cache, tmp_path
):
    """A finished run (autosafe, from an earlier sweep) and one in progress (sac): the driver
    is killed after sac's first checkpoint, and Ray ends its task (the training child dies).
    A process holding sac's lock stands for a task Ray had not ended yet: the rerun's task
    waits for it, then resumes sac; autosafe is never submitted nor touched."""
    finished = tmp_path / TASK / "autosafe"
    shutil.copytree(reference[0] / TASK / "autosafe", finished)
    stamps = {p: p.stat().st_mtime_ns for p in finished.rglob("*") if p.is_file()}
    run_dir, log = tmp_path / TASK / "sac", tmp_path / TASK / ".cluster" / "sac.log"
    driver = _driver(cluster, tmp_path, ",".join(METHODS), cache)
    _wait(lambda: _rows(run_dir), 180, "sac's first checkpoint")
    _, child = _attempts(log)[-1]
    driver.kill()
    driver.communicate(timeout=60)
    _wait(lambda: _dead(child), 60, f"Ray to end the killed driver's task (training pid {child})")
    # No attempt of the killed driver's task may still start: every child it logged stays dead
    # past the pause before a restart (a worker being torn down dies within it).
    time.sleep(cl.RESTART_PAUSE_S + 2.0)
    assert all(_dead(pid) for _, pid in _attempts(log)), _attempts(log)
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run_dir)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "holding"
        rerun = _driver(cluster, tmp_path, ",".join(METHODS), cache)
        _wait(lambda: cl.LOCKED_MARK in log.read_text(), 180, "the rerun to find sac locked")
    finally:
        holder.kill()
        holder.wait(timeout=60)
    err = _finish(rerun)
    assert f"[{TASK}/autosafe] already finished" in err
    assert len(_attempts(log)) == 3  # the killed driver's, the locked one, the resumed one
    assert "resuming after chunk" in log.read_text().split("--- attempt")[-1]
    assert read_metrics(run_dir) == read_metrics(reference[0] / TASK / "sac")
    assert not (tmp_path / TASK / ".cluster" / "autosafe.log").exists()
    assert stamps == {p: p.stat().st_mtime_ns for p in finished.rglob("*") if p.is_file()}


def test_a_program_that_fails_ends_the_driver_with_one_line_naming_the_run(
    cluster, reference, cache, tmp_path
):
    """A run directory holding another configuration: the task's child refuses it, and the
    driver exits 1 with one line naming the run, the child's error and its log."""
    run_dir = tmp_path / TASK / "sac"
    run_dir.mkdir(parents=True)
    config = json.loads((reference[0] / TASK / "sac" / "config.json").read_text())
    (run_dir / "config.json").write_text(json.dumps({**config, "gamma": 0.5}))
    driver = _driver(cluster, tmp_path, "sac", cache)
    _, err = driver.communicate(timeout=240)
    assert driver.returncode == 1, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"error: 1 program(s) failed: [{TASK}/sac] exited with code 1 on "), last
    assert "holds a run with a different config" in last and "gamma" in last
    assert last.endswith(f"(log: {tmp_path / TASK / '.cluster' / 'sac.log'})"), last


def test_ctrl_c_stops_the_driver_with_the_command_that_resumes(cluster, cache, tmp_path):
    driver = _driver(cluster, tmp_path, "sac", cache)
    seen = []
    while not seen or "program(s) as Ray tasks" not in seen[-1]:
        seen.append(driver.stderr.readline())
        assert seen[-1], "".join(seen)  # the driver exited before submitting
    driver.send_signal(signal.SIGINT)
    _, err = driver.communicate(timeout=120)
    assert driver.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("stopped by SIGINT: Ray ends this driver's tasks with it"), last
    assert "resume with the same command: " in last and f"--cluster {cluster.address}" in last


def test_the_parser_round_trip_keeps_working_for_every_option_kind():
    """``child_argv`` handles the parser's kinds of option (flags, values, repeated values);
    a new kind would need handling there."""
    kinds = {type(a) for a in build_parser()._actions}
    known = {
        argparse._HelpAction,
        argparse._StoreAction,
        argparse._StoreTrueAction,
        argparse._AppendAction,
    }
    assert kinds <= known, kinds - known
