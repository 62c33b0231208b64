"""The grid program on one GPU: seed-steps/s of the paper's sweep on cart-pole and quadrotor.

    make bench-gpu                                     # one GPU -> docs/bench/gpu.json
    python -m experiments.bench_gpu --out gpu.json     # the same, written elsewhere
    JAX_PLATFORMS=cpu python -m experiments.bench_gpu --smoke  # tiny sizes, on the CPU

For each task (``--tasks``) and each seed count per method (``--seeds``: the paper's 5, and a
wider 20, since a GPU wants width), the methods (``--methods``, the paper's seven) are laid
out as the sweep's grid would lay them out on one device with no cap on runs per program
(``grid.group_runs``: every method with the same ``methods.grid_key`` in one program;
SAC-Lagrangian, with its cost critic, forms a program of its own). Each program is compiled
and timed in a fresh process by ``experiments.bench``'s worker (``program_point``: compile
time, ``--warm-chunks`` untimed and ``--timed-chunks`` timed whole chunks of ``--chunk-steps``
env steps, each ending with its 5-episode evaluation). A grid's rate is the sweep's: all its
seed-steps over all its programs' timed chunk seconds, compile excluded. The quadrotor's
Figure-4 panel (3.5e7 seed-steps) is projected in hours at the 5-seed grid's rate.

Runs on the GPU image's own jax (0.11 with the CUDA plugin) without brax or mujoco: the ODE
tasks need neither. A global time guard (``--budget-s``) bounds the whole run: a program that
would outlast it is stopped, the ones after it are skipped, and the JSON (written after every
program) says what was measured. The parent process plans on the CPU and never opens the GPU,
so each worker has the whole device.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from experiments.bench import (
    PAPER_METHODS,
    QUADROTOR_PANEL_SEED_STEPS,
    format_table,
    log,
    sweep_rate,
    worker_output,
    xla_flags,
)

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = "docs/bench/gpu.json"
SMOKE_OUT = "runs/bench-gpu-smoke.json"
MIN_POINT_S = 20.0  # a program is not started with less of the budget left than this


# The sizes: the full run's (GPU) and the smoke run's (CPU test); an option given wins.
FULL = dict(
    methods=PAPER_METHODS,
    seeds="5,20",
    chunk_steps=2000,
    warm_chunks=1,
    timed_chunks=2,
    buffer_size=None,
)
SMOKE = dict(
    methods="autosafe,sac",
    seeds="2",
    chunk_steps=100,
    warm_chunks=1,
    timed_chunks=1,
    buffer_size=1000,
)


def build_parser() -> argparse.ArgumentParser:
    """The CLI."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench_gpu",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (a CPU test)")
    parser.add_argument("--tasks", default="quadrotor,cartpole", help="tasks, in order")
    sizes = {
        "--methods": "methods of the grid",
        "--seeds": "seed counts per method, in order",
        "--chunk-steps": "env steps per chunk",
        "--warm-chunks": "untimed chunks per program",
        "--timed-chunks": "timed chunks per program",
        "--buffer-size": "replay capacity per run",
    }
    for option, text in sizes.items():
        name = option[2:].replace("-", "_")
        kind = str if name in ("methods", "seeds") else int
        shown = "the paper's" if name == "buffer_size" else FULL[name]
        help_text = f"{text} (default {shown}; --smoke: {SMOKE[name]})"
        parser.add_argument(option, type=kind, default=argparse.SUPPRESS, help=help_text)
    parser.add_argument(
        "--budget-s", type=float, default=400.0, help="wall-clock guard for all programs (s)"
    )
    parser.add_argument("--out", default=None, help=f"JSON output (default {DEFAULT_OUT})")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    return parser


def apply_sizes(args: argparse.Namespace) -> None:
    """Fill every size the command line did not give from ``SMOKE`` (``--smoke``) or ``FULL``;
    ``--smoke`` also writes to ``SMOKE_OUT`` by default."""
    for name, value in (SMOKE if args.smoke else FULL).items():
        if not hasattr(args, name):
            setattr(args, name, value)
    if args.smoke:
        args.out = args.out or SMOKE_OUT


def device_info() -> dict[str, Any]:
    """The default backend's devices and the jax / jaxlib versions (run in a worker)."""
    import jax
    import jaxlib

    devices = jax.devices()
    return {
        "platform": jax.default_backend(),
        "device": devices[0].device_kind,
        "device_count": len(devices),
        "jax_version": jax.__version__,
        "jaxlib_version": jaxlib.__version__,
    }


