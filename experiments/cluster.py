"""The sweep on a Ray cluster (``python -m experiments.sweep ... --cluster ADDRESS|local-ray``).

Each program of the sweep (one method alone, or a grid of methods: ``experiments.sweep.main``
builds the list) becomes one Ray task, which trains it in a child process running the very same
command line as a local sweep, ``python -m experiments.sweep --methods <its methods> ...
--no-plot``, on whichever node Ray picks. The run directories live under ``--out``, which must be
storage that every node sees (NFS, a cluster file system): the child resumes a run from its
checkpoint wherever it lands and skips finished runs (``done.json``), exactly as a local sweep.

Faults:

- A killed worker (or a lost node): Ray retries the task (``TASK_RETRIES`` times); the child
  of the killed worker dies with it (``die_with_parent``), so it never holds the run's writer
  lock past its worker, and the retried task resumes from the last checkpoint: the final
  metrics equal an uninterrupted run's (``tests/test_cluster.py``). A training process killed
  alone (the kernel's OOM killer) is started again by its task, and resumes the same way.
- A killed driver: Ray ends the job's tasks when the driver's connection drops (their workers
  are killed, their children with them). Re-running the same command submits only the
  unfinished runs; should a task of the old driver still hold a run's lock, the new task waits
  for it (``LOCK_WAIT_S``) and then fails naming the holder.
- A task that fails for good (the child exits non-zero after its retries): the driver keeps
  following the others, then exits 1 with one line naming every failed run and its log.

Each task's output goes to ``<out>/<task>/.cluster/<runs>.log`` (one header line per attempt:
node, Ray worker pid, training pid). The driver prints one progress view about every
``PROGRESS_EVERY_S`` seconds, read from each run's ``metrics.jsonl`` and ``done.json``.

    python -m experiments.cluster --measure        # local sweep vs a 2-node local cluster

writes ``docs/bench/cluster.json`` (the scaling note in docs/getting-started.md). Ray is the
optional extra ``.[cluster]``; this module imports it only inside the functions that need it.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import platform
import secrets
import shlex
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from autosafe_jax.config import TrainConfig

# Ray retries a task whose worker died (killed, out of memory, node lost) this many times.
TASK_RETRIES = 3
# How long a task waits for a run's writer lock held by another process (a task of a killed
# driver that Ray has not ended yet), polling every LOCK_POLL_S, before it fails.
LOCK_WAIT_S = 120.0
LOCK_POLL_S = 5.0
# The text of runlock.RunLockedError that the child's last line carries (tested there).
LOCKED_MARK = "is being trained by"
# A child killed by a signal is started again only after this pause: when Ray is tearing the
# task down (its driver was killed) the worker dies meanwhile, and no new child takes the lock.
RESTART_PAUSE_S = 5.0
PROGRESS_EVERY_S = 10.0
WAIT_SLICE_S = 1.0  # the longest the driver waits on Ray before it looks for a stop signal
# The sweep's options that the driver sets for each child itself (or that only the driver uses).
DRIVER_ONLY = ("help", "cluster", "cluster_cpus", "cluster_gpus", "methods", "out", "no_plot")
PR_SET_PDEATHSIG = 1
CLUSTER_EXTRA = "pip install -e '.[cluster]' (ray==2.61.0)"

# The child: dies with its parent (the Ray worker), then runs the sweep's main on its argv.
LAUNCHER = (
    "import sys\n"
    "from experiments.cluster import die_with_parent\n"
    "die_with_parent(int(sys.argv[1]))\n"
    "from experiments.sweep import main\n"
    "sys.exit(main(sys.argv[2:]))\n"
)


class ProgramFailed(RuntimeError):
    """A program's child sweep exited non-zero; the text names the runs, the code, the node,
    the child's last line and its log."""


