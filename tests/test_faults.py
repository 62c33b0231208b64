"""Faults made for real: a second writer on a run directory, and a holder killed with -9."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from autosafe_jax.config import smoke_config
from autosafe_jax.runlock import LOCK_NAME, RunLockedError, writer_lock
from autosafe_jax.runner import DamagedFileError, read_metrics, run

ROOT = Path(__file__).parent.parent

HOLD = """
import sys, time
from autosafe_jax.runlock import writer_lock
with writer_lock(sys.argv[1]):
    print("holding", flush=True)
    time.sleep(600)
"""


def _holder(run_dir: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run_dir)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "holding"
    return proc


def test_a_second_writer_is_refused_naming_the_holder_and_a_dead_holder_never_blocks(tmp_path):
    run_dir = tmp_path / "cartpole" / "sac"
    run_dir.mkdir(parents=True)
    config = smoke_config("cartpole", "sac")
    holder = _holder(run_dir)
    try:
        with pytest.raises(RunLockedError, match=rf"is being trained by pid {holder.pid} on "):
            run(config, run_dir, log=lambda _: None)
        assert not (run_dir / "config.json").exists()  # refused before touching anything
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(timeout=60)
    assert (run_dir / LOCK_NAME).exists()  # left behind by the killed holder
    rows = run(config, run_dir, log=lambda _: None)
    assert rows == read_metrics(run_dir) and (run_dir / "done.json").exists()


def test_the_lock_is_released_when_the_block_ends_or_raises(tmp_path):
    with writer_lock(tmp_path):
        with pytest.raises(RunLockedError):
            # A second open file description conflicts even within one process.
            with writer_lock(tmp_path):
                pass
    with pytest.raises(KeyError):
        with writer_lock(tmp_path):
            raise KeyError("inside the block")
    with writer_lock(tmp_path):  # free again: acquiring does not raise
        pass


def test_a_second_sweep_on_the_same_out_exits_with_one_line_before_compiling(tmp_path):
    """The second of two programs is held by another process: the sweep refuses at once, with
    one line naming the holder, before it compiles or trains the first (``check_runs``)."""
    run_dir = tmp_path / "glucose" / "lyapunov"
    run_dir.mkdir(parents=True)
    holder = _holder(run_dir)
    try:
        args = ["--task", "glucose", "--methods", "sac,lyapunov", "--one-method-at-a-time"]
        args += ["--seeds", "1", "--steps", "200", "--devices", "1", "--no-plot"]
        done = subprocess.run(
            [sys.executable, "-m", "experiments.sweep", *args, "--out", str(tmp_path)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(timeout=60)
    assert done.returncode == 1
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {run_dir} is being trained by pid {holder.pid}"), done.stderr
    assert "Traceback" not in done.stderr and "compil" not in done.stderr
    assert not (tmp_path / "glucose" / "sac" / "metrics.jsonl").exists()


def _sweep(out: Path | None, methods: str = "sac") -> list[str]:
    """A three-chunk glucose sweep (``--out`` left off when ``out`` is None) with layers of 32,
    which train in half the time of the paper's. Every test here trains the same program,
    which the session's compile cache (conftest) then compiles once."""
    args = ["--task", "glucose", "--methods", methods, "--seeds", "1", "--steps", "1500"]
    chunks = ["--chunk-steps", "500", "--warmup-steps", "100", "--devices", "1", "--no-plot"]
    chunks += ["--set", "hidden=32,32"]
    where = [] if out is None else ["--out", str(out)]
    return [sys.executable, "-m", "experiments.sweep", *args, *chunks, *where]


@pytest.mark.parametrize(
    ("signum", "methods"),
    # Both signals take the same handler (autosafe_jax.stop); the second case is a slow test.
    [(signal.SIGTERM, "autosafe,sac"), pytest.param(signal.SIGINT, "sac", marks=pytest.mark.slow)],
)
def test_a_stop_signal_says_where_the_run_stopped_and_keeps_every_finished_chunk(
    tmp_path, signum, methods
):
    """A real sweep (one method alone, or two in a grid program) stopped by SIGINT or SIGTERM
    once its first chunk is on disk: exit code 128 + signal, one line saying where it stopped
    and one with the command that resumes, no traceback; the rerun finishes with every chunk."""
    run_dir = tmp_path / "glucose" / "sac"
    command = _sweep(tmp_path, methods)
    proc = subprocess.Popen(
        command, cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True
    )
    deadline = time.monotonic() + 540
    while not read_metrics_safely(run_dir) and time.monotonic() < deadline:
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=300)
    if proc.returncode == 0:
        pytest.skip("the sweep finished before the signal arrived")
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    name = signal.Signals(signum).name
    assert lines[-2].startswith("[glucose/") and f"] stopped by {name}" in lines[-2], err
    assert lines[-1].startswith("resume with the same command: ") and "--steps 1500" in lines[-1]
    kept = read_metrics(run_dir)
    assert kept and not (run_dir / "done.json").exists()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = read_metrics(run_dir)
    assert [r["chunk"] for r in rows] == list(range(3)) and rows[: len(kept)] == kept