def device_memory() -> dict[str, int]:
    """The first device's allocator figures (bytes; empty where the backend keeps none)."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    names = ("peak_bytes_in_use", "bytes_in_use", "bytes_limit")
    return {name: int(stats[name]) for name in names if name in stats}


def program_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """``experiments.bench.program_point`` (compile and time one program) plus the device
    memory it took."""
    from experiments.bench import program_point

    return {**program_point(spec), "device_memory": device_memory()}


WORKERS = {"device": lambda spec: device_info(), "program": program_worker}


def worker_env() -> dict[str, str]:
    """The workers' environment: the caller's, one host device (a CPU run then has one
    device like one GPU), and 90% of the GPU's memory for the worker's allocator."""
    env = dict(os.environ, XLA_FLAGS=xla_flags(1))
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.90")
    return env


def worker_cmd(spec: dict[str, Any]) -> list[str]:
    """The command line of a worker process for ``spec`` (``WORKERS[spec["kind"]]``)."""
    return [sys.executable, "-m", "experiments.bench_gpu", "--worker", json.dumps(spec)]


def run_worker(cmd: list[str], env: dict[str, str], timeout: float) -> dict[str, Any]:
    """Run ``cmd`` (a worker printing one JSON line last on stdout) for at most ``timeout``
    seconds; returns its JSON, or ``{"error": ...}`` when it failed or ran out of time."""
    data, error = worker_output(cmd, env, max(timeout, 1.0))
    return {"error": error} if error else data


def plan_programs(task: str, methods: list[str], seeds: int) -> list[list[str]]:
    """The programs of a fresh sweep of ``methods`` x ``seeds`` on one device with no cap on
    runs per program (``grid.group_runs``), as lists of method names."""
    from autosafe_jax.config import paper_config
    from autosafe_jax.grid import group_runs

    configs = [paper_config(task, m, seeds=seeds) for m in methods]
    nowhere = [ROOT / "runs" / "nonexistent" / m for m in methods]
    groups = group_runs(configs, nowhere, devices=1, per_device=seeds * len(methods))
    return [[methods[i] for i in group] for group in groups]


def plan_on_cpu() -> None:
    """Keep this process off the accelerator (it only traces shapes, ``plan_programs``), so
    each worker has the whole device; the workers' environment is not changed."""
    import jax

    jax.config.update("jax_platforms", "cpu")


def program_spec(args: argparse.Namespace, task: str, methods: list[str], seeds: int) -> dict:
    """The ``experiments.bench`` worker spec of one program."""
    return dict(
        kind="program",
        task=task,
        methods=methods,
        seeds=seeds,
        chunk_steps=args.chunk_steps,
        warm_chunks=args.warm_chunks,
        timed_chunks=args.timed_chunks,
        buffer_size=args.buffer_size,
    )


def grid_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """A grid's rate (``bench.sweep_rate``), runs and compile seconds; the rate is None unless
    every program was measured."""
    done = [r for r in rows if "error" not in r]
    return {
        "runs": sum(r.get("runs", 0) for r in done),
        "compile_s": sum(r["compile_s"] for r in done),
        "complete": len(done) == len(rows),
        "seed_steps_per_s": sweep_rate(rows) if rows else None,
    }


def measure_grid(
    args: argparse.Namespace, task: str, seeds: int, deadline: float, grid: dict, save: Any
) -> None:
    """Compile and time every program of ``task``'s grid at ``seeds`` per method into ``grid``
    (``programs`` rows and ``grid_summary``), each in a worker stopped at ``deadline``
    (``time.monotonic``); ``save()`` after each program."""
    methods = [m for m in args.methods.split(",") if m]
    for program in plan_programs(task, methods, seeds):
        spec = program_spec(args, task, program, seeds)
        left = deadline - time.monotonic()
        if left < MIN_POINT_S:
            row = {**spec, "error": f"skipped: {left:.0f} s of the time budget left"}
        else:
            log(f"{task} x {seeds} seeds: program {'+'.join(program)} ({left:.0f} s left)")
            row = {**spec, **run_worker(worker_cmd(spec), worker_env(), left)}
        grid["programs"].append(row)
        grid.update(grid_summary(grid["programs"]))
        save()