def die_with_parent(parent_pid: int) -> None:
    """Have Linux SIGKILL this process when its parent dies (``prctl(PR_SET_PDEATHSIG)``), so a
    killed Ray worker leaves no orphan holding a run's writer lock; exit at once if the parent
    ``parent_pid`` is already gone. Set in the child itself, not in a ``preexec_fn``, which
    Python documents as unsafe in a threaded parent such as a Ray worker."""
    if not sys.platform.startswith("linux"):
        print("warning: not Linux: a killed Ray worker may leave this process behind", flush=True)
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        print(f"error: the Ray worker (pid {parent_pid}) died before training began", flush=True)
        os._exit(1)


def child_argv(
    parser: argparse.ArgumentParser, args: argparse.Namespace, methods: list[str], out: Path
) -> list[str]:
    """The sweep options that give the child the driver's configuration: every option the
    driver was given (as parsed, so abbreviations and ``--opt=value`` forms are normalised),
    less the cluster's, with ``--methods`` the program's, ``--out`` absolute and
    ``--no-plot`` (the driver draws the figure once all runs are done)."""
    argv: list[str] = []
    for action in parser._actions:
        if action.dest in DRIVER_ONLY or not action.option_strings:
            continue
        value = getattr(args, action.dest)
        if value == action.default:
            continue
        flag = max(action.option_strings, key=len)
        if action.nargs == 0:
            argv.append(flag)
        elif isinstance(value, list):
            argv += [part for item in value for part in (flag, str(item))]
        else:
            argv += [flag, str(value)]
    if args.compile_cache not in (None, "none"):
        argv[argv.index("--compile-cache") + 1] = str(Path(args.compile_cache).resolve())
    return [*argv, "--methods", ",".join(methods), "--out", str(out.resolve()), "--no-plot"]


def program_label(task: str, run_dirs: list[Path]) -> str:
    """``[task/sac]``, or ``[task/autosafe+sac]`` for a grid program's runs."""
    return f"[{task}/{'+'.join(d.name for d in run_dirs)}]"


def log_path(out: Path, task: str, run_dirs: list[Path]) -> Path:
    """Where a program's task writes its child's output: ``<out>/<task>/.cluster/<runs>.log``."""
    return out.resolve() / task / ".cluster" / f"{'+'.join(d.name for d in run_dirs)}.log"


def last_line(path: Path, offset: int) -> str:
    """The last non-empty line written to ``path`` after byte ``offset`` ('' if none)."""
    with open(path, "rb") as handle:
        handle.seek(offset)
        lines = handle.read().decode(errors="replace").strip().splitlines()
    return lines[-1].strip() if lines else ""


def run_child(command: list[str], cwd: str, log: Path) -> tuple[int, str, int]:
    """Run one attempt of the child sweep with its output appended to ``log``, after a header
    line naming the node, this Ray worker's pid and the training pid; returns its exit code,
    its last line and its pid."""
    log.parent.mkdir(parents=True, exist_ok=True)
    offset = log.stat().st_size if log.exists() else 0
    with open(log, "ab", buffering=0) as handle:
        launch = [sys.executable, "-c", LAUNCHER, str(os.getpid()), *command]
        child = subprocess.Popen(
            launch, cwd=cwd, stdin=subprocess.DEVNULL, stdout=handle, stderr=subprocess.STDOUT
        )
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        header = (
            f"--- attempt on {socket.gethostname()} at {stamp}: ray worker pid {os.getpid()}, "
            f"training pid {child.pid}\n"
        )
        handle.write(header.encode())
        code = child.wait()
    return code, last_line(log, offset + len(header)), child.pid


def train_program(command: list[str], cwd: str, log: str, label: str) -> str:
    """The Ray task: train one program by running the child sweep ``command`` (its options)
    until it exits 0; returns its last line. A child killed by a signal (the kernel's OOM
    killer, ``kill -9``) is started again, up to ``TASK_RETRIES`` times, as Ray restarts a dead
    worker's task; a run locked by another process (a task of a killed driver) is waited for up
    to ``LOCK_WAIT_S``; any other failure raises ``ProgramFailed``."""
    waited, killed = 0.0, 0
    while True:
        code, last, _ = run_child(command, cwd, Path(log))
        if code == 0:
            return last
        if code < 0 and killed < TASK_RETRIES:
            killed += 1  # the new child resumes from the run's last checkpoint
            time.sleep(RESTART_PAUSE_S)
            continue
        if LOCKED_MARK not in last or waited >= LOCK_WAIT_S:
            host = socket.gethostname()
            raise ProgramFailed(
                f"{label} exited with code {code} on {host}: {last or '(no output)'} (log: {log})"
            )
        time.sleep(LOCK_POLL_S)
        waited += LOCK_POLL_S