@pytest.mark.parametrize("after_s", [0.3, 1.0, 2.0])
def test_a_ctrl_c_in_the_sweeps_first_seconds_ends_it_with_the_one_line_stop(tmp_path, after_s):
    """SIGINT while the sweep still imports JAX (its first seconds): the sweep ends with
    130 and its stop line, no traceback, nothing trained. Before ``hold_stop_signals`` this
    printed a KeyboardInterrupt traceback, or Python dropped the exception inside JAX's
    garbage-collection callback and the sweep trained on as if no Ctrl-C had come."""
    proc = subprocess.Popen(
        _sweep(tmp_path, "sac"), cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL
    )
    time.sleep(after_s)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    err = err.decode()
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    lines = err.strip().splitlines()
    assert "stopped by SIGINT" in lines[-2], err
    assert lines[-1].startswith("resume with the same command: "), err
    assert not read_metrics_safely(tmp_path / "glucose" / "sac")


def test_a_stop_whose_exception_python_dropped_is_raised_after_the_segment():
    """A stop signal's ``RunInterrupted`` swallowed where it was raised (as Python does inside
    a garbage-collection callback) is raised by the chunk after that segment, and the next
    segment never runs; a signal held before the block raises as the block begins."""
    from autosafe_jax.runner import SegmentedChunk
    from autosafe_jax.stop import (
        RunInterrupted,
        hold_stop_signals,
        stop_on_signals,
        take_held_signal,
    )

    ran: list[int] = []

    def segment(state, sums):
        ran.append(len(ran))
        try:
            signal.raise_signal(signal.SIGTERM)
        except RunInterrupted:
            pass  # dropped, as in a GC callback
        return state, sums

    chunk = SegmentedChunk(lambda step: 0, segment, lambda state, sums: (state, {}), 3)
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with pytest.raises(RunInterrupted) as stop, stop_on_signals():
            chunk(SimpleNamespace(step=0))
        assert stop.value.signum == signal.SIGTERM and len(ran) == 1
        assert take_held_signal() is None  # the block leaves nothing held
        hold_stop_signals()
        signal.raise_signal(signal.SIGINT)  # recorded, not raised
        with pytest.raises(RunInterrupted) as early, stop_on_signals():
            ran.append(-1)  # never reached
        assert early.value.signum == signal.SIGINT and ran == [0]
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def read_metrics_safely(run_dir: Path) -> list[dict]:
    """The run's rows, or none while the file is missing or being replaced."""
    try:
        return read_metrics(run_dir)
    except (OSError, ValueError):
        return []


def _largest_file(step_dir: Path) -> Path:
    return max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def test_a_damaged_checkpoint_is_named_skipped_and_the_run_resumes_from_the_one_before(tmp_path):
    """Flipped bytes in the newest checkpoint's largest array file: loading a policy and
    resuming both use the checkpoint before, the damaged one is named and moved aside, and the
    run finishes with every chunk's rows."""
    from autosafe_jax import load_policy
    from autosafe_jax.ckpt_digest import verify_digest

    config = smoke_config("cartpole", "sac", total_steps=600)
    run_dir = tmp_path / "split"
    run(config, run_dir, log=lambda _: None, max_chunks=2)
    newest = run_dir / "checkpoints" / "1"
    assert verify_digest(newest) is None
    target = _largest_file(newest / "state")
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    assert "do not match their digest" in verify_digest(newest)
    lines: list[str] = []
    assert load_policy(run_dir).params is not None  # from checkpoint 0, read-only
    assert newest.exists()
    rows = run(config, run_dir, log=lines.append)  # bit-identical resume: tests/test_train.py
    assert [r["chunk"] for r in rows] == [0, 1, 2] and rows == read_metrics(run_dir)
    assert any("checkpoint 1 in" in ln and "is damaged" in ln and "skipped" in ln for ln in lines)
    assert any("resuming after chunk 0" in line for line in lines)
    assert len(list((run_dir / "damaged_checkpoints").iterdir())) == 1


