"""Several methods of one task trained in one program: the runs (method, seed) are one vmapped
axis, sharded over the devices, so every env step and SAC update of all of them is batched.

The methods share a program through ``methods.stack_methods`` (``lax.switch`` on each run's
member index); only methods with equal ``methods.grid_key`` can (cost critic or not, same
method-state shapes; CBF never; a member that sees fewer features than another, as Lyapunov
beside AdaLam's observed lam, is fed zeros in front of its own, and its state is widened in
the grid and narrowed back in its run directory: ``methods.widen_to``), which
``group_runs`` sorts out, in programs of at most ``RUNS_PER_DEVICE`` runs per device (more
runs per program were slower here).
Each method keeps its own run directory in exactly the single-method layout of
``autosafe_jax.runner``: ``config.json``, ``metrics.jsonl``, ``checkpoints/`` (its seeds' states
only, stored as ``padded_seeds = seeds``) and ``done.json`` (with ``"program"`` naming the
grid). So a grid run resumes as a grid or alone, ``load_policy`` and the plots read it as
usual, and a method trained alone resumes in a grid.

A method's numbers in the grid agree with its numbers alone to float32 rounding, not bit for
bit: the grid's program is a different XLA program (other batch sizes, the switch's selects
fused into the method's arithmetic), whose vectorised transcendental functions and fusions
round differently in the last bit; trajectories then drift apart as any float perturbation
does (``tests/test_grid.py`` measures it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from autosafe_jax.config import TrainConfig
from autosafe_jax.methods import grid_key, method_of, narrow_to, stack_methods, widen_to
from autosafe_jax.runlock import writer_lock
from autosafe_jax.runner import (
    InChunkProgress,
    SeedParallel,
    _manager,
    check_config,
    jit_once,
    last_chunk,
    progress_line,
    quarantine,
    record_chunk,
    restore_checkpoint,
    seed_keys,
    train_chunks,
    usable_checkpoint,
    write_done,
)
from autosafe_jax.sittings import begin_sitting, note_chunk
from autosafe_jax.stop import uninterrupted
from autosafe_jax.train import TrainState, make_train


def common_config(configs: list[TrainConfig]) -> TrainConfig:
    """The shared configuration of a grid's members (``method`` is the first member's); every
    other field must be equal, else a ``ValueError`` names the fields that differ."""
    base = configs[0]
    for other in configs[1:]:
        diff = [k for k in dataclasses.replace(other, method=base.method).differences(base)]
        if diff:
            raise ValueError(
                f"{base.method} and {other.method} cannot share a grid: their configs differ "
                f"in {diff}"
            )
    return base


class GridParallel(SeedParallel):
    """``SeedParallel`` over the runs of several methods: run ``r`` is seed ``seed_index[r]`` of
    member ``member[r]`` (``configs[member[r]]``); padding repeats the last run and is dropped.

    ``member_state(state, m)`` gives member ``m``'s standalone ``TrainState`` (its seeds only,
    its own method state); ``join(states)`` lays standalone states out as the grid's state.
    """

    def __init__(self, configs: list[TrainConfig], devices: list[Any] | None = None) -> None:
        base = common_config(configs)
        self.configs = list(configs)
        self.stacked = stack_methods(tuple(method_of(c) for c in configs))
        trainer = make_train(base, self.stacked)
        self.member_trainers = [make_train(c) for c in configs]
        member = [m for m, c in enumerate(configs) for _ in range(c.seeds)]
        runs = len(member)
        super().__init__(trainer, devices, runs=runs)
        pad = self.padded - runs
        self.member = np.asarray(member + [member[-1]] * pad, np.int32)
        self.rows = [np.flatnonzero(self.member[:runs] == m) for m in range(len(configs))]
        key = jax.ShapeDtypeStruct((2,), jnp.uint32)
        # One run's state as the grid holds it (method state unwrapped) and as each member
        # holds it alone: they differ only where a member sees fewer features (``widen_to``).
        self.wide = unwrapped(jax.eval_shape(trainer.init, key))
        self.narrow = [jax.eval_shape(t.init, key) for t in self.member_trainers]

        def init(key: jax.Array, member: jax.Array) -> TrainState:
            # Each member's agent starts as it does alone (its own input size and method
            # state), widened; the buffer and env come from the grid's trainer.
            ts = unwrapped(trainer.init(key))
            agents = [
                lambda k, t=t: jax.tree.map(
                    lambda x, like: widen_to(x, like.shape), t.init(k).agent, ts.agent
                )
                for t in self.member_trainers
            ]
            return wrapped(ts.replace(agent=jax.lax.switch(member, agents, key)), member)

        self.init = jit_once(self.sharded(init), self.devices)

    @property
    def runs(self) -> int:
        """Real runs (all members' seeds), without padding."""
        return sum(c.seeds for c in self.configs)

    def keys(self) -> jax.Array:
        """(padded, 2) PRNG keys: each member's seeds as ``seed_keys`` gives them alone."""
        keys = jnp.concatenate([seed_keys(c, c.seeds) for c in self.configs])
        return jnp.concatenate([keys, jnp.repeat(keys[-1:], self.padded - self.runs, 0)])

    def initial_state(self) -> TrainState:
        """Fresh state of every run, laid out across the devices under the run axis's spec,
        as a restored checkpoint is (``SeedParallel.initial_state``)."""
        keys = jax.device_put(self.keys(), self.sharding)
        members = jax.device_put(jnp.asarray(self.member), self.sharding)
        return jax.device_put(self.init(keys, members), self.sharding)

    def abstract_state(self) -> Any:
        """Shapes, dtypes and shardings of the grid's state."""
        keys = jax.ShapeDtypeStruct((self.padded, 2), jnp.uint32, sharding=self.sharding)
        members = jax.ShapeDtypeStruct((self.padded,), jnp.int32, sharding=self.sharding)
        shapes = jax.eval_shape(self.init, keys, members)
        return jax.tree.map(
            lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=self.sharding), shapes
        )

    def member_state(self, state: TrainState, m: int) -> TrainState:
        """Member ``m``'s standalone state (its seeds' rows, its own method state and input
        size) as arrays on the first device, copied from the devices' shards one member at a
        time (a grid's replay buffers can be gigabytes; a device-side gather would need a
        collective)."""
        rows, device = self.rows[m], self.devices[0]

        def own(x: jax.Array, alone: jax.ShapeDtypeStruct) -> jax.Array:
            # Leaf by leaf, so that at most one leaf is held twice.
            return jax.device_put(narrow_to(host_rows(x, rows), (len(rows), *alone.shape)), device)

        return jax.tree.map(own, unwrapped(state), self.narrow[m])

    def join(self, states: list[TrainState]) -> TrainState:
        """The grid's state from each member's standalone state (seeds rows first)."""
        grid_rows = []
        for m, (config, ts) in enumerate(zip(self.configs, states, strict=True)):
            n = config.seeds
            ts = jax.tree.map(
                lambda x, s, n=n: widen_to(np.asarray(x)[:n], (n, *s.shape)), ts, self.wide
            )
            grid_rows.append(wrapped(ts, np.full((n,), m, np.int32)))
        joined = jax.tree.map(lambda *xs: np.concatenate(xs), *grid_rows)
        pad = self.padded - self.runs

        def lay_out(x: np.ndarray) -> jax.Array:
            return jax.device_put(np.concatenate([x, np.repeat(x[-1:], pad, 0)]), self.sharding)

        return jax.tree.map(lay_out, joined)