def connect(address: str, cpus: float) -> object:
    """``ray``, connected to the cluster at ``address`` (``local-ray``: a Ray instance started
    in this process with this machine's CPUs); one-line errors without Ray or a cluster."""
    try:
        import ray
    except ImportError:
        raise SystemExit(f"error: --cluster needs Ray: {CLUSTER_EXTRA}") from None
    if address != "local-ray":
        check_reachable(address)
    try:
        with warnings.catch_warnings():
            # Ray starts its processes with fork + exec, which JAX's fork warning does not
            # tell from a bare fork: harmless here.
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            if address == "local-ray":
                ray.init(num_cpus=max(os.cpu_count() or 1, cpus), include_dashboard=False)
            else:
                ray.init(address=address)
    except (ConnectionError, ValueError, RuntimeError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise SystemExit(
            f"error: cannot connect to the Ray cluster --cluster {address}: {first}"
        ) from None
    return ray


def check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """A one-line error when nothing answers at ``address`` (``host:port``; other forms, such
    as ``auto``, are left to Ray), instead of Ray's minutes of retries."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "/" in host:
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as error:
        raise SystemExit(
            f"error: nothing answers at --cluster {address} ({error.strerror or error}); "
            "expected the head node's host:port (ray start --head prints it)"
        ) from None


def resource_warning(nodes: list[dict], cpus: float, gpus: float) -> str | None:
    """A warning when no live node offers a task's ``cpus`` and ``gpus`` (the tasks would wait
    for such a node to join), else None. ``nodes``: ``ray.nodes()``."""
    alive = [n.get("Resources", {}) for n in nodes if n.get("Alive")]
    if any(r.get("CPU", 0) >= cpus and r.get("GPU", 0) >= gpus for r in alive):
        return None
    largest = ", ".join(f"{r.get('CPU', 0):g} CPUs/{r.get('GPU', 0):g} GPUs" for r in alive)
    return (
        f"warning: no node of the cluster has {cpus:g} CPUs and {gpus:g} GPUs for a task "
        f"(--cluster-cpus/--cluster-gpus; nodes: {largest or 'none'}); the tasks wait for one"
    )


def failure_reason(error: BaseException) -> str:
    """One line for a task that failed for good: the child's own failure when it exited
    non-zero, else the first line of Ray's error (a worker that kept dying, a lost node)."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, ProgramFailed):
        return str(cause)
    text = str(error).strip()
    return f"{type(error).__name__}: {text.splitlines()[0] if text else '(no message)'}"


