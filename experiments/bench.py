"""Benchmark the AutoSafe training loop: throughput, compile time, memory, FLOPs, scaling.

    python -m experiments.bench                 # paper sizes; writes docs/bench/bench.json
    python -m experiments.bench --quick         # tiny smoke run (writes runs/bench-quick.json)
    make bench                                  # the same with two host devices (both cores)

Every measurement point runs in a fresh subprocess (so its peak RSS is its own and its device
count is set before jax starts). Throughput is timed on whole jitted chunks after compilation
and after ``--warm-chunks`` untimed chunks; a chunk is the full training loop (env step, replay
insert, one SAC update per env step, and the chunk's closing evaluation).

Sections (``--only``): ``flops`` (XLA cost analysis of one SAC update, and the update alone
timed in a scan), ``peak`` (matmul throughput at the update's shapes on 1 and 2 devices, and
a plain chain of six 256x256 layers trained with 1, 3 and 8 runs per device: the big products
alone), ``profile`` (XLA's per-op profile of one update by kind: ``experiments.profile_update``),
``headline`` (cart-pole, paper sizes, ``--seeds``), ``scaling`` (seeds x buffer sizes x
``--scale-dtypes``) and ``tasks`` (compile time and 1-seed throughput of every task at its own
buffer size) and
``quadruped`` (the quadruped step alone, controller QP + MJX physics, for 1 and ``--seeds``
environments; the training loop for 1 and ``--seeds`` seeds at the sweep's 10^4-step chunk,
with its closing evaluation of five 750-step episodes timed apart; and what the paper's
budget takes), ``reset`` (the quadruped's training segment resetting only where an
episode ended, as shipped, beside resetting every seed on every step), ``grid``,
``precision`` (one program of ``--method`` per task with float32 and with bfloat16 products,
``TrainConfig.matmul_dtype``, side by side, and the layer chain in both), ``side-by-side``
(two runs of ``--side-tasks`` as one program on two devices, as two one-device processes each
pinned to its own core, and as two unpinned ones) and ``deploy``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from autosafe_jax.config import MATMUL_DTYPES
from experiments.profile_update import alternatives_point, format_profile, profile_point

SECTIONS = (
    "flops",
    "peak",
    "profile",
    "headline",
    "scaling",
    "tasks",
    "quadruped",
    "reset",
    "grid",
    "precision",
    "side-by-side",
    "deploy",
)
PAPER_METHODS = "autosafe,sac,simplex,adalam,residual,lyapunov,lagrangian"
QUADROTOR_PANEL_SEED_STEPS = 7 * 5 * 1_000_000  # Figure 4's quadrotor panel (Table 2)
MATMUL_SHAPES = {  # name: (lhs, rhs, contraction) for the dense layers of width 256, batch 128
    "fwd (128,256)@(256,256)": "fwd",
    "bwd-input (128,256)@(256,256)^T": "bwd_input",
    "bwd-weight (128,256)^T@(128,256)": "bwd_weight",
}


def log(line: str) -> None:
    """Progress on stderr (stdout of a worker carries its JSON result)."""
    print(f"[bench] {line}", file=sys.stderr, flush=True)


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ---------------------------------------------------------------- workers (fresh processes)


def memory_stats(compiled: Any) -> dict[str, int]:
    """The compiled executable's own memory analysis (bytes), fields as XLA names them."""
    try:
        stats = compiled.memory_analysis()
    except Exception as exc:  # not every backend / version implements it
        return {"error": repr(exc)}
    if isinstance(stats, (list, tuple)):
        stats = stats[0]
    names = (
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "alias_size_in_bytes",
        "temp_size_in_bytes",
        "generated_code_size_in_bytes",
        "peak_memory_in_bytes",
    )
    return {n: int(getattr(stats, n)) for n in names if getattr(stats, n, None) is not None}


def cost_stats(compiled: Any) -> dict[str, float]:
    """XLA's cost analysis of a compiled executable (flops, bytes accessed, ...)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return {
        k: float(v) for k, v in cost.items() if k in ("flops", "bytes accessed", "transcendentals")
    }


def time_chunks(compiled: Any, state: Any, chunks: int, seed_steps: int) -> list[float]:
    """Seconds of each of ``chunks`` consecutive calls of the compiled chunk from ``state``
    (``seed_steps`` per chunk, for the log line)."""
    import jax

    times = []
    for i in range(chunks):
        start = time.perf_counter()
        state, metrics = compiled(state)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - start)
        rate = seed_steps / times[-1]
        log(f"  chunk {i + 1}/{chunks}: {times[-1]:.2f} s ({rate:.0f} seed-steps/s)")
    return times


def time_split_chunks(
    program: Any, state: Any, chunks: int, seed_steps: int
) -> tuple[list[float], list[float]]:
    """Seconds of each of ``chunks`` consecutive segmented chunks (``runner.SegmentedChunk``)
    from ``state``, and of each one's closing ``finish`` (the evaluation and the metrics)."""
    import jax

    times, finish_times = [], []
    for i in range(chunks):
        start = time.perf_counter()
        sums = program.zero_sums(state.step)
        for _ in range(program.segments):
            state, sums = program.segment(state, sums)
        jax.block_until_ready((state, sums))
        trained = time.perf_counter()
        state, metrics = program.finish(state, sums)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - start)
        finish_times.append(time.perf_counter() - trained)
        log(
            f"  chunk {i + 1}/{chunks}: {times[-1]:.2f} s ({seed_steps / times[-1]:.0f} "
            f"seed-steps/s), of which the evaluation {finish_times[-1]:.2f} s"
        )
    return times, finish_times


def train_point(spec: dict[str, Any]) -> dict[str, Any]:
    """Compile and time the training chunk for one (task, method, seeds, buffer) point."""
    import jax

    from autosafe_jax.config import paper_config
    from autosafe_jax.runner import SeedParallel
    from autosafe_jax.train import make_train

    baseline = peak_rss_mb()
    chunk = spec["chunk_steps"]
    chunks = spec["warm_chunks"] + spec["timed_chunks"]
    overrides: dict[str, Any] = dict(
        seeds=spec["seeds"], chunk_steps=chunk, total_steps=chunk * chunks
    )
    if spec.get("buffer_size"):
        overrides["buffer_size"] = spec["buffer_size"]
    named = ("eval_episodes", "episode_length", "matmul_dtype")
    overrides.update({k: spec[k] for k in named if k in spec})
    config = paper_config(spec["task"], spec["method"], **overrides)
    parallel = SeedParallel(make_train(config))
    state = jax.block_until_ready(parallel.initial_state())
    state_bytes = sum(leaf.nbytes for leaf in jax.tree.leaves(state))
    split = bool(spec.get("split_eval"))
    compiled, compile_s = (parallel.compile_segmented if split else parallel.compile)(state)
    log(
        f"{config.task}/{config.method} seeds={config.seeds} buffer={config.buffer_size}: "
        f"compiled in {compile_s:.1f} s on {parallel.num_devices} device(s)"
    )
    extra: dict[str, Any] = {}
    wait_for_partners(spec)
    if split:
        times, finish = time_split_chunks(compiled, state, chunks, config.seeds * chunk)
        extra["eval_s"] = finish[spec["warm_chunks"] :]
        compiled = compiled.segment  # the memory stats below: the training segment
    else:
        times = time_chunks(compiled, state, chunks, config.seeds * chunk)
    timed = times[spec["warm_chunks"] :]
    chunk_s = statistics.median(timed)
    if split:
        extra["eval_share"] = statistics.median(extra["eval_s"]) / chunk_s
    return {
        **spec,
        **extra,
        "buffer_size": config.buffer_size,
        "devices": parallel.num_devices,
        "padded_seeds": parallel.padded,
        "compile_s": compile_s,
        "chunk_s": timed,
        "warm_chunk_s": times[: spec["warm_chunks"]],
        "steps_per_s_per_seed": chunk / chunk_s,
        "seed_steps_per_s": config.seeds * chunk / chunk_s,
        "state_mb": state_bytes / 2**20,
        "baseline_rss_mb": baseline,
        "peak_rss_mb": peak_rss_mb(),
        "executable_memory": memory_stats(compiled),
    }