def unwrapped(ts: TrainState) -> TrainState:
    """``ts`` with a grid's method state ``{"member", "state"}`` replaced by its ``state``."""
    return ts.replace(agent=ts.agent.replace(method_state=ts.agent.method_state["state"]))


def wrapped(ts: TrainState, member: Any) -> TrainState:
    """``ts`` (a member's own method state) with the grid's ``{"member", "state"}`` around it."""
    method_state = {"member": member, "state": ts.agent.method_state}
    return ts.replace(agent=ts.agent.replace(method_state=method_state))


def host_rows(x: jax.Array, rows: np.ndarray) -> np.ndarray:
    """Rows ``rows`` (ascending) of a run-sharded array ``x`` as numpy, read shard by shard
    (only those rows are copied)."""
    parts = []
    for shard in sorted(x.addressable_shards, key=lambda sh: sh.index[0].start or 0):
        data = np.asarray(shard.data)
        start = shard.index[0].start or 0
        mine = rows[(rows >= start) & (rows < start + data.shape[0])] - start
        if mine.size:
            parts.append(data[mine])
    return np.concatenate(parts)


# Runs per device at which a grid program was fastest on this machine's 2 cores (make bench,
# grid section, paper sizes; docs/performance.md, "The grid against one method at a time"):
# 5 (two methods' 10 runs, 1.07-1.19x their methods alone) beats 13 (five methods' 25 runs:
# 1.02x on cart-pole, 0.88x on the quadrotor), where the runs' weights and optimiser states no
# longer stay in cache between the vmapped operations.
RUNS_PER_DEVICE = 5