def format_eta(seconds: float) -> str:
    """``1h02m`` or ``3m07s``."""
    seconds = max(0, int(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


@dataclass
class RunWatch:
    """What the driver knows of one run: its size, its last step and when steps changed."""

    label: str
    seeds: int
    total_steps: int
    run_dir: Path
    step: int = 0
    done: bool = False
    changes: list[tuple[float, int]] = field(default_factory=list)

    def observe(self, now: float) -> None:
        """Read the run's last recorded step (``metrics.jsonl``) and ``done.json`` at ``now``
        (a file being replaced or damaged keeps the step read before)."""
        from autosafe_jax.runner import read_metrics

        self.done = (self.run_dir / "done.json").exists()
        try:
            rows = read_metrics(self.run_dir)
        except (OSError, ValueError):
            return
        step = int(rows[-1]["step"]) if rows else 0
        if step != self.step or not self.changes:
            self.changes.append((now, step))
        self.step = step

    def rate(self) -> float | None:
        """Seed-steps per second between the first and the latest step change this driver saw
        (None until it has seen two chunks end): chunks trained, not compiling or queueing."""
        if self.done or len(self.changes) < 3:
            return None
        (t0, s0), (t1, s1) = self.changes[1], self.changes[-1]
        return self.seeds * (s1 - s0) / (t1 - t0) if t1 > t0 else None


def run_line(watch: RunWatch) -> str:
    """One run's progress line: steps, seed-steps/s and ETA (or ``finished``)."""
    if watch.done:
        return f"{watch.label} finished ({watch.total_steps} steps x {watch.seeds} seeds)"
    percent = 100 * watch.step / watch.total_steps
    head = f"{watch.label} step {watch.step}/{watch.total_steps} ({percent:.0f}%)"
    rate = watch.rate()
    if rate is None:
        return f"{head} | queued, compiling or in its first chunks"
    left = watch.seeds * (watch.total_steps - watch.step)
    return f"{head} | {rate:.0f} seed-steps/s | ETA {format_eta(left / max(rate, 1e-9))}"


def overall_line(watches: list[RunWatch], elapsed: float) -> str:
    """The sweep's line: runs finished, seed-steps done, their rate now (the running runs'
    sum) and the ETA at that rate."""
    total = sum(w.seeds * w.total_steps for w in watches)
    done = sum(w.seeds * (w.total_steps if w.done else w.step) for w in watches)
    finished = sum(w.done for w in watches)
    rates = [r for w in watches if (r := w.rate()) is not None]
    text = (
        f"sweep ({format_eta(elapsed)} in): {finished}/{len(watches)} runs finished | "
        f"{done}/{total} seed-steps ({100 * done / max(total, 1):.0f}%)"
    )
    if rates:
        rate = sum(rates)
        text += f" | {rate:.0f} seed-steps/s | ETA {format_eta((total - done) / rate)}"
    return text


def submit(
    ray: object,
    args: argparse.Namespace,
    parser: argparse.ArgumentParser,
    programs: list[list[int]],
    configs: list[TrainConfig],
    run_dirs: list[Path],
) -> dict:
    """One Ray task per program (``args.cluster_cpus`` CPUs, ``args.cluster_gpus`` GPUs,
    ``TASK_RETRIES`` retries on a worker's death); returns {task ref: program label}."""
    remote = ray.remote(train_program).options(
        num_cpus=args.cluster_cpus, num_gpus=args.cluster_gpus, max_retries=TASK_RETRIES
    )
    out, cwd = Path(args.out), str(Path(__file__).resolve().parent.parent)
    refs = {}
    for members in programs:
        dirs = [run_dirs[i] for i in members]
        label = program_label(args.task, dirs)
        command = child_argv(parser, args, [configs[i].method for i in members], out)
        refs[remote.remote(command, cwd, str(log_path(out, args.task, dirs)), label)] = label
    return refs


@contextlib.contextmanager
def stop_requests() -> Iterator[list[int]]:
    """Within the block SIGINT and SIGTERM are only recorded, in the yielded list: an
    exception raised by a signal handler inside ``ray.wait`` (Cython) surfaces as a
    ``SystemError`` there, so the driver polls the list between waits instead. A signal held
    since the process began (``autosafe_jax.stop.hold_stop_signals``) is in it at once."""
    from autosafe_jax.stop import take_held_signal

    held = take_held_signal()
    caught: list[int] = [] if held is None else [held]
    stops = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda signum, _frame: caught.append(signum)) for s in stops}
    try:
        yield caught
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def follow(
    ray: object,
    refs: dict,
    watches: list[RunWatch],
    log: Callable[[str], None],
    stopped: list[int],
    every_s: float = PROGRESS_EVERY_S,
) -> list[str]:
    """Wait for every task (or a signal in ``stopped``), printing the progress view every
    ``every_s`` seconds and at the end; returns one line per program that failed for good."""
    started = shown = time.monotonic()
    pending, failures = dict(refs), []
    while pending and not stopped:
        ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=WAIT_SLICE_S)
        for ref in ready:
            pending.pop(ref)
            try:
                ray.get(ref)
            except Exception as error:  # a task's failure, whatever Ray wraps it in
                failures.append(failure_reason(error))
                log(f"error: {failures[-1]}")
        now = time.monotonic()
        if now - shown >= every_s or not pending:
            shown = now
            for watch in watches:
                watch.observe(now)
            lines = [*(run_line(w) for w in watches), overall_line(watches, now - started)]
            log("\n".join(lines))
    return failures