def program_point(spec: dict[str, Any]) -> dict[str, Any]:
    """Compile and time one program of a sweep: ``spec["methods"]`` (one: the single-method
    ``SeedParallel``; several: their ``GridParallel``) x ``seeds`` at the task's paper sizes,
    chunks of ``chunk_steps`` run as the sweep runs them (``SegmentedChunk``) after
    ``warm_chunks`` untimed ones."""
    import jax

    from autosafe_jax.config import paper_config
    from autosafe_jax.grid import GridParallel
    from autosafe_jax.runner import SeedParallel
    from autosafe_jax.train import make_train

    chunk = spec["chunk_steps"]
    chunks = spec["warm_chunks"] + spec["timed_chunks"]
    overrides = dict(seeds=spec["seeds"], chunk_steps=chunk, total_steps=chunk * chunks)
    if spec.get("buffer_size"):
        overrides["buffer_size"] = spec["buffer_size"]
    overrides["matmul_dtype"] = spec.get("matmul_dtype", "float32")
    configs = [paper_config(spec["task"], m, **overrides) for m in spec["methods"]]
    if len(configs) == 1:
        parallel = SeedParallel(make_train(configs[0]))
        runs = configs[0].seeds
    else:
        parallel = GridParallel(configs)
        runs = parallel.runs
    state = jax.block_until_ready(parallel.initial_state())
    compiled, compile_s = parallel.compile_segmented(state)  # what the sweep compiles and runs
    name = "+".join(spec["methods"])
    log(f"{spec['task']}/{name}: {runs} runs compiled in {compile_s:.1f} s")
    times = time_chunks(compiled, state, chunks, runs * chunk)
    timed = times[spec["warm_chunks"] :]
    return {
        **spec,
        "runs": runs,
        "padded_runs": parallel.padded,
        "devices": parallel.num_devices,
        "compile_s": compile_s,
        "chunk_s": timed,
        "seed_steps_per_s": runs * chunk / statistics.median(timed),
        "peak_rss_mb": peak_rss_mb(),
    }


def sweep_programs(
    task: str, methods: list[str], grid: bool, seeds: int = 5, devices: int = 2
) -> list[list[str]]:
    """The programs a fresh sweep of ``methods`` runs: each method alone, or as the sweep's
    grid groups them (``autosafe_jax.grid.group_runs``)."""
    if not grid:
        return [[m] for m in methods]
    from autosafe_jax.config import paper_config
    from autosafe_jax.grid import group_runs

    configs = [paper_config(task, m, seeds=seeds) for m in methods]
    nowhere = [Path("/nonexistent") / m for m in methods]
    return [[methods[i] for i in p] for p in group_runs(configs, nowhere, devices)]


def sweep_rate(rows: list[dict[str, Any]]) -> float | None:
    """Seed-steps/s of a sweep's programs (``program_point`` rows): all their timed seed-steps
    over all their timed chunk seconds, compile excluded; None if a program failed."""
    if any("error" in r for r in rows):
        return None
    steps = sum(r["runs"] * r["chunk_steps"] * len(r["chunk_s"]) for r in rows)
    return steps / sum(sum(r["chunk_s"]) for r in rows)


def grid_comparison(points: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Seed-steps/s of a whole sweep both ways (``sweep_rate``) and their ratio."""
    grid, single = sweep_rate(points["grid"]), sweep_rate(points["single"])
    out = {
        "grid_seed_steps_per_s": grid,
        "single_seed_steps_per_s": single,
        "grid_speedup": grid / single if grid and single else None,
        "grid_compile_s": sum(r.get("compile_s", 0.0) for r in points["grid"]),
        "programs": points,
    }
    for mode in [m for m in points if m not in ("grid", "single")]:
        rate = sweep_rate(points[mode])
        out.setdefault("by_dtype", {})[mode.removeprefix("grid-")] = {
            "grid_seed_steps_per_s": rate,
            "grid_speedup": rate / single if rate and single else None,
            "grid_compile_s": sum(r.get("compile_s", 0.0) for r in points[mode]),
        }
    return out


def env_step_point(spec: dict[str, Any]) -> dict[str, Any]:
    """Compile and time a jitted ``lax.scan`` of ``steps`` control steps of ``batch`` vmapped
    environments of ``task`` under a zero action (the environment alone, no learning)."""
    import jax
    import jax.numpy as jnp

    from envs_mjx import make

    env = make(spec["task"])
    zero = jnp.zeros(int(env.action_size))

    def one(rng: jax.Array) -> jax.Array:
        def body(state: Any, _: Any) -> tuple[Any, None]:
            return env.step(state, zero), None

        final, _ = jax.lax.scan(body, env.reset(rng), None, length=spec["steps"])
        return final.obs

    fn = jax.jit(jax.vmap(one))
    rngs = jax.random.split(jax.random.PRNGKey(0), spec["batch"])
    start = time.perf_counter()
    compiled = fn.lower(rngs).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(rngs))
    run_s = _timed(lambda: compiled(rngs))
    log(f"{spec['task']} step x {spec['batch']}: {spec['batch'] * spec['steps'] / run_s:.0f}/s")
    return {
        **spec,
        "compile_s": compile_s,
        "run_s": run_s,
        "env_steps_per_s": spec["batch"] * spec["steps"] / run_s,
    }


def reset_point(spec: dict[str, Any]) -> dict[str, Any]:
    """The quadruped's training segment for ``seeds`` seeds as shipped (``AutoResetWrapper``
    resets only on steps where some seed's episode ended) and with every seed reset on every
    step (the wrapper before), compiled side by side and timed in turns: seed-steps/s of
    each, the best of ``rounds``, and their ratio. ``overrides``: config fields (smaller sizes
    for a smoke run)."""
    from unittest import mock

    import jax

    import autosafe_jax.train as train_module
    from autosafe_jax.config import paper_config
    from autosafe_jax.runner import SeedParallel
    from envs_mjx.base import AutoResetWrapper, restart_where

    class ResetEveryStep(AutoResetWrapper):
        def restart(self, ended, reset_rng, after, params=None):
            return restart_where(ended, self.env.reset(reset_rng, params), after)

    overrides = spec.get("overrides", {})
    config = paper_config(spec["task"], "autosafe", seeds=spec["seeds"], **overrides)
    programs, carries = {}, {}
    for name, wrapper in (("shipped", AutoResetWrapper), ("every_step", ResetEveryStep)):
        with mock.patch.object(train_module, "AutoResetWrapper", wrapper):
            parallel = SeedParallel(train_module.make_train(config))
        state = parallel.initial_state()
        sums = parallel.zero_sums(state.step)
        programs[name] = parallel.segment.lower(state, sums).compile()
        carries[name] = jax.block_until_ready(programs[name](state, sums))  # untimed warm-up
    # The segment donates its (state, sums), so each program goes on from its own last output.
    times: dict[str, list[float]] = {name: [] for name in programs}
    for _ in range(spec["rounds"]):
        for name, program in programs.items():
            start = time.perf_counter()
            carries[name] = jax.block_until_ready(program(*carries[name]))
            times[name].append(time.perf_counter() - start)
    seed_steps = config.seeds * config.segment_steps
    rates = {name: seed_steps / min(t) for name, t in times.items()}
    log(
        f"quadruped segment: {rates['shipped']:.0f} seed-steps/s shipped, "
        f"{rates['every_step']:.0f} resetting every step"
    )
    return {
        **spec,
        "segment_steps": config.segment_steps,
        "segment_s": times,
        "seed_steps_per_s": rates,
        "speedup": rates["shipped"] / rates["every_step"],
    }


def dense_flops(sizes: list[int], batch: int) -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass of an MLP with layer ``sizes``."""
    return sum(2 * batch * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


def analytic_update_flops(obs: int, act: int, hidden: tuple[int, ...], batch: int) -> float:
    """Matmul FLOPs of one SAC update, counted by hand (cross-check of XLA's count).

    A = actor forward, C = both critics forward. Target: A + C; critic loss and grads: 3C;
    actor loss and grads: 3A + 2C (weight grads of the actor only, input grads of the critic).
    """
    a = dense_flops([obs, *hidden, 2 * act + 1], batch)
    c = 2 * dense_flops([obs + act, *hidden, 1], batch)
    return float(4 * a + 6 * c)


def update_inputs(task: str, method: str, matmul_dtype: str = "float32") -> tuple[Any, Any, Any]:
    """(trainer, initial state, one random batch of ``batch_size`` transitions) of
    ``task``/``method`` at the paper's sizes, one seed, a 1000-transition buffer."""
    import jax

    from autosafe_jax.config import paper_config
    from autosafe_jax.train import make_train

    config = paper_config(task, method, seeds=1, buffer_size=1000, matmul_dtype=matmul_dtype)
    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))
    batch = jax.tree.map(
        lambda leaf: jax.random.normal(
            jax.random.PRNGKey(1), (config.batch_size, *leaf.shape[1:]), leaf.dtype
        ),
        state.buffer.data,
    )
    return trainer, state, batch


