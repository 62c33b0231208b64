"""The host loop: chunks of jitted training over seeds, progress, results, checkpoints, resume.

Run directory layout (``run_dir``)::

    config.json          the TrainConfig that produced the run
    metrics.jsonl        one JSON row per (chunk, seed), rewritten atomically after every chunk
    checkpoints/<chunk>/ orbax: the complete TrainState of every seed + the policy (+ the
                         method's state when it has one) + metadata, and digest.json (the
                         SHA-256 of its files: ``ckpt_digest``)
    damaged_checkpoints/ checkpoints that failed their digest, moved aside (never trained from)
    done.json            written when the run finished (a sweep skips such runs)
    .writer.lock         the training process's lock (``runlock``: one writer per run)

A killed run resumes from its last checkpoint and ends with results identical to an
uninterrupted one (the whole state, keys included, is checkpointed; metrics history too). It
may resume on another number of devices: ``restore_checkpoint`` re-lays out the padded seeds.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from autosafe_jax.ckpt_digest import usable_steps, write_digest
from autosafe_jax.config import TrainConfig
from autosafe_jax.host import cpu_model, host_fingerprint
from autosafe_jax.native_noise import drop_native_noise
from autosafe_jax.runlock import writer_lock
from autosafe_jax.sittings import begin_sitting, done_summary, note_chunk, read_sittings
from autosafe_jax.stop import RunInterrupted, raise_if_stopped, stopped_text, uninterrupted
from autosafe_jax.storage import (
    DiskFullError,
    directory_bytes,
    full_disk_cause,
    held_stderr,
    require_space,
    write_atomic,
)
from autosafe_jax.train import NAN_QUANTITIES, Trainer, TrainState, make_train


class ConfigMismatchError(ValueError):
    """Resuming a run directory with a different configuration."""


class DamagedFileError(ValueError):
    """A run file that cannot be parsed; the message names the file and what to do."""


class TrainingDivergedError(RuntimeError):
    """A non-finite loss or parameter appeared; names the seed, the step and the quantity."""


def enable_compile_cache(path: str | Path) -> Path:
    """Keep compiled XLA executables under ``path/<host_fingerprint()>`` across processes (jax's
    persistent cache), so a resumed or repeated run of the same program loads its chunk instead
    of compiling it; a results directory copied to another kind of CPU never loads executables
    built for this one. Loading from it makes XLA log harmless feature notes, which are dropped
    from stderr (``native_noise``; ``AUTOSAFE_VERBOSE=1`` keeps them). Returns the absolute
    cache directory."""
    drop_native_noise()
    path = Path(path).absolute() / host_fingerprint()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


# A run's fresh state is computed once, so on the CPU its program is compiled with LLVM's
# lighter optimisation: about half the compile time (a quarter less on the quadruped), the
# same bits (the initialisers' random draws are integer work; tests/test_train.py compares both).
ONCE_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


def jit_once(fn: Callable, devices: list[Any]) -> Callable:
    """``jax.jit(fn)`` for a program that runs once per run (its initial state): on CPU
    devices compiled with ``ONCE_COMPILER_OPTIONS``, elsewhere as any other program."""
    if all(d.platform == "cpu" for d in devices):
        return jax.jit(fn, compiler_options=ONCE_COMPILER_OPTIONS)
    return jax.jit(fn)


def seed_keys(config: TrainConfig, padded: int) -> jax.Array:
    """(padded, 2) PRNG keys: seed i uses PRNGKey(config.seed + i); padding repeats the last."""
    ids = [config.seed + min(i, config.seeds - 1) for i in range(padded)]
    return jnp.stack([jax.random.PRNGKey(i) for i in ids])


class SeedParallel:
    """``vmap`` over the seed axis, sharded over local devices with ``shard_map``.

    Seeds are padded up to a multiple of the device count (padding seeds repeat the last one
    and are dropped from every result), so any number of seeds works on any number of devices.
    """

    def __init__(
        self, trainer: Trainer, devices: list[Any] | None = None, runs: int | None = None
    ) -> None:
        """runs: the length of the vmapped axis before padding (default the config's seeds;
        a grid's is all its members' seeds)."""
        self.trainer = trainer
        self.devices = list(devices or jax.local_devices())
        runs = trainer.config.seeds if runs is None else runs
        self.num_devices = min(len(self.devices), runs)
        self.devices = self.devices[: self.num_devices]
        self.padded = math.ceil(runs / self.num_devices) * self.num_devices
        self.mesh = Mesh(np.array(self.devices), ("seed",))
        self.spec = PartitionSpec("seed")
        self.sharding = NamedSharding(self.mesh, self.spec)
        sharded = self.sharded
        self.init = jit_once(sharded(trainer.init), self.devices)
        # Every output under the run axis's spec, as the inputs are: XLA hands a zero-size leaf
        # (MJX's ``eq_active`` of a robot without equality constraints, shape (seeds, 0)) back
        # replicated, and the next call of a compiled program would refuse it.
        out = self.sharding
        self.chunk = jax.jit(sharded(trainer.train_chunk), donate_argnums=0, out_shardings=out)
        # The host loop's pieces of a chunk: running sums, a segment of steps, the chunk's end.
        self.zero_sums = jax.jit(sharded(lambda step: trainer.zero_sums()), out_shardings=out)
        self.segment = jax.jit(
            sharded(trainer.train_segment), donate_argnums=(0, 1), out_shardings=out
        )
        self.finish = jax.jit(
            sharded(trainer.finish_chunk), donate_argnums=(0, 1), out_shardings=out
        )

    def sharded(self, fn: Callable) -> Callable:
        """``fn`` (unbatched) vmapped over the run axis and sharded over the devices."""
        return jax.shard_map(
            jax.vmap(fn), mesh=self.mesh, in_specs=self.spec, out_specs=self.spec, check_vma=False
        )

    def initial_state(self) -> TrainState:
        """Fresh state for every (padded) seed, laid out across the devices. On one device
        jit hands the state back with an unsharded spec; it is put under the run axis's spec,
        which a restored checkpoint has, so a fresh and a resumed run lower to one program and
        the persistent cache serves both."""
        keys = jax.device_put(seed_keys(self.trainer.config, self.padded), self.sharding)
        return jax.device_put(self.init(keys), self.sharding)

    def abstract_state(self) -> Any:
        """Shapes, dtypes and shardings of the state (for restoring a checkpoint)."""
        keys = jax.ShapeDtypeStruct((self.padded, 2), jnp.uint32, sharding=self.sharding)
        shapes = jax.eval_shape(self.init, keys)
        return jax.tree.map(
            lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=self.sharding), shapes
        )

    def relayout(self, state: Any) -> Any:
        """Re-pad a state whose leaves have any leading seed count >= ``seeds`` (e.g. one
        checkpointed on another number of devices) to this layout: keep the real seeds, repeat
        the last one as padding (as ``seed_keys`` does) and shard it over the devices."""
        seeds = self.trainer.config.seeds

        def fit(leaf: jax.Array) -> jax.Array:
            real = jnp.asarray(leaf)[:seeds]
            extra = jnp.repeat(real[-1:], self.padded - seeds, axis=0)
            return jax.device_put(jnp.concatenate([real, extra]), self.sharding)

        return jax.tree.map(fit, state)

    def compile(self, state: TrainState) -> tuple[Callable, float]:
        """Ahead-of-time compile of one chunk; returns (executable, seconds)."""
        start = time.perf_counter()
        compiled = self.chunk.lower(state).compile()
        return compiled, time.perf_counter() - start

    def compile_segmented(self, state: TrainState) -> tuple[SegmentedChunk, float]:
        """Ahead-of-time compile of a chunk's pieces (``SegmentedChunk``); returns it and the
        seconds it took."""
        start = time.perf_counter()
        sums = jax.eval_shape(self.zero_sums, state.step)
        sums = jax.tree.map(
            lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=self.sharding), sums
        )
        # XLA releases the GIL while it compiles, so each piece compiles in a thread as soon as
        # it is lowered: the next piece's tracing and the pieces' compiles overlap.
        with ThreadPoolExecutor(3) as pool:
            segment = pool.submit(self.segment.lower(state, sums).compile)
            finish = pool.submit(self.finish.lower(state, sums).compile)
            zero_sums = pool.submit(self.zero_sums.lower(state.step).compile)
        program = SegmentedChunk(
            zero_sums=zero_sums.result(),
            segment=segment.result(),
            finish=finish.result(),
            segments=self.trainer.config.chunk_steps // self.trainer.config.segment_steps,
        )
        return program, time.perf_counter() - start


class SegmentedChunk(NamedTuple):
    """A chunk as the host loop runs it: ``segments`` calls of ``segment`` (each
    ``config.segment_steps`` steps), then ``finish`` (evaluation and metrics). Same training
    state as the one-program chunk; the metrics' sums are added segment by segment."""

    zero_sums: Callable
    segment: Callable
    finish: Callable
    segments: int

    def __call__(
        self, state: TrainState, on_segment: Callable[[TrainState], None] | None = None
    ) -> tuple[TrainState, dict]:
        """Run one chunk from ``state``; ``on_segment(state)`` after every segment but the
        last (for progress reports; the state is donated to the next call, read it there).
        A stop signal whose exception Python dropped is raised after the segment."""
        sums = self.zero_sums(state.step)
        for index in range(self.segments):
            state, sums = self.segment(state, sums)
            raise_if_stopped()
            if on_segment is not None and index + 1 < self.segments:
                on_segment(state)
        return self.finish(state, sums)