def test_a_run_whose_every_checkpoint_is_damaged_is_refused_by_name(tmp_path):
    config = smoke_config("cartpole", "sac", total_steps=400)
    run_dir = tmp_path / "run"
    run(config, run_dir, log=lambda _: None, max_chunks=1)
    step = run_dir / "checkpoints" / "0"
    _largest_file(step / "state").unlink()
    with pytest.raises(ValueError, match=r"checkpoint 0: 1 file\(s\) missing"):
        from autosafe_jax import load_policy

        load_policy(run_dir)
    with pytest.raises(DamagedFileError, match=r"no checkpoint in .* verifies"):
        run(config, run_dir, log=lambda _: None)


def _can_mount_tmpfs() -> bool:
    probe = ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt 2>/dev/null"]
    try:
        return subprocess.run(probe, capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


FULL_DISK_SCRIPT = """
set -u
mount -t tmpfs -o size=1400k tmpfs "$MNT"
"$@" --out "$MNT/out" 2> "$LOGS/first.err"; echo $? > "$LOGS/first.rc"
ls -a "$MNT/out/glucose/sac/checkpoints" > "$LOGS/first.ls"
mount -o remount,size=64m "$MNT"
"$@" --out "$MNT/out" 2> "$LOGS/second.err"; echo $? > "$LOGS/second.rc"
cp "$MNT/out/glucose/sac/metrics.jsonl" "$LOGS/"
"""


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs unshare -rm to mount a small tmpfs")
def test_a_full_disk_ends_the_sweep_with_one_line_and_the_rerun_finishes(tmp_path):
    """A real sweep on a 1400-KiB tmpfs: checkpoint 0 (some 400 KiB, and the 1-MiB margin
    ``storage`` keeps free) fits, checkpoint 1 does not. The sweep exits 1 with one line naming
    the checkpoint, the bytes and the free space; no traceback and no temporary checkpoint is
    left; once the disk is larger the same command resumes from checkpoint 0 and finishes
    with every chunk."""
    mnt, logs = tmp_path / "mnt", tmp_path / "logs"
    mnt.mkdir()
    logs.mkdir()
    # The compile cache (the session's, conftest) lies outside the small disk.
    env = {**os.environ, "MNT": str(mnt), "LOGS": str(logs)}
    script = ["unshare", "-rm", "sh", "-c", FULL_DISK_SCRIPT, "sh", *_sweep(None)]
    subprocess.run(script, cwd=ROOT, env=env, check=True, timeout=600)
    first = (logs / "first.err").read_text()
    assert (logs / "first.rc").read_text().strip() == "1", first
    assert "Traceback" not in first and len(first.splitlines()) <= 6, first
    last = first.strip().splitlines()[-1]
    assert last.startswith("error: not enough space to write checkpoint 1 of [glucose/sac]"), last
    assert "plus 1.0 MiB kept free" in last and "resume with the same command" in last
    needed = re.search(r"it needs about ([0-9.]+) MiB .* has [0-9.]+ MiB free", last)
    assert needed and float(needed.group(1)) > 0, last  # checkpoint 0's size, not nothing
    assert (logs / "first.ls").read_text().split() == [".", "..", "0"]  # nothing partial
    second = (logs / "second.err").read_text()
    assert (logs / "second.rc").read_text().strip() == "0", second
    assert "resuming after chunk 0" in second and "damaged" not in second
    rows = read_metrics(logs)
    assert [r["chunk"] for r in rows] == [0, 1, 2]


def test_a_write_that_fails_midway_is_reported_once_and_its_partial_checkpoint_removed(
    tmp_path, capfd, monkeypatch
):
    """A file-size limit below the checkpoint's largest array file (the write then fails
    inside orbax's threads, past the free-space check): ``DiskFullError`` names the
    checkpoint and the cause, the writer's own tracebacks go to a log file instead of stderr,
    the partial checkpoint is removed, and the run resumes and finishes once the limit is
    gone."""
    import resource
    import tempfile

    from autosafe_jax.storage import DiskFullError

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # a spare log stays in tmp_path
    # orbax may spread one checkpoint's arrays over several data files, more of them on a
    # loaded machine, so the limit is set against one array, not a file: with layers of 256,
    # each twin-critic kernel (and its two Adam moments) is 512 KiB of float32 that compresses
    # little and goes whole into one file, so a limit of 256 KiB stops that file, while the
    # writer's messages (20-30 kB) and the metadata files (under 40 kB) fit under it whole.
    config = smoke_config("cartpole", "sac", total_steps=600, hidden=(256, 256))
    run_dir = tmp_path / "run"
    run(config, run_dir, log=lambda _: None, max_chunks=1)
    limit = 256 * 1024
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
    capfd.readouterr()
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
        expected = r"could not write checkpoint 1 of \[cartpole/sac\].*File too large"
        with pytest.raises(DiskFullError, match=expected) as raised:
            run(config, run_dir, log=lambda _: None, max_chunks=1)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)
    error_text = capfd.readouterr().err
    assert "Traceback" not in error_text and "Event loop is closed" not in error_text
    kept = str(raised.value).rsplit("; the writer's own messages are in ", 1)
    assert len(kept) == 2 and Path(kept[1]) == run_dir / "checkpoint_error.log", raised.value
    assert "Traceback" in Path(kept[1]).read_text()
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["0"]
    rows = run(config, run_dir, log=lambda _: None)
    assert [r["chunk"] for r in rows] == [0, 1, 2]