def split_by_capacity(group: list[int], seeds: list[int], capacity: int) -> list[list[int]]:
    """``group`` (indices, in order) cut into consecutive programs of at most ``capacity`` runs
    (``seeds[i]`` runs each; a member bigger than the capacity gets a program of its own)."""
    programs: list[list[int]] = []
    runs = 0
    for index in group:
        if programs and runs + seeds[index] <= capacity:
            programs[-1].append(index)
            runs += seeds[index]
        else:
            programs.append([index])
            runs = seeds[index]
    return programs


def group_runs(
    configs: list[TrainConfig],
    run_dirs: list[Path],
    devices: int = 1,
    per_device: int = RUNS_PER_DEVICE,
) -> list[list[int]]:
    """Indices of ``configs`` grouped into programs, in order of first appearance: runs share a
    program when their methods have equal ``grid_key``, they stand at the same point (no
    checkpoint yet, or the same latest chunk) and together they fit ``per_device`` runs on each
    of ``devices``. Finished runs (``done.json``) are left out."""
    groups: dict[tuple, list[int]] = {}
    for index, (config, run_dir) in enumerate(zip(configs, run_dirs, strict=True)):
        if (run_dir / "done.json").exists():
            continue
        key = (grid_key(method_of(config)), latest_chunk(run_dir))
        groups.setdefault(key, []).append(index)
    seeds = [c.seeds for c in configs]
    capacity = per_device * devices
    programs = [p for g in groups.values() for p in split_by_capacity(g, seeds, capacity)]
    return sorted(programs, key=lambda p: p[0])


def latest_chunk(run_dir: Path) -> int | None:
    """The latest checkpointed chunk of ``run_dir`` (None without one)."""
    if not (run_dir / "checkpoints").is_dir():
        return None
    manager = _manager(run_dir)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def restore_members(
    parallel: GridParallel, managers: list, chunk: int
) -> tuple[TrainState, list[list[dict]]]:
    """The grid's state from each member's checkpoint ``chunk``, and their metric histories."""
    states, histories = [], []
    for trainer, manager in zip(parallel.member_trainers, managers, strict=True):
        alone = SeedParallel(trainer, parallel.devices)
        state, meta = restore_checkpoint(manager, chunk, alone)
        states.append(state)
        histories.append(meta["history"])
    return parallel.join(states), histories


def member_metrics(parallel: GridParallel, metrics: dict, m: int) -> dict:
    """Member ``m``'s rows of a chunk's metrics (arrays of shape (its seeds,))."""
    return {name: np.asarray(v)[parallel.rows[m]] for name, v in metrics.items()}