def run_on_cluster(
    parser: argparse.ArgumentParser,
    args: argparse.Namespace,
    programs: list[list[int]],
    configs: list[TrainConfig],
    run_dirs: list[Path],
    argv: list[str],
) -> int:
    """Train ``programs`` as Ray tasks on the cluster ``args.cluster`` and follow them; 0 when
    all finished, 128 + the signal when the driver is stopped by SIGINT or SIGTERM (after
    saying how to resume: the sweep's ``argv`` again), else ``SystemExit`` with one line
    naming each failed run."""
    if not programs:
        return 0
    ray = connect(args.cluster, args.cluster_cpus)
    try:
        with stop_requests() as stopped:
            failures = submit_and_follow(ray, parser, args, programs, configs, run_dirs, stopped)
    finally:
        ray.shutdown()
    if stopped:
        command = shlex.join([sys.executable, "-m", "experiments.sweep", *argv])
        print(
            f"stopped by {signal.Signals(stopped[0]).name}: Ray ends this driver's tasks with it "
            f"(each run keeps its last checkpoint); resume with the same command: {command}",
            file=sys.stderr,
        )
        return 128 + stopped[0]
    if failures:
        raise SystemExit(f"error: {len(failures)} program(s) failed: " + "; ".join(failures))
    return 0


def submit_and_follow(
    ray: object,
    parser: argparse.ArgumentParser,
    args: argparse.Namespace,
    programs: list[list[int]],
    configs: list[TrainConfig],
    run_dirs: list[Path],
    stopped: list[int],
) -> list[str]:
    """Submit the programs' tasks and follow them (``follow``, until done or ``stopped``);
    the failed programs' lines."""
    if stopped:  # held since the process began: nothing is submitted
        return []
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    warning = resource_warning(ray.nodes(), args.cluster_cpus, args.cluster_gpus)
    if warning:
        log(warning)
    refs = submit(ray, args, parser, programs, configs, run_dirs)
    logs = log_path(Path(args.out), args.task, [Path("<runs>")])
    log(
        f"cluster {args.cluster}: {len(refs)} program(s) as Ray tasks of {args.cluster_cpus:g} "
        f"CPU(s) and {args.cluster_gpus:g} GPU(s) each; their output: {logs}"
    )
    watches = [
        RunWatch(
            f"[{args.task}/{run_dirs[i].name}]",
            configs[i].seeds,
            configs[i].total_steps,
            run_dirs[i],
        )
        for program in programs
        for i in program
    ]
    return follow(ray, refs, watches, log, stopped)


# --- A Ray cluster of several nodes on this machine (tests, the scaling note) ------------------

# Each node's own ports (two raylets on one host must not share them; 0 lets Ray pick).
NODE_PORT_OPTIONS = ("--dashboard-agent-listen-port", "--metrics-export-port")
STARTED_MARK = "Ray runtime started"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def node_command(head_port: int, cpus: int, temp_dir: Path, head: bool) -> list[str]:
    """``ray start --block`` for one node of a cluster on 127.0.0.1: the head (GCS on
    ``head_port``, no dashboard, its session files under ``temp_dir``) or a worker node joining
    it; each with ``cpus`` CPUs, no GPU and ports of its own."""
    command = [str(Path(sys.executable).with_name("ray")), "start", "--block"]
    if head:
        command += ["--head", "--port", str(head_port), "--include-dashboard=false"]
        command += ["--temp-dir", str(temp_dir)]
    else:
        command += ["--address", f"127.0.0.1:{head_port}"]
    command += ["--node-ip-address", "127.0.0.1", "--num-cpus", str(cpus), "--num-gpus", "0"]
    for option in NODE_PORT_OPTIONS:
        command += [option, str(free_port())]
    return [*command, "--disable-usage-stats"]