def headline(result: dict[str, Any], panel_seeds: int) -> dict[str, Any]:
    """The top-level figures: the device and jax version, each task's grid rate at
    ``panel_seeds`` per method (and at every seed count measured), its compile seconds, and
    the quadrotor panel's hours at that rate."""
    meta = result["meta"]
    out: dict[str, Any] = {
        "device": meta.get("device"),
        "jax_version": meta.get("jax_version"),
        "panel_seeds": panel_seeds,
        "quadrotor_panel_seed_steps": QUADROTOR_PANEL_SEED_STEPS,
    }
    for task, grids in result["grids"].items():
        grid = grids.get(str(panel_seeds), {})
        out[f"{task}_grid_seed_steps_per_s"] = grid.get("seed_steps_per_s")
        out[f"{task}_grid_compile_s"] = grid.get("compile_s")
        by_seeds = {seeds: g.get("seed_steps_per_s") for seeds, g in grids.items()}
        out[f"{task}_grid_seed_steps_per_s_by_seeds"] = by_seeds
    rate = out.get("quadrotor_grid_seed_steps_per_s")
    out["quadrotor_panel_hours"] = QUADROTOR_PANEL_SEED_STEPS / rate / 3600 if rate else None
    return out


def write_json(path: Path, result: dict[str, Any]) -> None:
    """Write ``result`` to ``path`` atomically (a temporary file renamed over it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, path)


def meta(args: argparse.Namespace, device: dict[str, Any]) -> dict[str, Any]:
    """Where and how the figures were taken."""
    return {
        "when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "python": platform.python_version(),
        "cores": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "args": {k: v for k, v in vars(args).items() if k != "worker"},
        **device,
    }


def report(result: dict[str, Any]) -> str:
    """The table printed at the end: every program, every grid's rate, the panel's hours."""
    m = result["meta"]
    rows = []
    for task, grids in result["grids"].items():
        for seeds, grid in grids.items():
            for p in grid["programs"]:
                rate = p.get("seed_steps_per_s", p.get("error"))
                rows.append(
                    [task, seeds, "+".join(p["methods"]), p.get("runs"), p.get("compile_s"), rate]
                )
            rows.append(
                [task, seeds, "grid", grid["runs"], grid["compile_s"], grid["seed_steps_per_s"]]
            )
    hours = result.get("quadrotor_panel_hours")
    lines = [
        f"grid on {m.get('device')} ({m.get('platform')}, jax {m.get('jax_version')}), "
        f"{result['elapsed_s']:.0f} s, complete: {result['complete']}",
        format_table(["task", "seeds", "program", "runs", "compile s", "seed-steps/s"], rows),
        f"quadrotor Figure-4 panel (3.5e7 seed-steps) at the {result['panel_seeds']}-seed "
        "grid's rate: " + (f"{hours:.2f} h" if hours else "not measured"),
    ]
    return "\n".join(lines)


def check_device(args: argparse.Namespace, device: dict[str, Any]) -> None:
    """Refuse to write a figure that is not a GPU's to the GPU file (``DEFAULT_OUT``)."""
    if "error" in device:
        raise SystemExit(f"error: jax could not start ({device['error']})")
    if device["platform"] != "gpu" and not args.smoke and args.out is None:
        raise SystemExit(
            f"error: jax's default backend here is {device['platform']!r}, not a GPU; "
            f"{DEFAULT_OUT} holds GPU figures: use --smoke, or --out to write elsewhere"
        )


def run_all(args: argparse.Namespace, out: Path, device: dict[str, Any]) -> dict[str, Any]:
    """Measure every (task, seeds) grid within ``--budget-s`` (``device``: ``device_info``);
    the JSON is rewritten after every program so an interrupted run keeps what it measured."""
    start = time.monotonic()
    deadline = start + args.budget_s
    result: dict[str, Any] = {"meta": meta(args, device), "grids": {}, "complete": False}
    seed_counts = [int(s) for s in args.seeds.split(",") if s]

    def save() -> None:
        result["elapsed_s"] = time.monotonic() - start
        result.update(headline(result, seed_counts[0]))
        write_json(out, result)

    for seeds in seed_counts:
        for task in [t for t in args.tasks.split(",") if t]:
            grid: dict[str, Any] = {"programs": []}
            result["grids"].setdefault(task, {})[str(seeds)] = grid
            measure_grid(args, task, seeds, deadline, grid, save)
    grids = [g for task in result["grids"].values() for g in task.values()]
    result["complete"] = all(g["complete"] for g in grids)
    save()
    return result


def main(argv: list[str] | None = None) -> None:
    """Entry point: measure the grids (or the smoke sizes), print them and write the JSON."""
    args = build_parser().parse_args(argv)
    if args.worker:
        spec = json.loads(args.worker)
        print(json.dumps(WORKERS[spec["kind"]](spec)), flush=True)
        return
    apply_sizes(args)
    device = run_worker(worker_cmd({"kind": "device"}), worker_env(), 120.0)
    check_device(args, device)
    plan_on_cpu()
    out = Path(args.out or DEFAULT_OUT)
    result = run_all(args, out, device)
    print(report(result))
    log(f"wrote {out}")


if __name__ == "__main__":
    main()