def start_members(
    parallel: GridParallel,
    managers: list[ocp.CheckpointManager],
    label: str,
    log: Callable[[str], None],
) -> tuple[TrainState, list[list[dict]], int]:
    """The grid state to train from (fresh, or every member's latest checkpoint, which must be
    the same chunk), each member's metric rows so far, and the next chunk's index. Damaged
    checkpoints are skipped as in ``runner.usable_checkpoint``."""
    steps = [usable_checkpoint(m, label, log) for m in managers]
    if len(set(steps)) > 1 and None not in steps:
        # A member's newest checkpoint was damaged: all go back to the newest chunk they share.
        for manager in managers:
            for newer in [s for s in manager.all_steps() if s > min(steps)]:
                log(f"{label} moving {manager.directory}/{newer} aside to resume with the others")
                quarantine(manager, newer)
        steps = [min(steps)] * len(steps)
    latest = set(steps)
    if len(latest) != 1:
        raise ValueError(f"{label} members stand at different chunks {sorted(latest, key=str)}")
    (latest,) = latest
    if latest is None:
        return parallel.initial_state(), [[] for _ in managers], 0
    state, histories = restore_members(parallel, managers, latest)
    log(f"{label} resuming after chunk {latest}")
    return state, histories, latest + 1


def run_grid(
    configs: list[TrainConfig],
    run_dirs: list[str | Path],
    *,
    log: Callable[[str], None] | None = None,
    max_chunks: int | None = None,
    later_seed_steps: int = 0,
) -> list[list[dict]]:
    """Train ``configs`` (one task, several methods, equal ``grid_key``, all fresh or all at
    the same checkpoint) together in one program, each in its own run directory; returns each
    member's metric rows. ``max_chunks`` and ``later_seed_steps`` as in ``runner.run``."""
    run_dirs = [Path(d) for d in run_dirs]
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    with contextlib.ExitStack() as locks:
        for config, run_dir in zip(configs, run_dirs, strict=True):
            run_dir.mkdir(parents=True, exist_ok=True)
            locks.enter_context(writer_lock(run_dir))
            check_config(config, run_dir)
        return train_grid(configs, run_dirs, log, max_chunks, later_seed_steps)


def train_grid(
    configs: list[TrainConfig],
    run_dirs: list[Path],
    log: Callable[[str], None],
    max_chunks: int | None,
    later_seed_steps: int,
) -> list[list[dict]]:
    """``run_grid``'s training, under every member's writer lock (configs already checked)."""
    parallel = GridParallel(configs)
    base, name = configs[0], parallel.stacked.name
    label = f"[{base.task}/{name}]"
    managers = [_manager(d) for d in run_dirs]
    state, histories, first_chunk = start_members(parallel, managers, label, log)
    program, compile_s = parallel.compile_segmented(state)
    log(
        f"{label} compiled one chunk of {base.chunk_steps} steps x {parallel.runs} runs "
        f"({len(configs)} methods) on {parallel.num_devices} device(s) in {compile_s:.1f} s"
    )
    shown = dataclasses.replace(base, method=name, seeds=parallel.runs)
    progress = InChunkProgress(shown, log, later_seed_steps)
    progress.start(first_chunk * base.chunk_steps)
    steps = parallel.runs * base.chunk_steps
    sittings = [
        begin_sitting(d, compile_s, steps, parallel.num_devices, log, name) for d in run_dirs
    ]

    def keep(chunk: int, state: TrainState, metrics: dict, seconds: float) -> None:
        rate = steps / seconds
        with uninterrupted():  # every member keeps the chunk, or none does
            for m, (config, run_dir) in enumerate(zip(configs, run_dirs, strict=True)):
                rows = record_chunk(
                    config,
                    run_dir,
                    managers[m],
                    chunk,
                    parallel.member_state(state, m),
                    member_metrics(parallel, metrics, m),
                    histories[m],
                    config.seeds,
                )
                note_chunk(run_dir, sittings[m], chunk, seconds)
                log(progress_line(config, rows, rate, later_seed_steps, program=shown))

    chunks = range(first_chunk, last_chunk(base, first_chunk, max_chunks))
    train_chunks(program, state, chunks, progress, keep, managers, label, base.chunk_steps)
    if chunks.stop == base.num_chunks:
        for run_dir in run_dirs:
            write_done(run_dir)
    for manager in managers:
        manager.close()
    return histories


__all__ = [
    "RUNS_PER_DEVICE",
    "GridParallel",
    "common_config",
    "group_runs",
    "latest_chunk",
    "run_grid",
    "split_by_capacity",
]