def metrics_rows(config: TrainConfig, chunk: int, metrics: dict[str, np.ndarray]) -> list[dict]:
    """One JSON-able row per real seed for the chunk's host metrics (arrays of shape (seeds,))."""
    rows = []
    for s in range(config.seeds):
        row: dict[str, Any] = {"chunk": chunk, "seed": config.seed + s, "seed_index": s}
        for name, values in metrics.items():
            value = np.asarray(values)[s]
            row[name] = value.item() if np.issubdtype(value.dtype, np.integer) else float(value)
        rows.append(row)
    return rows


def check_finite(config: TrainConfig, metrics: dict[str, np.ndarray], run_dir: Path) -> None:
    """Raise ``TrainingDivergedError`` naming the seed, step and quantity of the first NaN/Inf."""
    nan_step = np.asarray(metrics["nan_step"])[: config.seeds]
    for s in np.flatnonzero(nan_step >= 0):
        what = NAN_QUANTITIES[int(np.asarray(metrics["nan_what"])[s])]
        raise TrainingDivergedError(
            f"{config.task}/{config.method}: seed index {s} (seed {config.seed + s}) produced a "
            f"non-finite {what} at env step {int(nan_step[s])}; the last good checkpoint in "
            f"{run_dir / 'checkpoints'} is kept"
        )