def start_node(
    command: list[str], log: Path, env: dict[str, str], timeout_s: float
) -> subprocess.Popen:
    """Start one node (its own process group, environment ``env``, output in ``log``) and wait
    until Ray says it started; a ``RuntimeError`` with the log's last line if it exits or
    times out first."""
    with open(log, "ab") as handle:
        proc = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
    deadline = time.monotonic() + timeout_s
    while STARTED_MARK not in log.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_node(proc)
            what = f"exited with {proc.returncode}" if proc.returncode else "timed out"
            raise RuntimeError(f"ray start {what}: {last_line(log, 0)} (log: {log})")
        time.sleep(0.2)
    return proc


def stop_node(proc: subprocess.Popen, grace_s: float = 20.0) -> None:
    """Stop a node started by ``start_node``: SIGTERM to its ``ray start --block`` (which ends
    the node's processes), then SIGKILL to what is left of its process group."""
    with contextlib.suppress(ProcessLookupError):
        proc.terminate()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=grace_s)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=grace_s)


def pids_mentioning(text: str) -> list[int]:
    """Processes whose command line contains ``text`` (this cluster's temp dir: its own)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            with contextlib.suppress(OSError):
                if text.encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
    return found


@dataclass(frozen=True)
class LocalCluster:
    """A running local cluster: its address and the environment a driver needs to join it
    (``RAY_AUTH_TOKEN``: Ray 2.61 enables token authentication by default)."""

    address: str
    env: dict[str, str]


@contextlib.contextmanager
def local_cluster(
    nodes: int = 2, cpus_per_node: int = 1, timeout_s: float = 90.0
) -> Iterator[LocalCluster]:
    """A Ray cluster of ``nodes`` nodes (one head and workers: separate raylets) on
    127.0.0.1, ``cpus_per_node`` CPUs each, with a fresh auth token. Always stopped at the end,
    node by node (their process groups), then any process left that names its temp dir, by
    pid: never ``ray stop``, which would end every Ray process of the machine."""
    temp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # short: socket paths <108 chars
    port, procs = free_port(), []
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    try:
        for index in range(nodes):
            command = node_command(port, cpus_per_node, temp, head=index == 0)
            procs.append(start_node(command, temp / f"node{index}.log", env, timeout_s))
        yield LocalCluster(f"127.0.0.1:{port}", env)
    finally:
        for proc in reversed(procs):
            stop_node(proc)
        for pid in pids_mentioning(str(temp)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)


# --- The scaling note: one tiny sweep locally and on a 2-node local cluster --------------------

# Smoke sizes (autosafe_jax.config.SMOKE_SIZES), two methods in two programs, one device each.
MEASURE_SWEEP = (
    "--task", "cartpole", "--methods", "sac,autosafe", "--seeds", "1", "--steps", "2000",
    "--chunk-steps", "500", "--warmup-steps", "100", "--devices", "1",
    "--one-method-at-a-time", "--no-plot", "--compile-cache", "none",
    "--set", "hidden=16,16", "--set", "batch_size=16", "--set", "buffer_size=1000",
    "--set", "eval_episodes=2", "--set", "episode_length=100", "--set", "insert_block=50",
)  # fmt: skip


def timed_sweep(
    argv: list[str], out: Path, env: dict[str, str] | None = None, timeout_s: float = 600.0
) -> float:
    """Seconds that ``python -m experiments.sweep ARGV --out OUT`` takes (in ``env``); a
    one-line ``RuntimeError`` with its last line if it fails."""
    command = [sys.executable, "-m", "experiments.sweep", *argv, "--out", str(out)]
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=timeout_s)
    seconds = time.perf_counter() - started
    if done.returncode:
        last = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "(no output)"
        raise RuntimeError(f"sweep exited with {done.returncode}: {last}")
    return seconds


def same_metrics(task: str, methods: list[str], first: Path, second: Path) -> bool:
    """Whether every method's ``metrics.jsonl`` rows are equal under the two results roots."""
    from autosafe_jax.runner import read_metrics

    return all(read_metrics(first / task / m) == read_metrics(second / task / m) for m in methods)