def update_scan(
    task: str,
    method: str,
    reps: int,
    wrap: Callable | None = None,
    matmul_dtype: str = "float32",
) -> tuple[Any, tuple, Any]:
    """``reps`` SAC updates of ``task``/``method`` (paper sizes, one seed, the hidden layers'
    products in ``matmul_dtype``) on one fixed random batch in one jitted ``lax.scan``:
    (compiled scan, its arguments, (trainer, batch)). ``wrap`` replaces the update function by
    ``wrap(update)`` (an alternative to time)."""
    import jax

    trainer, state, batch = update_inputs(task, method, matmul_dtype)
    update = wrap(trainer.agent.update) if wrap else trainer.agent.update

    def many(agent, keys):
        step = lambda s, k: (update(s, batch, k)[0], None)  # noqa: E731
        return jax.lax.scan(step, agent, keys)[0]

    args = (state.agent, jax.random.split(jax.random.PRNGKey(2), reps))
    return jax.jit(many).lower(*args).compile(), args, (trainer, batch)


def flops_point(spec: dict[str, Any]) -> dict[str, Any]:
    """XLA's FLOP count of exactly one ``trainer.agent.update`` on one batch; the update alone
    timed in a ``lax.scan`` of ``update_reps`` steps on a fixed batch; and the count of one
    update of each of ``spec["methods"]`` on each of ``spec["count_tasks"]``."""
    import jax
    import jax.numpy as jnp

    loop, args, (trainer, batch) = update_scan(spec["task"], spec["method"], spec["update_reps"])
    config = trainer.config
    update = jax.jit(trainer.agent.update)
    cost = cost_stats(update.lower(args[0], batch, args[1][0]).compile())
    jax.block_until_ready(loop(*args))
    best = min(_timed(lambda: loop(*args)) for _ in range(3))
    obs = int(trainer.env.observation_size)
    act = int(trainer.env.action_size)
    return {
        **spec,
        "batch_size": config.batch_size,
        "hidden": list(config.hidden),
        "xla_cost": cost,
        "update_flops": cost.get("flops"),
        "analytic_matmul_flops": analytic_update_flops(obs, act, config.hidden, config.batch_size),
        "update_only_per_s": spec["update_reps"] / best,
        "method_update_flops": {
            task: {m: method_update_flops(task, m) for m in spec["methods"]}
            for task in spec["count_tasks"]
        },
        "jax_version": jax.__version__,
        "dtype": str(jnp.float32.dtype),
    }


def method_update_flops(task: str, method: str) -> float | None:
    """XLA's FLOP count of one ``method`` update on ``task`` at its paper sizes, compiled on a
    batch of ``update_inputs`` (counted, not run). SAC-Lagrangian's cost critics make its
    update dearer than the others'."""
    import jax

    trainer, state, batch = update_inputs(task, method)
    update = jax.jit(trainer.agent.update).lower(state.agent, batch, jax.random.PRNGKey(1))
    return cost_stats(update.compile()).get("flops")


def _timed(fn: Any) -> float:
    import jax

    start = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - start


def matmul_rate(kind: str, devices: int, reps: int, stack: int = 8) -> float:
    """GFLOP/s of ``reps`` dependent-accumulate matmuls of one SAC layer shape per device,
    all ``devices`` working at once (``shard_map`` over a leading device axis)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec

    batch, width = 128, 256
    mesh = Mesh(np.array(jax.devices()[:devices]), ("d",))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    xs = jax.random.normal(keys[0], (devices, stack, batch, width), jnp.float32) / 16.0
    if kind == "bwd_weight":
        ys = jax.random.normal(keys[1], (devices, stack, batch, width), jnp.float32) / 16.0
    else:
        ys = jax.random.normal(keys[1], (devices, 1, width, width), jnp.float32) / 16.0
    ops = {
        "fwd": lambda a, b: a @ b,
        "bwd_input": lambda a, b: a @ b.T,
        "bwd_weight": lambda a, b: a.T @ b,
    }
    op = ops[kind]
    out_shape = (width, width) if kind == "bwd_weight" else (batch, width)

    def per_device(x, y):
        def body(i, acc):
            j = i % stack
            return acc + op(x[0, j], y[0, j % y.shape[1]])

        return jax.lax.fori_loop(0, reps, body, jnp.zeros(out_shape, jnp.float32))[None]

    spec = PartitionSpec("d")
    fn = jax.jit(
        jax.shard_map(per_device, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    )
    compiled = fn.lower(xs, ys).compile()
    jax.block_until_ready(compiled(xs, ys))
    best = min(_timed(lambda: compiled(xs, ys)) for _ in range(3))
    return devices * reps * 2 * batch * width * width / best / 1e9


CHAIN_LAYERS, CHAIN_WIDTH, CHAIN_BATCH = 6, 256, 128  # the layer chain of the peak section


def chain_rate(
    devices: int, runs_per_device: int, reps: int, matmul_dtype: str = "float32"
) -> float:
    """GFLOP/s of a plain chain of ``CHAIN_LAYERS`` dense ReLU layers (256x256, batch 128),
    forward and backward with a gradient step, ``reps`` steps in a scan, vmapped over
    ``runs_per_device`` independent weight sets per device, on ``devices`` devices at once:
    the update's big products without anything else. FLOPs counted by hand: per step and run,
    each layer's forward and weight gradient, and the input gradient of all but the first.
    ``matmul_dtype`` "bfloat16": the products of ``networks.bf16_dot``."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec

    from autosafe_jax.networks import bf16_dot

    dot = bf16_dot if matmul_dtype == "bfloat16" else jnp.matmul

    shape = (devices, runs_per_device, CHAIN_LAYERS, CHAIN_WIDTH, CHAIN_WIDTH)
    weights = jax.random.normal(jax.random.PRNGKey(0), shape, jnp.float32) / 16.0
    x = jax.random.normal(jax.random.PRNGKey(1), (CHAIN_BATCH, CHAIN_WIDTH), jnp.float32)

    def loss(w):
        h = x
        for layer in range(CHAIN_LAYERS):
            h = jax.nn.relu(dot(h, w[layer]))
        return jnp.mean(h**2)

    def train(w):
        step = lambda w, _: (w - 1e-3 * jax.grad(loss)(w), None)  # noqa: E731
        return jax.lax.scan(step, w, None, length=reps)[0]

    per_device = lambda w: jax.vmap(train)(w[0])[None]  # noqa: E731
    mesh, spec = Mesh(np.array(jax.devices()[:devices]), ("d",)), PartitionSpec("d")
    fn = jax.jit(
        jax.shard_map(per_device, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    )
    compiled = fn.lower(weights).compile()
    jax.block_until_ready(compiled(weights))
    best = min(_timed(lambda: compiled(weights)) for _ in range(3))
    products = 3 * CHAIN_LAYERS - 1
    flops = products * 2 * CHAIN_BATCH * CHAIN_WIDTH * CHAIN_WIDTH
    return devices * runs_per_device * reps * flops / best / 1e9


def peak_point(spec: dict[str, Any]) -> dict[str, Any]:
    """Matmul throughput at the update's layer shapes on 1 device and on all devices."""
    import jax

    results: dict[str, Any] = {}
    for devices in sorted({1, jax.device_count()}):
        rates = {
            label: matmul_rate(kind, devices, spec["matmul_reps"])
            for label, kind in MATMUL_SHAPES.items()
        }
        # Backprop does one forward, one input-grad and one weight-grad matmul per layer.
        mix = len(rates) / sum(1.0 / r for r in rates.values())
        chain = {
            str(runs): chain_rate(devices, runs, spec["chain_reps"]) for runs in spec["chain_runs"]
        }
        results[str(devices)] = {"gflops": rates, "mix_gflops": mix, "chain_gflops": chain}
        log(
            f"matmul peak on {devices} device(s): mix {mix:.1f} GFLOP/s "
            + ", ".join(f"{k.split()[0]} {v:.1f}" for k, v in rates.items())
            + "; layer chain "
            + ", ".join(f"{v:.1f} ({r} per device)" for r, v in chain.items())
        )
    return {**spec, "by_devices": results}


def chain_point(spec: dict[str, Any]) -> dict[str, Any]:
    """The layer chain (``chain_rate``, one run per device, every device) in each of
    ``spec["dtypes"]``: GFLOP/s by matmul dtype."""
    import jax

    rates = {
        dtype: chain_rate(jax.device_count(), 1, spec["chain_reps"], dtype)
        for dtype in spec["dtypes"]
    }
    log("layer chain: " + ", ".join(f"{d} {r:.1f} GFLOP/s" for d, r in rates.items()))
    return {**spec, "chain_gflops": rates}


def action_latencies(policy: Any, obs: np.ndarray, e: np.ndarray, calls: int) -> np.ndarray:
    """Seconds per ``policy(obs, e)`` call for one observation, ``calls`` times after a warm-up."""
    for _ in range(min(200, calls)):
        policy(obs, e)
    times = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        policy(obs, e)
        times[i] = time.perf_counter() - start
    return times


def latency_point(spec: dict[str, Any]) -> dict[str, Any]:
    """Per-action latency of the exported policy (numpy and onnxruntime) at the paper's sizes,
    one observation per call, this process pinned to one core."""
    import tempfile

    import jax
    import jax.numpy as jnp

    from autosafe_jax.config import paper_config
    from autosafe_jax.deploy import NumpyPolicy, OnnxPolicy, export_arrays, export_onnx
    from autosafe_jax.networks import Actor
    from autosafe_jax.tasks import make_env

    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    config = paper_config(spec["task"], spec["method"])
    env = make_env(config)
    actor = Actor(hidden=config.hidden, action_size=int(env.action_size))
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros(int(env.observation_size)))
    state = env.reset(jax.random.PRNGKey(1))
    obs, e = np.asarray(state.obs), np.asarray(state.safety_state)
    out: dict[str, Any] = {**spec, "hidden": list(config.hidden)}
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "policy.npz", **export_arrays(config, params))
        (Path(tmp) / "policy.onnx").write_bytes(export_onnx(config, params))
        runtimes = {"numpy": NumpyPolicy(Path(tmp) / "policy.npz")}
        runtimes["onnxruntime"] = OnnxPolicy(Path(tmp) / "policy.onnx")
        for name, policy in runtimes.items():
            times = action_latencies(policy, obs, e, spec["calls"]) * 1e6
            out[name] = {f"p{q}_us": float(np.percentile(times, q)) for q in (50, 99)}
            out[name]["max_us"] = float(times.max())
    return out