def _format_eta(seconds: float) -> str:
    seconds = max(0, int(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def eta_text(config: TrainConfig, step: int, rate: float, later_seed_steps: int = 0) -> str:
    """``ETA <run>`` (and ``, sweep <all>`` when later runs of a sweep wait), at ``rate``
    seed-steps/s from env step ``step`` of this run."""
    left = config.seeds * (config.total_steps - step)
    text = f"ETA {_format_eta(left / max(rate, 1e-9))}"
    if later_seed_steps:
        text += f", sweep {_format_eta((left + later_seed_steps) / max(rate, 1e-9))}"
    return text


def progress_line(
    config: TrainConfig,
    rows: list[dict],
    rate: float,
    later_seed_steps: int = 0,
    program: TrainConfig | None = None,
) -> str:
    """The line after a chunk: steps, seed-steps/s, ETA (run and sweep), eval return
    (mean ± s.e. over seeds), training violations and the mean blend weight. ``program``: the
    grid's configuration (``seeds`` = all its runs) when the run shares one; ``rate`` and the
    ETA are then the program's."""
    returns = np.array([r["eval_return"] for r in rows])
    se = returns.std(ddof=1) / np.sqrt(len(returns)) if len(returns) > 1 else 0.0
    violations = sum(r["train_violations"] for r in rows)
    step = rows[0]["step"]
    shared = program or config
    who = f"{shared.seeds} runs of {shared.method}" if program else f"{config.seeds} seeds"
    return (
        f"[{config.task}/{config.method}] step {step}/{config.total_steps} "
        f"({100 * step / config.total_steps:.0f}%) | {rate:.0f} seed-steps/s "
        f"({who}) | {eta_text(shared, step, rate, later_seed_steps)} | eval "
        f"return {returns.mean():.2f} ± {se:.2f} | train violations {violations} | "
        f"lam {np.mean([r['lam_mean'] for r in rows]):.3f}"
    )


# The in-chunk rate (and its ETA) is taken over this many recent seconds, not since the
# process started: a pause (SIGSTOP, a test suite beside the run) or a slow stretch then leaves
# the figure once it is this old, instead of lowering it for the rest of the sitting.
RATE_WINDOW_S = 300.0


class InChunkProgress:
    """Progress lines between evaluations: after the first segment a process runs, then at
    most every ``every_s`` seconds: steps, seed-steps/s over the last ``window_s`` seconds
    (since training started, if that is sooner), ETA (run and sweep) at that rate and the
    training violations so far."""

    def __init__(
        self,
        config: TrainConfig,
        log: Callable[[str], None],
        later_seed_steps: int = 0,
        every_s: float = 30.0,
        window_s: float = RATE_WINDOW_S,
    ) -> None:
        self.config, self.log, self.later, self.every_s = config, log, later_seed_steps, every_s
        self.window_s = window_s
        self.samples: deque[tuple[float, int]] = deque()
        self.last_report: float | None = None

    def start(self, step: int, now: float | None = None) -> None:
        """Training (not compiling) starts at time ``now`` (default: now), at env step ``step``."""
        self.samples = deque([(time.perf_counter() if now is None else now, step)])

    def observe(self, now: float, step: int) -> None:
        """Env step ``step`` was reached at time ``now``; forget what the window no longer needs
        (the oldest sample kept is the last one at least ``window_s`` before ``now``)."""
        self.samples.append((now, step))
        while len(self.samples) > 2 and self.samples[1][0] <= now - self.window_s:
            self.samples.popleft()

    def rate(self, step: int, now: float | None = None) -> float:
        """Seed-steps per second from the window's oldest sample to ``step`` at ``now``."""
        now = time.perf_counter() if now is None else now
        then, first = self.samples[0] if self.samples else (now, step)
        return self.config.seeds * (step - first) / max(now - then, 1e-9)

    def __call__(self, state: TrainState) -> None:
        # Read the step first: that waits for the segment to finish. Without the wait, the
        # host would queue every segment of a chunk at once (dispatch is asynchronous) and
        # report only at its start.
        step = int(np.asarray(jax.device_get(state.step))[0])
        now = time.perf_counter()
        self.observe(now, step)
        if self.last_report is not None and now - self.last_report < self.every_s:
            return
        self.last_report = now
        c = self.config
        violations = int(np.asarray(jax.device_get(state.violations))[: c.seeds].sum())
        rate = self.rate(step, now)
        self.log(
            f"[{c.task}/{c.method}] step {step}/{c.total_steps} "
            f"({100 * step / c.total_steps:.0f}%) | {rate:.0f} seed-steps/s | "
            f"{eta_text(c, step, rate, self.later)} | train violations so far {violations}"
        )


def _manager(run_dir: Path) -> ocp.CheckpointManager:
    # Synchronous: every save is waited for at once anyway, and a failed write then surfaces
    # in the caller's thread; temporary directories left by a killed writer are removed.
    options = ocp.CheckpointManagerOptions(
        max_to_keep=2, create=True, enable_async_checkpointing=False, cleanup_tmp_directories=True
    )
    return ocp.CheckpointManager((run_dir / "checkpoints").absolute(), options=options)


def without_empty(tree: Any) -> Any:
    """``tree`` with its zero-size leaves (e.g. MJX's ``act`` of a robot without activation
    states, shape (seeds, 0)) replaced by None: orbax refuses to save zero-size arrays."""
    return jax.tree.map(lambda x: None if math.prod(x.shape) == 0 else x, tree)


def with_empty(abstract: Any, restored: Any) -> Any:
    """Undo ``without_empty``: zeros of ``abstract``'s shape, dtype and sharding where
    ``restored`` holds None."""

    def fill(spec: Any, value: Any) -> Any:
        if value is not None:
            return value
        return jax.device_put(jnp.zeros(spec.shape, spec.dtype), spec.sharding)

    return jax.tree.map(fill, abstract, restored)


def restore_checkpoint(
    manager: ocp.CheckpointManager, step: int, parallel: SeedParallel
) -> tuple[TrainState, dict]:
    """The TrainState and metadata of checkpoint ``step``, laid out for ``parallel``.

    A checkpoint written with another device count holds another number of padded seeds
    (5 seeds are 6 on 2 devices, 5 on 1); it is read at its stored size and re-laid out, so a
    run can resume on a machine with more or fewer devices from every seed's exact state (later
    chunks then follow the new layout's kernels, which are not bit-identical to the old ones).
    """
    meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    stored = int(meta.get("padded_seeds", parallel.padded))
    abstract = parallel.abstract_state()
    if stored != parallel.padded:
        host = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        abstract = jax.tree.map(
            lambda s: jax.ShapeDtypeStruct((stored, *s.shape[1:]), s.dtype, sharding=host),
            abstract,
        )
    try:
        state = manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(without_empty(abstract)))
        )["state"]
        state = with_empty(abstract, state)
    except (ValueError, KeyError) as err:
        raise ValueError(
            f"checkpoint {step} in {manager.directory} does not match the run's config "
            f"({parallel.trainer.config.task}/{parallel.trainer.config.method}): {err}"
        ) from err
    if stored != parallel.padded:
        state = parallel.relayout(state)
    return state, meta