NOISY = r"""
import ctypes, os, sys, time
from autosafe_jax.native_noise import drop_native_noise
drop_native_noise()
aot = (b"E1215 06:54:44.012687 19644 cpu_aot_loader.cc:220] Loading XLA:CPU AOT result. Target "
       b"machine feature +%s is not  supported on the host machine. Machine type ... SIGILL.\n")
os.write(2, aot % b"prefer-no-gather")
os.write(2, b"W1215 06:54:43.988524 19627 pjrt_executable.cc:642] Assume version compatibility. "
            b"PjRt-IFRT does not track XLA executable versions.\n")
os.write(2, b"real trouble\n")
os.write(2, aot % b"avx512f")
print("from python", file=sys.stderr, flush=True)
os.write(2, aot % b"prefer-no-scatter")
os.write(2, b"prompt> ")
time.sleep(0.4)
os.write(2, b"answer\n")
if sys.argv[1] == "crash":
    time.sleep(0.4)
    ctypes.string_at(0)
"""


@pytest.mark.parametrize("ending", ["exit", "crash"])
def test_the_cache_loads_harmless_native_notes_are_dropped_and_all_else_passes(ending):
    """XLA's notes on the tuning-only features +prefer-no-gather/scatter and PjRt's version
    note are dropped from fd 2; real lines (a missing ISA feature included), Python's own and
    an unfinished prompt line pass in order; a segfault's traceback still arrives; with
    AUTOSAFE_VERBOSE=1 nothing is dropped."""
    command = [sys.executable, "-c", NOISY, ending]
    quiet = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    verbose_env = {**os.environ, "AUTOSAFE_VERBOSE": "1"}
    verbose = subprocess.run(
        command, cwd=ROOT, capture_output=True, text=True, timeout=120, env=verbose_env
    )
    lines = quiet.stderr.splitlines()
    expected = ["real trouble", lines[1], "from python", "prompt> answer"]
    assert lines[:4] == expected and "+avx512f is not" in lines[1], quiet.stderr
    assert "prefer-no-" not in quiet.stderr and "PjRt-IFRT" not in quiet.stderr
    assert verbose.stderr.count("prefer-no-") == 2 and "PjRt-IFRT" in verbose.stderr
    if ending == "crash":
        assert quiet.returncode == -signal.SIGSEGV
        assert "Fatal Python error: Segmentation fault" in quiet.stderr, quiet.stderr
    else:
        assert quiet.returncode == 0 and len(lines) == 4, quiet.stderr


def test_the_stop_line_says_what_is_kept_and_what_is_trained_again():
    from autosafe_jax.stop import stopped_text

    early = stopped_text("[glucose/sac]", signal.SIGINT, 0, 500, None)
    assert "inside chunk 0 (steps 0-500), which will be trained again" in early
    assert early.endswith("the run keeps no checkpoint yet")
    later = stopped_text("[glucose/sac]", signal.SIGTERM, 3, 500, 2)
    assert "inside chunk 3 (steps 1500-2000)" in later and later.endswith("checkpoint of chunk 2")
    done = stopped_text("[glucose/sac]", signal.SIGTERM, 3, 500, 3)
    assert done.endswith("after checkpointing chunk 3; nothing is lost")


def test_messages_no_file_can_take_go_to_stderr_and_no_log_is_named(tmp_path, capfd, monkeypatch):
    """Neither the log beside the run nor a spare one in the temporary directory can be
    written (a file-size limit smaller than the text): the text is shown on stderr instead of
    being lost, and no log is named."""
    import tempfile

    from autosafe_jax import storage

    def refuse(*_args, **_kwargs):
        raise OSError(27, "File too large")

    monkeypatch.setattr(Path, "write_text", refuse)
    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    assert storage._pass_on("Traceback: the writer\n", tmp_path / "checkpoint_error.log") is None
    assert "Traceback: the writer" in capfd.readouterr().err
    assert not list(tmp_path.iterdir())