WORKERS = {
    "train": train_point,
    "flops": flops_point,
    "peak": peak_point,
    "env_step": env_step_point,
    "reset": reset_point,
    "program": program_point,
    "chain": chain_point,
    "latency": latency_point,
    "profile": profile_point,
    "alternatives": alternatives_point,
}


def run_worker(spec: dict[str, Any]) -> None:
    """Entry point of a measurement subprocess: one JSON line on stdout. With ``spec["cpus"]``
    the process first pins itself to those cores (``host.pin_to_cpus``), before JAX starts."""
    if spec.get("cpus"):
        from autosafe_jax.host import pin_to_cpus

        pin_to_cpus(spec["cpus"])
    print(json.dumps(WORKERS[spec["kind"]](spec)), flush=True)


def wait_for_partners(spec: dict[str, Any]) -> None:
    """With ``spec["barrier"]`` (a directory) and ``spec["parties"]``: say this worker is ready
    and wait until that many are, so that workers run side by side time the same seconds."""
    if not spec.get("barrier"):
        return
    barrier = Path(spec["barrier"])
    (barrier / f"ready-{os.getpid()}").touch()
    deadline = time.monotonic() + 1800
    while len(list(barrier.glob("ready-*"))) < spec["parties"]:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the other workers at {barrier} never became ready")
        time.sleep(0.05)


# ---------------------------------------------------------------- the parent


def xla_flags(devices: int) -> str:
    """``XLA_FLAGS`` for a worker: the caller's flags with the host device count replaced."""
    kept = [
        f for f in os.environ.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f
    ]
    return " ".join([f"--xla_force_host_platform_device_count={devices}", *kept])