def check_config(config: TrainConfig, run_dir: Path) -> None:
    """Write ``config.json`` for a new run; for an existing one, refuse a different config."""
    path = run_dir / "config.json"
    if path.exists():
        try:
            stored = TrainConfig.from_dict(json.loads(path.read_text()))
        except (ValueError, TypeError, KeyError) as error:  # JSONDecodeError is a ValueError
            raise DamagedFileError(
                f"{path} is damaged ({error}); it records the configuration this run was "
                "started with: delete it to continue the run under the requested configuration, "
                "or delete the run directory to start over"
            ) from None
        diff = stored.differences(config)
        if diff:
            details = ", ".join(
                f"{k}: stored {stored.to_dict()[k]!r} vs requested {config.to_dict()[k]!r}"
                for k in diff
            )
            raise ConfigMismatchError(
                f"{run_dir} holds a run with a different config ({details}); use another "
                "output directory or delete it"
            )
    else:
        write_atomic(path, json.dumps(config.to_dict(), indent=2) + "\n")


def run(
    config: TrainConfig,
    run_dir: str | Path,
    *,
    log: Callable[[str], None] | None = None,
    max_chunks: int | None = None,
    later_seed_steps: int = 0,
) -> list[dict]:
    """Train ``config`` in ``run_dir`` (resuming if a checkpoint is there); return metric rows.

    ``max_chunks`` stops after that many chunks in this call (to simulate an interruption).
    ``later_seed_steps``: seed-steps of a sweep's runs after this one, for the sweep's ETA.
    """
    run_dir = Path(run_dir)
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    run_dir.mkdir(parents=True, exist_ok=True)
    with writer_lock(run_dir):
        return train_run(config, run_dir, log, max_chunks, later_seed_steps)