def measure_once(argv: list[str], tmp: Path, nodes: int) -> dict:
    """One local and one cluster run of the sweep ``argv`` (the cluster started after the
    local run, so that the local run has the machine to itself): their wall times, the load
    average before each, the cluster's start time and whether the metrics were equal."""
    options = dict(zip(argv[::2], argv[1::2], strict=False))
    task, methods = options["--task"], options["--methods"].split(",")
    load_local = os.getloadavg()[0]
    local_s = timed_sweep(argv, tmp / "local")
    started = time.perf_counter()
    with local_cluster(nodes=nodes, cpus_per_node=1) as running:
        start_s = time.perf_counter() - started
        load_cluster = os.getloadavg()[0]
        extra = ["--cluster", running.address, "--cluster-cpus", "1"]
        cluster_s = timed_sweep([*argv, *extra], tmp / "cluster", env=running.env)
    return {
        "local_s": round(local_s, 1),
        "cluster_s": round(cluster_s, 1),
        "cluster_start_s": round(start_s, 1),
        "load_before": [round(load_local, 2), round(load_cluster, 2)],
        "metrics_equal": same_metrics(task, methods, tmp / "local", tmp / "cluster"),
    }


def measure(argv: list[str], nodes: int = 2, repeats: int = 2) -> dict:
    """``repeats`` rounds of ``measure_once`` and their medians: the wall time of the sweep
    ``argv`` locally and on a local cluster of ``nodes`` one-CPU nodes (``--cluster-cpus 1``:
    one program per node), the cluster's start apart."""
    rounds = []
    for index in range(repeats):
        with tempfile.TemporaryDirectory(prefix=f"cluster-measure-{index}-") as tmp:
            rounds.append(measure_once(argv, Path(tmp), nodes))
    local_s = statistics.median(r["local_s"] for r in rounds)
    cluster_s = statistics.median(r["cluster_s"] for r in rounds)
    return {
        "local_s": round(local_s, 1),
        "cluster_s": round(cluster_s, 1),
        "cluster_over_local": round(cluster_s / local_s, 2),
        "cluster_start_s": round(statistics.median(r["cluster_start_s"] for r in rounds), 1),
        "nodes": nodes,
        "metrics_equal": all(r["metrics_equal"] for r in rounds),
        "rounds": rounds,
    }


def machine_facts() -> dict:
    """The host the figures come from: CPU model, cores, Python and Ray versions."""
    import ray

    from autosafe_jax.host import cpu_model

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "ray": ray.__version__}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments.cluster --measure [--to FILE]``: the scaling note's figures."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.cluster",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--measure", action="store_true", help="time the tiny sweep both ways")
    parser.add_argument("--to", default="docs/bench/cluster.json", help="where the JSON goes")
    parser.add_argument("--repeats", type=int, default=2, help="rounds of both runs (medians)")
    args = parser.parse_args(argv)
    if not args.measure:
        parser.error("nothing to do: pass --measure")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    record = {
        "command": shlex.join(["python", "-m", "experiments.cluster", *(argv or sys.argv[1:])]),
        "measured": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "sweep": shlex.join(MEASURE_SWEEP),
        "machine": machine_facts(),
        **measure(list(MEASURE_SWEEP), repeats=args.repeats),
        "note": "local: one process trains the two programs one after the other; cluster: "
        "two one-CPU Ray nodes on the same 2 cores train one program each in parallel, each "
        "in its own child process; the ratio is Ray's overhead here, not a speedup",
    }
    Path(args.to).parent.mkdir(parents=True, exist_ok=True)
    Path(args.to).write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