def measure(spec: dict[str, Any], devices: int, python: str = sys.executable) -> dict[str, Any]:
    """Run one worker in a fresh process with ``devices`` host devices; errors become a row."""
    # One BLAS thread: the deployment latency is measured on one core (the others do not care).
    env = dict(os.environ, XLA_FLAGS=xla_flags(devices), OMP_NUM_THREADS="1")
    env.update(OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [python, "-m", "experiments.bench", "--worker", json.dumps(spec)]
    data, error = worker_output(cmd, env)
    if error:
        log(f"worker failed ({error}): {spec}")
        return {**spec, "error": error}
    return data


def worker_output(
    cmd: list[str], env: dict[str, str], timeout: float | None = None
) -> tuple[dict[str, Any], str | None]:
    """Run a worker command (it prints one JSON line last on stdout) from the repository root,
    for at most ``timeout`` seconds: (its JSON, None), or ({}, why it failed)."""
    root = Path(__file__).resolve().parent.parent
    try:
        proc = subprocess.run(
            cmd, env=env, stdout=subprocess.PIPE, text=True, cwd=root, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return {}, f"stopped by the time guard after {timeout:.0f} s"
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode or not lines:
        return {}, f"exit {proc.returncode}"
    return json.loads(lines[-1]), None


def parse_ints(text: str) -> list[int]:
    """'1,2,5' or '1e5,2e5' -> [1, 2, 5] / [100000, 200000]."""
    return [int(float(t)) for t in text.split(",") if t.strip()]


def registered_tasks() -> list[str]:
    """The tasks of the training registry (``autosafe_jax.tasks``)."""
    from autosafe_jax.tasks import task_names

    return task_names()


def default_buffers(tasks: list[str]) -> list[int]:
    """Each task's paper buffer size (Table 2), sorted, without repeats."""
    from autosafe_jax.config import paper_config

    return sorted({paper_config(t).buffer_size for t in tasks})


def fraction_of_peak(
    row: dict[str, Any], update_flops: float | None, peak: dict | None, of: str = "mix"
) -> float | None:
    """Update FLOP/s the loop sustains over a peak of the devices it used: ``of="mix"`` the
    single products' mix, ``of="chain"`` the best layer-chain rate (None if not measured)."""
    if not update_flops or not peak or "error" in row:
        return None
    by_dev = peak.get("by_devices", {}).get(str(row["devices"]))
    if not by_dev:
        return None
    rate = (
        by_dev["mix_gflops"] if of == "mix" else max(by_dev.get("chain_gflops", {}).values() or [0])
    )
    if not rate:
        return None
    # Padding seeds (5 seeds on 2 devices run as 6) do real work too.
    achieved = row["padded_seeds"] * row["steps_per_s_per_seed"] * update_flops
    return achieved / (rate * 1e9)


def percent(fraction: float | None) -> str | None:
    """0.734 -> '73%' (None stays None)."""
    return None if fraction is None else f"{100 * fraction:.0f}%"


def format_table(headers: list[str], rows: list[list[Any]]) -> str:
    """A plain aligned text table."""
    cells = [[_fmt(c) for c in r] for r in rows]
    widths = [
        max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)
    ]
    out = ["  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))]
    out.append("  ".join("-" * w for w in widths))
    out += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    return "\n".join(out)


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 10 else f"{value:.0f}"
    return str(value)


def train_rows(
    points: list[dict[str, Any]], flops: float | None, peak: dict | None
) -> list[list[Any]]:
    """Table rows for training points."""
    rows = []
    for p in points:
        if "error" in p:
            rows.append([p["task"], p["seeds"], p.get("buffer_size"), "error", *[None] * 6])
            continue
        dtype = p.get("matmul_dtype", "float32")
        rows.append(
            [
                p["task"] if dtype == "float32" else f"{p['task']} ({dtype})",
                p["seeds"],
                p["buffer_size"],
                p["devices"],
                p["compile_s"],
                p["steps_per_s_per_seed"],
                p["seed_steps_per_s"],
                p["peak_rss_mb"],
                percent(fraction_of_peak(p, flops, peak)),
                percent(fraction_of_peak(p, flops, peak, of="chain")),
            ]
        )
    return rows


TRAIN_HEADERS = [
    "task",
    "seeds",
    "buffer",
    "devices",
    "compile s",
    "steps/s/seed",
    "seed-steps/s",
    "peak RSS MiB",
    "of peak",
    "of chain",
]


def report(result: dict[str, Any]) -> str:
    """The human-readable summary printed at the end."""
    parts = [f"autosafe-jax benchmark ({result['meta']['when']}, {result['meta']['cpu']})"]
    flops = result.get("flops") or {}
    update_flops = flops.get("update_flops")
    peak = result.get("peak")
    if flops and "error" not in flops:
        parts.append(
            f"one SAC update: {update_flops / 1e6:.0f} MFLOP (XLA cost analysis), "
            f"{flops['analytic_matmul_flops'] / 1e6:.0f} MFLOP matmuls by hand; "
            f"update alone {flops['update_only_per_s']:.0f}/s on 1 device"
        )
        for task, by_method in (flops.get("method_update_flops") or {}).items():
            counts = ", ".join(f"{m} {f / 1e6:.0f}" for m, f in by_method.items() if f)
            parts.append(f"one {task} update per method, MFLOP (XLA): {counts}")
    if peak and "error" not in peak:
        for d, v in peak["by_devices"].items():
            chain = ", ".join(f"{g:.1f} ({r}/device)" for r, g in v.get("chain_gflops", {}).items())
            parts.append(
                f"matmul peak, {d} device(s): {v['mix_gflops']:.1f} GFLOP/s (fwd/bwd mix)"
                + (f"; layer chain {chain}" if chain else "")
            )
    if result.get("profile") and "error" not in result["profile"]:
        parts.append(format_profile(result["profile"]))
    for name in ("headline", "scaling", "tasks"):
        if result.get(name):
            parts.append(
                f"\n{name}:\n"
                + format_table(TRAIN_HEADERS, train_rows(result[name], update_flops, peak))
            )
    if result.get("quadruped"):
        parts.append(quadruped_report(result["quadruped"], update_flops, peak))
    if result.get("reset"):
        parts.append(reset_report(result["reset"]))
    if result.get("grid"):
        parts.append(grid_report(result["grid"]))
    if result.get("precision"):
        parts.append(precision_report(result["precision"]))
    if result.get("deploy") and "error" not in result["deploy"]:
        parts.append(deploy_report(result["deploy"]))
    return "\n".join(parts)


def deploy_report(point: dict[str, Any]) -> str:
    """The deployment row: per-action latency p50 / p99 per runtime against the 20 ms budget."""
    rows = [
        [name, point[name]["p50_us"], point[name]["p99_us"], point[name]["max_us"]]
        for name in ("numpy", "onnxruntime")
    ]
    title = (
        f"\ndeployment ({point['task']}/{point['method']}, hidden {point['hidden']}, one core, "
        "one observation per call; the 50 Hz budget is 20,000 us):\n"
    )
    return title + format_table(["runtime", "p50 us", "p99 us", "max us"], rows)


def grid_report(section: dict[str, Any]) -> str:
    """The grid-vs-single rows: each program's seed-steps/s, the sweeps' rates and ratio."""
    rows = []
    for task, numbers in section.items():
        for mode, points in numbers["programs"].items():
            for point in points:
                rows.append(
                    [
                        task,
                        mode,
                        "+".join(point["methods"]),
                        point.get("runs"),
                        point.get("compile_s"),
                        point.get("seed_steps_per_s"),
                    ]
                )
        rows.append(
            [
                task,
                "grid sweep",
                "all",
                "",
                numbers["grid_compile_s"],
                numbers["grid_seed_steps_per_s"],
            ]
        )
        rows.append([task, "single sweep", "all", "", "", numbers["single_seed_steps_per_s"]])
        for dtype, other in numbers.get("by_dtype", {}).items():
            rate, compile_s = other["grid_seed_steps_per_s"], other["grid_compile_s"]
            rows.append([task, f"grid-{dtype} sweep", "all", "", compile_s, rate])
    lines = [
        "\ngrid vs one method at a time:",
        format_table(["task", "mode", "program", "runs", "compile s", "seed-steps/s"], rows),
    ]
    for task, numbers in section.items():
        speedup = numbers["grid_speedup"]
        lines.append(f"{task}: grid_speedup {speedup:.2f}x" if speedup else f"{task}: failed")
        for dtype, other in numbers.get("by_dtype", {}).items():
            ratio = other["grid_speedup"]
            shown = f"{ratio:.2f}x" if ratio else "failed"
            lines.append(f"{task}: grid in {dtype} against float32 one at a time: {shown}")
        if "panel_hours" in numbers:
            lines.append(
                f"{task}: Figure-4 panel at the grid's rate: {numbers['panel_hours']:.1f} h"
            )
    return "\n".join(lines)


def paper_budget_hours(point: dict[str, Any], methods: int) -> float | None:
    """Hours for ``methods`` runs of the task's paper budget at a training point's rate."""
    from autosafe_jax.config import paper_config

    if "error" in point:
        return None
    total = paper_config(point["task"]).total_steps * point["seeds"]
    return methods * total / point["seed_steps_per_s"] / 3600.0


def quadruped_report(section: dict[str, Any], flops: float | None, peak: dict | None) -> str:
    """The quadruped's env-step table, training table and paper-budget estimate."""
    from autosafe_jax.config import paper_config

    rows = [
        [p["batch"], p.get("compile_s"), p.get("env_steps_per_s", "error")]
        for p in section["env_step"]
    ]
    lines = [
        "\nquadruped step alone (one 20-ms policy step: 4 x (controller QP + 2 MJX substeps), "
        "1 device):",
        format_table(["environments", "compile s", "env-steps/s"], rows),
        f"\nquadruped training loop (chunk {section['train'][0].get('chunk_steps')} steps):",
        format_table(TRAIN_HEADERS, train_rows(section["train"], flops, peak)),
    ]
    for p in section["train"]:
        if p.get("eval_share") is not None:
            episodes = p.get("eval_episodes", paper_config(p["task"]).eval_episodes)
            lines.append(
                f"{p['seeds']} seed(s): the closing evaluation ({episodes} "
                f"episodes) takes {100 * p['eval_share']:.0f}% of a chunk"
            )
        hours = paper_budget_hours(p, 1)
        if hours is not None:
            lines.append(
                f"{p['seeds']} seed(s) x {paper_config(p['task']).total_steps:.0e} steps (the "
                f"paper's budget per seed): {hours:.1f} h per method, {7 * hours:.1f} h for the 7 "
                "paper methods"
            )
    return "\n".join(lines)


def reset_report(point: dict[str, Any]) -> str:
    """The ``reset`` section's line: the quadruped's segment rate both ways and the ratio."""
    if "speedup" not in point:
        return f"\nquadruped reset comparison failed: {point.get('error')}"
    rates = point["seed_steps_per_s"]
    return (
        f"\nquadruped training segment, {point['seeds']} seed(s): {rates['shipped']:.0f} "
        f"seed-steps/s resetting only where an episode ended, {rates['every_step']:.0f} "
        f"resetting every seed on every step ({point['speedup']:.2f}x)"
    )


def build_parser() -> argparse.ArgumentParser:
    """The CLI."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_point_options(parser)
    add_section_options(parser)
    return parser


def add_point_options(parser: argparse.ArgumentParser) -> None:
    """The options that size the timed training points."""
    parser.add_argument("--quick", action="store_true", help="tiny sizes for a smoke test")
    parser.add_argument(
        "--seeds", default="1,5", help="headline seed counts on cart-pole (default 1,5)"
    )
    parser.add_argument(
        "--chunk-steps", type=int, default=2000, help="env steps per timed chunk (default 2000)"
    )
    parser.add_argument(
        "--warm-chunks", type=int, default=1, help="untimed chunks after compile (default 1)"
    )
    parser.add_argument(
        "--timed-chunks", type=int, default=2, help="timed chunks; the median counts (default 2)"
    )
    parser.add_argument(
        "--scale-seeds", default="1,2,5,10", help="seed counts of the scaling table"
    )
    parser.add_argument(
        "--scale-buffers",
        default=None,
        help="buffer sizes of the scaling table (default: every registered task's paper size; "
        "with --scale-task, that task's)",
    )
    parser.add_argument(
        "--scale-task",
        default=None,
        help="task of the scaling table (default cartpole), e.g. quadrotor: how the runs of one "
        "program share the cores at the sizes the panels train",
    )
    parser.add_argument(
        "--scale-dtypes",
        default="float32",
        help="the hidden layers' product dtypes of the scaling table, each measured at every "
        f"point ({', '.join(MATMUL_DTYPES)}; default float32)",
    )
    parser.add_argument(
        "--tasks", default=None, help="tasks for compile time (default: every registered task)"
    )
    parser.add_argument("--method", default="autosafe", help="method trained (default autosafe)")
    parser.add_argument(
        "--quadruped-chunk-steps",
        type=int,
        default=10_000,
        help="env steps per timed quadruped chunk (default 10000, the sweep's)",
    )
    parser.add_argument(
        "--env-steps", type=int, default=1000, help="steps per timed env-step scan (default 1000)"
    )
    parser.add_argument(
        "--devices", type=int, default=2, help="host devices for multi-seed points (default 2)"
    )


def add_grid_options(parser: argparse.ArgumentParser) -> None:
    """The grid-vs-single section's options: its tasks, methods, seeds and product dtypes."""
    parser.add_argument(
        "--grid-tasks", default="cartpole,quadrotor", help="tasks of the grid-vs-single section"
    )
    parser.add_argument(
        "--grid-methods", default=PAPER_METHODS, help="methods of the grid-vs-single section"
    )
    parser.add_argument(
        "--grid-seeds", type=int, default=5, help="seeds per method in the grid section"
    )
    parser.add_argument(
        "--grid-dtypes",
        default="float32",
        help="products of the grid section's grid sweeps (default float32; float32,bfloat16 "
        "also times the grid in bfloat16 against the same float32 one-at-a-time sweep)",
    )


def add_section_options(parser: argparse.ArgumentParser) -> None:
    """The options of the flops, peak and grid sections, the output and the selection."""
    parser.add_argument("--matmul-reps", type=int, default=2000, help="matmuls per timed peak call")
    parser.add_argument(
        "--update-reps", type=int, default=500, help="updates in the update-only timing"
    )
    parser.add_argument(
        "--chain-reps", type=int, default=100, help="steps per timed layer-chain call (peak)"
    )
    parser.add_argument(
        "--chain-runs", default="1,3,8", help="layer-chain runs per device (peak; default 1,3,8)"
    )
    parser.add_argument(
        "--profile-reps", type=int, default=200, help="updates in the per-op profile"
    )
    parser.add_argument(
        "--only", default=",".join(SECTIONS), help=f"comma-separated sections: {','.join(SECTIONS)}"
    )
    parser.add_argument(
        "--out",
        default=None,
        help="JSON output (default docs/bench/bench.json; --quick: runs/bench-quick.json)",
    )
    add_grid_options(parser)
    parser.add_argument(
        "--precision-tasks",
        default="cartpole,quadrotor",
        help="tasks of the float32-vs-bfloat16 section (default cartpole,quadrotor)",
    )
    parser.add_argument(
        "--precision-seeds",
        type=int,
        default=2,
        help="seeds of the precision section's programs (default 2: one per core, as the "
        "panels' groups)",
    )
    parser.add_argument(
        "--side-tasks",
        default="quadruped,quadrotor",
        help="tasks of the side-by-side section (default quadruped,quadrotor)",
    )
    parser.add_argument(
        "--side-chunk-steps",
        type=int,
        default=1000,
        help="steps per chunk in the side-by-side section (default 1000)",
    )
    parser.add_argument(
        "--latency-calls", type=int, default=20_000, help="timed calls per runtime (deploy)"
    )
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)


def apply_quick(args: argparse.Namespace) -> None:
    """Shrink every size for a smoke run (a few hundred steps in all)."""
    args.seeds, args.scale_seeds, args.scale_buffers = "1,2", "1,2", "1000"
    args.chunk_steps, args.warm_chunks, args.timed_chunks = 100, 1, 1
    args.tasks = args.tasks or "cartpole"
    args.matmul_reps, args.update_reps = 20, 10
    args.chain_reps, args.chain_runs, args.profile_reps = 2, "1,2", 5
    args.quadruped_chunk_steps, args.env_steps = 100, 20
    args.grid_tasks, args.grid_methods, args.grid_seeds = "cartpole", "autosafe,sac", 2
    args.precision_tasks = "cartpole"
    args.latency_calls = 200


def scale_dtypes(args: argparse.Namespace) -> list[str]:
    """The scaling table's product dtypes, ``--scale-dtypes`` split at commas."""
    return [d for d in args.scale_dtypes.split(",") if d]


def dtype_options(dtype: str) -> dict[str, str]:
    """A training point's spec entries for ``dtype``: none for float32, the default, so such
    a point is the one the headline and task sections measure (and is measured once)."""
    return {} if dtype == "float32" else {"matmul_dtype": dtype}


def scaling_setup(args: argparse.Namespace, tasks: list[str]) -> tuple[str, list[int]]:
    """The scaling table's task (``--scale-task``, checked; default cartpole) and buffer sizes
    (``--scale-buffers``, else the paper sizes of that task or of ``tasks``); an unknown
    ``--scale-dtypes`` entry is refused here too."""
    scale_task = args.scale_task or "cartpole"
    if scale_task not in (known := registered_tasks()):
        valid = ", ".join(known)
        raise SystemExit(f"error: --scale-task {scale_task!r} is not a task; valid: {valid}")
    bad = sorted(set(scale_dtypes(args)) - set(MATMUL_DTYPES))
    if bad:
        valid = ", ".join(MATMUL_DTYPES)
        raise SystemExit(f"error: --scale-dtypes {','.join(bad)!r} is not a dtype; valid: {valid}")
    if args.scale_buffers:
        return scale_task, parse_ints(args.scale_buffers)
    return scale_task, default_buffers([scale_task] if args.scale_task else tasks)


def run_sections(args: argparse.Namespace) -> dict[str, Any]:
    """Measure every requested section; returns the JSON-able result."""
    sections = [s for s in args.only.split(",") if s]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise SystemExit(f"error: unknown section(s) {unknown}; valid: {', '.join(SECTIONS)}")
    tasks = args.tasks.split(",") if args.tasks else registered_tasks()
    scaling = scaling_setup(args, tasks)  # a bad --scale-task fails before anything is measured
    grid_modes(args.grid_dtypes)  # so does a bad --grid-dtypes
    result: dict[str, Any] = {"meta": machine_meta(args)}
    result.update(update_sections(args, sections))
    result.update(training_sections(args, sections, tasks, scaling))
    result.update(program_sections(args, sections))
    return result


def training_sections(
    args: argparse.Namespace,
    sections: list[str],
    tasks: list[str],
    scaling: tuple[str, list[int]],
) -> dict[str, Any]:
    """The sections made of training points (``train_point`` in a worker, each point measured
    once however many sections ask for it): ``headline``, ``scaling`` (its task and buffers:
    ``scaling``, from ``scaling_setup``), ``tasks`` (``tasks``) and ``quadruped``."""
    scale_task, buffers = scaling
    base = dict(
        kind="train",
        task="cartpole",
        method=args.method,
        chunk_steps=args.chunk_steps,
        warm_chunks=args.warm_chunks,
        timed_chunks=args.timed_chunks,
    )
    cache: dict[str, dict] = {}

    def train(
        seeds: int, buffer: int | None, task: str = "cartpole", **extra: Any
    ) -> dict[str, Any]:
        spec = dict(base, task=task, seeds=seeds, buffer_size=buffer, **extra)
        tag = json.dumps(spec, sort_keys=True)
        if tag not in cache:
            log(f"training point: task={task} seeds={seeds} buffer={buffer or 'paper'}")
            cache[tag] = measure(spec, args.devices)
        return cache[tag]

    out: dict[str, Any] = {}
    cartpole_buffer = 1000 if args.quick else None
    if "headline" in sections:
        out["headline"] = [train(s, cartpole_buffer) for s in parse_ints(args.seeds)]
    if "scaling" in sections:
        seeds = parse_ints(args.scale_seeds)
        out["scaling"] = [
            train(s, b, scale_task, **dtype_options(d))
            for d in scale_dtypes(args)
            for b in buffers
            for s in seeds
        ]
    if "tasks" in sections:
        out["tasks"] = [train(1, 1000 if args.quick else None, task) for task in tasks]
    if "quadruped" in sections:
        out["quadruped"] = quadruped_section(args, train)
    return out


def program_sections(args: argparse.Namespace, sections: list[str]) -> dict[str, Any]:
    """The sections with programs or workers of their own: ``reset``, ``grid`` (with the issue
    keys of its cart-pole comparison at the top level), ``precision``, ``side-by-side`` and
    ``deploy``."""
    out: dict[str, Any] = {}
    if "reset" in sections:
        out["reset"] = reset_section(args)
    if "grid" in sections:
        out["grid"] = grid_section(args)
        cartpole = out["grid"].get("cartpole", {})
        for key in ("grid_seed_steps_per_s", "single_seed_steps_per_s", "grid_speedup"):
            out[key] = cartpole.get(key)
    if "precision" in sections:
        out["precision"] = precision_section(args)
    if "side-by-side" in sections:
        out["side-by-side"] = side_by_side_section(args)
    if "deploy" in sections:
        log("deployment: per-action latency of the exported policy on one core")
        spec = dict(kind="latency", task="cartpole", method="autosafe", calls=args.latency_calls)
        out["deploy"] = measure(spec, 1)
    return out


def update_sections(args: argparse.Namespace, sections: list[str]) -> dict[str, Any]:
    """The sections about one update: ``flops``, ``peak`` (single products and the layer
    chain) and ``profile`` (per-op profile, with the two cuts tried timed beside it)."""
    out: dict[str, Any] = {}
    if "flops" in sections:
        log("FLOPs of one update (XLA cost analysis)")
        spec = dict(kind="flops", task="cartpole", method=args.method)
        spec.update(update_reps=args.update_reps, methods=args.grid_methods.split(","))
        spec.update(count_tasks=args.grid_tasks.split(","))
        out["flops"] = measure(spec, 1)
    if "peak" in sections:
        log("matmul peak at the update's shapes")
        spec = dict(kind="peak", matmul_reps=args.matmul_reps, chain_reps=args.chain_reps)
        out["peak"] = measure(dict(spec, chain_runs=parse_ints(args.chain_runs)), args.devices)
    if "profile" in sections:
        log("per-op profile of one update")
        spec = dict(kind="profile", task="cartpole", method=args.method)
        out["profile"] = measure(dict(spec, update_reps=args.profile_reps), 1)
        log(format_profile(out["profile"]))
        log("two cuts tried against the shipped update, side by side")
        spec = dict(spec, kind="alternatives", update_reps=args.profile_reps)
        out["profile"]["alternatives"] = measure(spec, 1)
    return out


def quadruped_section(args: argparse.Namespace, train: Callable[..., dict]) -> dict[str, Any]:
    """The quadruped's step alone for 1 and ``--seeds`` environments, and its training loop for
    as many seeds, with the evaluation timed apart (``train``: ``run_sections``' point cache)."""
    counts = sorted({1, max(parse_ints(args.seeds))})
    steps = dict(kind="env_step", task="quadruped", steps=args.env_steps)
    log("quadruped step alone")
    chunk = dict(chunk_steps=args.quadruped_chunk_steps, split_eval=True)
    if args.quick:
        chunk.update(eval_episodes=1, episode_length=50)
    return {
        "env_step": [measure(dict(steps, batch=b), 1) for b in counts],
        "train": [train(s, 1000 if args.quick else None, "quadruped", **chunk) for s in counts],
    }


def reset_section(args: argparse.Namespace) -> dict[str, Any]:
    """The quadruped's training segment, one seed per device, resetting only where an
    episode ended (shipped) and every seed on every step, side by side (``reset_point``)."""
    log("quadruped training segment: resets only where an episode ended, and every step")
    spec = dict(kind="reset", task="quadruped", seeds=args.devices, rounds=3)
    if args.quick:
        spec.update(overrides=dict(episode_length=20, buffer_size=1000), rounds=1)
    return measure(spec, args.devices)


# The layouts of the side-by-side section: two runs as one program over both host devices, or
# as two one-device processes at once, each pinned to its own core or both free to use all.
SIDE_BY_SIDE_LAYOUTS = ("one program, 2 devices", "two processes, pinned", "two processes, free")


def side_by_side_section(args: argparse.Namespace) -> dict[str, Any]:
    """Per ``--side-tasks`` task, two AutoSafe runs in each of ``SIDE_BY_SIDE_LAYOUTS``: the
    seed-steps/s of each layout (a pair of processes: the sum of theirs, timed over the same
    chunks, ``wait_for_partners``) and each layout's ratio to the one program; nothing with
    fewer than two cores."""
    import tempfile
    from concurrent.futures import ThreadPoolExecutor

    from autosafe_jax.host import split_cpus

    shares = split_cpus(2)
    if shares is None:
        log("side-by-side: left out, this process has fewer than two CPU cores")
        return {}
    out: dict[str, Any] = {}
    for task in args.side_tasks.split(","):
        spec = dict(kind="train", task=task, method=args.method, chunk_steps=args.side_chunk_steps)
        spec.update(warm_chunks=1, timed_chunks=args.timed_chunks, eval_episodes=1)
        spec.update(episode_length=50)
        if args.quick:
            spec.update(chunk_steps=100, timed_chunks=1, buffer_size=1000)
        log(f"{task}: {SIDE_BY_SIDE_LAYOUTS[0]}")
        points = {SIDE_BY_SIDE_LAYOUTS[0]: [measure(dict(spec, seeds=2), 2)]}
        for layout, cpus in zip(SIDE_BY_SIDE_LAYOUTS[1:], (shares, [None, None]), strict=True):
            log(f"{task}: {layout}")
            with tempfile.TemporaryDirectory() as barrier, ThreadPoolExecutor(2) as pool:
                pair = [dict(spec, seeds=1, cpus=c, barrier=barrier, parties=2) for c in cpus]
                points[layout] = list(pool.map(lambda one: measure(one, 1), pair))
        rates = {k: sum(p.get("seed_steps_per_s") or 0.0 for p in v) for k, v in points.items()}
        one = rates[SIDE_BY_SIDE_LAYOUTS[0]]
        ratios = {k: r / one if one else None for k, r in rates.items()}
        log(f"{task}: " + ", ".join(f"{k} {r:.0f} seed-steps/s" for k, r in rates.items()))
        out[task] = {"points": points, "seed_steps_per_s": rates, "against_one_program": ratios}
    return out


def alternated(sweeps: dict[str, list[list[str]]]) -> list[tuple[str, list[str]]]:
    """(mode, program) pairs taking the sweeps' programs in turn (grid, single, grid, ...,
    then the longer sweep's rest), so that a machine that slows down during the run slows
    both sweeps alike instead of the one measured last."""
    queues = [(mode, list(programs)) for mode, programs in sweeps.items()]
    order: list[tuple[str, list[str]]] = []
    while any(programs for _, programs in queues):
        order += [(mode, programs.pop(0)) for mode, programs in queues if programs]
    return order


def grid_modes(dtypes: str) -> dict[str, str]:
    """The grid section's sweeps and their products: ``grid`` and ``single`` in float32, and
    ``grid-<dtype>`` for each other dtype of the comma-separated ``dtypes``, e.g.
    ``{"grid": "float32", "single": "float32", "grid-bfloat16": "bfloat16"}``."""
    from autosafe_jax.config import MATMUL_DTYPES

    names = [d for d in dtypes.split(",") if d]
    bad = [d for d in names if d not in MATMUL_DTYPES]
    if bad or "float32" not in names:
        raise SystemExit(
            f"error: --grid-dtypes {dtypes!r}: expected float32 and any of "
            f"{', '.join(MATMUL_DTYPES)}, comma-separated"
        )
    extra = {f"grid-{d}": d for d in names if d != "float32"}
    return {"grid": "float32", "single": "float32", **extra}


def grid_section(args: argparse.Namespace) -> dict[str, Any]:
    """Per task, the same sweep (``--grid-methods`` x ``--grid-seeds``) as the grid's programs
    and one method at a time, side by side in this run, their programs measured in turn
    (``alternated``); for the quadrotor also the hours its Figure-4 panel takes at the grid's
    rate."""
    methods = args.grid_methods.split(",")
    modes = grid_modes(args.grid_dtypes)
    out: dict[str, Any] = {}
    for task in args.grid_tasks.split(","):
        points: dict[str, list[dict[str, Any]]] = {mode: [] for mode in modes}
        sweeps = {
            mode: sweep_programs(task, methods, mode != "single", args.grid_seeds, args.devices)
            for mode in points
        }
        for mode, program in alternated(sweeps):
            log(f"{mode} program {task}/{'+'.join(program)}")
            spec = dict(
                kind="program",
                task=task,
                methods=program,
                seeds=args.grid_seeds,
                chunk_steps=args.chunk_steps,
                warm_chunks=args.warm_chunks,
                timed_chunks=1 if args.quick else args.timed_chunks,
                buffer_size=1000 if args.quick else None,
                matmul_dtype=modes[mode],
            )
            points[mode].append(measure(spec, args.devices))
        out[task] = grid_comparison(points)
        if task == "quadrotor" and out[task]["grid_seed_steps_per_s"]:
            rate = out[task]["grid_seed_steps_per_s"]
            out[task]["panel_hours"] = QUADROTOR_PANEL_SEED_STEPS / rate / 3600
    return out


def update_matmul_flops(task: str, method: str) -> float:
    """``analytic_update_flops`` of ``task``/``method`` at its paper sizes."""
    from autosafe_jax.config import paper_config
    from autosafe_jax.methods import method_of
    from autosafe_jax.tasks import make_env

    config = paper_config(task, method)
    env = make_env(config)
    obs = int(env.observation_size) + method_of(config).obs_extra
    act = int(env.action_size)
    return analytic_update_flops(obs, act, config.hidden, config.batch_size)


def precision_section(args: argparse.Namespace) -> dict[str, Any]:
    """Per task, one program of ``--method`` x ``--precision-seeds`` with float32 and with
    bfloat16 products side by side in this run, their ratio and the loop's matmul GFLOP/s
    (seed-steps/s x the update's analytic FLOPs), and the layer chain in both dtypes."""
    out: dict[str, Any] = {"tasks": {}}
    for task in args.precision_tasks.split(","):
        flops = update_matmul_flops(task, args.method)
        points = {}
        for dtype in MATMUL_DTYPES:
            log(f"precision: {task}/{args.method} x {args.precision_seeds} with {dtype} products")
            spec = dict(
                kind="program",
                task=task,
                methods=[args.method],
                seeds=args.precision_seeds,
                chunk_steps=args.chunk_steps,
                warm_chunks=args.warm_chunks,
                timed_chunks=args.timed_chunks,
                buffer_size=1000 if args.quick else None,
                matmul_dtype=dtype,
            )
            point = measure(spec, args.devices)
            rate = point.get("seed_steps_per_s")
            points[dtype] = {**point, "loop_gflops": rate * flops / 1e9 if rate else None}
        rates = [points[d].get("seed_steps_per_s") for d in MATMUL_DTYPES]
        speedup = rates[1] / rates[0] if all(rates) else None
        out["tasks"][task] = {**points, "update_matmul_flops": flops, "speedup": speedup}
    log("precision: the layer chain in both dtypes")
    spec = dict(kind="chain", chain_reps=args.chain_reps, dtypes=list(MATMUL_DTYPES))
    out["chain_gflops"] = measure(spec, args.devices).get("chain_gflops")
    return out


def precision_report(section: dict[str, Any]) -> str:
    """The precision rows: seed-steps/s and loop GFLOP/s per dtype, the ratio, the chain."""
    rows = []
    for task, numbers in section["tasks"].items():
        for dtype in MATMUL_DTYPES:
            point = numbers[dtype]
            rows.append(
                [task, dtype, point.get("seeds"), point.get("compile_s")]
                + [point.get("seed_steps_per_s"), point.get("loop_gflops")]
            )
        rows.append([task, "bfloat16 / float32", "", "", numbers["speedup"], ""])
    headers = ["task", "products", "seeds", "compile s", "seed-steps/s", "loop GFLOP/s"]
    chain = section.get("chain_gflops") or {}
    tail = ", ".join(f"{d} {r:.1f}" for d, r in chain.items())
    return "\nprecision:\n" + format_table(headers, rows) + f"\nlayer chain GFLOP/s: {tail}"


def machine_meta(args: argparse.Namespace) -> dict[str, Any]:
    """Where and how the numbers were taken: the CPU's model, its matrix instruction sets
    (``host.matrix_flags``: the same model name has come with and without AMX) and kind."""
    from autosafe_jax.host import cpu_matrix_flags, cpu_model, host_fingerprint

    return {
        "when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "cpu": cpu_model(),
        "cpu_flags": cpu_matrix_flags(),
        "host_fingerprint": host_fingerprint(),
        "cores": os.cpu_count(),
        "load_avg_at_start": os.getloadavg(),
        "python": platform.python_version(),
        "args": {k: v for k, v in vars(args).items() if k != "worker"},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def merged(result: dict[str, Any], out: Path, args: argparse.Namespace) -> dict[str, Any]:
    """``result`` to write to ``out``: with ``--only`` some sections, the file's other sections
    are kept and ``meta["measured"][section]`` says when and how each new one was taken."""
    if args.only == ",".join(SECTIONS) or not out.exists():
        return result
    previous = json.loads(out.read_text())
    meta = dict(previous.get("meta", {}))
    measured = dict(meta.get("measured", {}))
    measured.update({k: result["meta"] for k in result if k != "meta"})
    return {**previous, **result, "meta": {**meta, "measured": measured}}


def main(argv: list[str] | None = None) -> None:
    """Entry point: a worker (``--worker``) or the sections asked for, printed and written."""
    args = build_parser().parse_args(argv)
    if args.worker:
        run_worker(json.loads(args.worker))
        return
    if args.quick:
        apply_quick(args)
    out = Path(args.out or ("runs/bench-quick.json" if args.quick else "docs/bench/bench.json"))
    result = run_sections(args)
    from autosafe_jax.runner import write_atomic

    write_atomic(out, json.dumps(merged(result, out, args), indent=2) + "\n")
    print(report(result))
    log(f"wrote {out}")


if __name__ == "__main__":
    main()