def train_run(
    config: TrainConfig,
    run_dir: Path,
    log: Callable[[str], None],
    max_chunks: int | None,
    later_seed_steps: int,
) -> list[dict]:
    """``run``'s work, under the run directory's writer lock: check or write the config, skip a
    finished run, else train chunk by chunk from the latest checkpoint."""
    check_config(config, run_dir)
    done_path = run_dir / "done.json"
    if done_path.exists():
        log(f"[{config.task}/{config.method}] already finished in {run_dir}; skipping")
        return finished_metrics(run_dir, log)

    parallel = SeedParallel(make_train(config))
    manager = _manager(run_dir)
    state, history, first_chunk = start_state(config, run_dir, parallel, manager, log)
    compiled, compile_s = parallel.compile_segmented(state)
    log(
        f"[{config.task}/{config.method}] compiled one chunk of {config.chunk_steps} steps x "
        f"{config.seeds} seeds on {parallel.num_devices} device(s) in {compile_s:.1f} s"
    )
    progress = InChunkProgress(config, log, later_seed_steps)
    progress.start(first_chunk * config.chunk_steps)
    steps = config.seeds * config.chunk_steps
    sitting = begin_sitting(run_dir, compile_s, steps, parallel.num_devices, log)

    def keep(chunk: int, state: TrainState, metrics: dict, seconds: float) -> None:
        rows = record_chunk(
            config, run_dir, manager, chunk, state, metrics, history, parallel.padded
        )
        note_chunk(run_dir, sitting, chunk, seconds)
        log(progress_line(config, rows, steps / seconds, later_seed_steps))

    chunks = range(first_chunk, last_chunk(config, first_chunk, max_chunks))
    label = f"[{config.task}/{config.method}]"
    train_chunks(compiled, state, chunks, progress, keep, [manager], label, config.chunk_steps)
    if chunks.stop == config.num_chunks:
        write_done(run_dir)
    manager.close()
    return history


def train_chunks(
    program: SegmentedChunk,
    state: TrainState,
    chunks: range,
    progress: Callable[[TrainState], None],
    keep: Callable[[int, TrainState, dict, float], None],
    managers: list[ocp.CheckpointManager],
    label: str,
    chunk_steps: int,
) -> None:
    """Train ``chunks`` of ``program`` from ``state`` (``progress`` between segments), handing
    each to ``keep(chunk, state, host metrics, seconds)``. On a
    stop signal the ``managers`` are closed and ``RunInterrupted`` says where ``label`` stopped
    (the last manager's newest checkpoint: a grid's members save together)."""
    chunk = chunks.start
    try:
        for chunk in chunks:
            state, metrics, seconds = timed_chunk(program, state, progress)
            keep(chunk, state, metrics, seconds)
    except RunInterrupted as stop:
        saved = managers[-1].latest_step()
        for manager in managers:
            manager.close()
        where = stopped_text(label, stop.signum, chunk, chunk_steps, saved)
        raise RunInterrupted(stop.signum, where) from None


def timed_chunk(
    program: SegmentedChunk, state: TrainState, progress: Callable[[TrainState], None]
) -> tuple[TrainState, dict, float]:
    """One chunk of ``program`` from ``state`` (``progress`` between its segments): the new
    state, the chunk's metrics on the host, and the seconds it took."""
    start = time.perf_counter()
    state, metrics = program(state, progress)
    metrics = jax.device_get(metrics)
    return state, metrics, time.perf_counter() - start


def start_state(
    config: TrainConfig,
    run_dir: Path,
    parallel: SeedParallel,
    manager: ocp.CheckpointManager,
    log: Callable[[str], None],
) -> tuple[TrainState, list[dict], int]:
    """The state to train from: fresh, or the newest checkpoint in ``run_dir`` that verifies
    (``usable_checkpoint``; re-laid out on this process's devices); with the metric rows so far
    and the next chunk's index."""
    latest = usable_checkpoint(manager, f"[{config.task}/{config.method}]", log)
    if latest is None:
        return parallel.initial_state(), [], 0
    state, meta = restore_checkpoint(manager, latest, parallel)
    layout = ""
    if meta.get("padded_seeds", parallel.padded) != parallel.padded:
        layout = (
            f" (checkpoint held {meta['padded_seeds']} padded seeds; re-laid out as "
            f"{parallel.padded} on {parallel.num_devices} device(s))"
        )
    log(f"[{config.task}/{config.method}] resuming after chunk {latest} from {run_dir}{layout}")
    return state, meta["history"], latest + 1


def usable_checkpoint(
    manager: ocp.CheckpointManager, label: str, log: Callable[[str], None]
) -> int | None:
    """The newest checkpoint step whose files match their digest (``ckpt_digest``), or None if
    there is none at all. Newer damaged ones are reported by name and moved out of the way to
    ``<run>/damaged_checkpoints/`` (the chunks they held are trained again); a checkpoint from
    before digests is used with a note. If checkpoints exist but none verifies, raise
    ``DamagedFileError`` naming them."""
    directory = Path(str(manager.directory))
    verdicts = usable_steps(directory, list(manager.all_steps()))
    for step, usable, problem in verdicts:
        if usable:
            if problem is not None:
                log(f"{label} checkpoint {step} in {directory} is {problem}; using it")
            return step
        log(f"{label} checkpoint {step} in {directory} is damaged ({problem}); skipped")
        quarantine(manager, step)
    if verdicts:
        raise DamagedFileError(
            f"{label} no checkpoint in {directory} verifies (moved to "
            f"{directory.parent / 'damaged_checkpoints'}); delete the run directory to train it "
            "again from the start"
        )
    return None


def quarantine(manager: ocp.CheckpointManager, step: int) -> Path:
    """Move checkpoint ``step`` to ``<run>/damaged_checkpoints/<step>-<time>`` (kept for a
    look, never trained from) and make ``manager`` forget it; returns the new path."""
    directory = Path(str(manager.directory))
    target = directory.parent / "damaged_checkpoints" / f"{step}-{time.strftime('%Y%m%dT%H%M%S')}"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(directory / str(step)), str(target))
    manager.reload()
    return target


def last_chunk(config: TrainConfig, first_chunk: int, max_chunks: int | None) -> int:
    """One past the last chunk this call trains: the run's end, or ``max_chunks`` after
    ``first_chunk`` (to simulate an interruption)."""
    if max_chunks is None:
        return config.num_chunks
    return min(config.num_chunks, first_chunk + max_chunks)


def record_chunk(
    config: TrainConfig,
    run_dir: Path,
    manager: ocp.CheckpointManager,
    chunk: int,
    state: TrainState,
    metrics: dict,
    history: list[dict],
    padded: int,
) -> list[dict]:
    """Keep a finished chunk: stop on non-finite metrics, append its rows to ``history`` (in
    place), checkpoint ``state`` and rewrite ``metrics.jsonl``; returns the chunk's rows.

    ``metrics``: host arrays with a leading seed axis; ``padded``: the state's seed rows.
    """
    check_finite(config, metrics, run_dir)
    rows = metrics_rows(config, chunk, metrics)
    with uninterrupted():  # a stop signal waits until the chunk is kept
        history.extend(rows)
        save_chunk(manager, chunk, state, history, config, padded)
        write_atomic(run_dir / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in history))
    return rows


def save_chunk(
    manager: ocp.CheckpointManager,
    chunk: int,
    state: TrainState,
    history: list[dict],
    config: TrainConfig,
    padded: int,
) -> None:
    """Checkpoint ``chunk`` of one run: its whole state (leading axis ``padded`` >= seeds),
    the policy, the method's state when it has one (so load_policy can bind e.g. AdaLam's
    learned lam) and the metadata (metric history, config, padded seed count). Raises
    ``DiskFullError`` before writing when the disk lacks the room, or after a write that failed
    for lack of it (the partial checkpoint removed)."""
    items = {"state": without_empty(state), "policy": state.agent.actor_params}
    if jax.tree.leaves(state.agent.method_state):
        items["method_state"] = state.agent.method_state
    directory = Path(str(manager.directory))
    what = f"checkpoint {chunk} of [{config.task}/{config.method}]"
    require_space(directory, checkpoint_bytes(manager), what)
    meta = {"history": history, "config": config.to_dict(), "padded_seeds": padded}
    args = {name: ocp.args.StandardSave(tree) for name, tree in items.items()}
    try:
        with held_stderr(directory.parent / "checkpoint_error.log") as held:
            manager.save(chunk, args=ocp.args.Composite(**args, meta=ocp.args.JsonSave(meta)))
            manager.wait_until_finished()
    except Exception as error:
        raise failed_save(error, held, directory, chunk, what) from None
    write_digest(directory / str(chunk))


def checkpoint_bytes(manager: ocp.CheckpointManager) -> int:
    """About what the next checkpoint will take on disk: the newest one's size. Before the
    first there is no good guess (orbax compresses, so a buffer still mostly empty takes a
    fraction of its arrays' bytes): 0, and a failed write is reported by ``failed_save``."""
    latest = manager.latest_step()
    if latest is None:
        return 0
    return directory_bytes(Path(str(manager.directory)) / str(latest))


def failed_save(error: Exception, held: dict, directory: Path, chunk: int, what: str) -> Exception:
    """The one error to raise for a checkpoint write that failed: ``DiskFullError`` naming
    the cause when the disk (or a quota, or a file-size limit) was full, else ``error`` itself;
    either way the partial checkpoint is removed first."""
    for partial in directory.glob(f"{chunk}.orbax-checkpoint-tmp*"):
        shutil.rmtree(partial, ignore_errors=True)
    cause = full_disk_cause(error, held["text"])
    if cause is None:
        return error
    log = f"; the writer's own messages are in {held['log']}" if held["log"] else ""
    return DiskFullError(
        f"could not write {what} in {directory}: {cause}; the partial checkpoint was removed "
        f"and the chunks before it are kept; free some space and resume with the same "
        f"command{log}",
    )


def write_done(run_dir: Path) -> None:
    """``done.json`` of a finished run: the timings of every sitting that trained it
    (``sittings.done_summary``: compile time, mean chunk time, seed-steps/s over all timed
    chunks and at the median one, which chunks slowed by other work on the machine move less,
    devices, the grid's methods as ``program`` when it shared one), and the CPU it ran on
    (``cpu``, and ``host``: the ``host_fingerprint``, since the numbers repeat bit for bit only
    on the same kind of CPU)."""
    summary = done_summary(read_sittings(run_dir))
    summary.update(cpu=cpu_model(), host=host_fingerprint())
    write_atomic(Path(run_dir) / "done.json", json.dumps(summary, indent=2) + "\n")


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The metric rows of a run directory (empty if none were written yet); a line that does
    not parse raises ``DamagedFileError`` naming the file and the line."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    rows = []
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except ValueError as error:
            raise DamagedFileError(
                f"{path} line {number} is damaged ({error}); a sweep rebuilds the file from the "
                "run's latest checkpoint when it is started again"
            ) from None
    return rows


def finished_metrics(run_dir: Path, log: Callable[[str], None]) -> list[dict]:
    """A finished run's metric rows; if ``metrics.jsonl`` is damaged, they are rebuilt from the
    latest checkpoint's metadata (which holds the whole history) and the file is rewritten."""
    try:
        return read_metrics(run_dir)
    except DamagedFileError as error:
        manager = _manager(run_dir)
        latest = manager.latest_step()
        if latest is None:
            raise
        meta = manager.restore(latest, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        manager.close()
        history = meta["meta"]["history"]
        write_atomic(run_dir / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in history))
        log(f"{error}; rebuilt it from checkpoint {latest} ({len(history)} rows)")
        return history
