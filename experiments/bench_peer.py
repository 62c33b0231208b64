"""Our SAC loop against peer SAC implementations on the same cart-pole, sizes and machine.

    make bench-peer                                   # creates .venv-peer and .venv-jaxpeers
    python -m experiments.bench_peer --steps 5000     # needs those venvs for the peers
    python -m experiments.bench_peer --quick          # smoke run (a few hundred steps)

Two figures per implementation: (a) one seed's env steps/s, (b) the whole machine's
seed-steps/s. Ours runs one seed on one host device, and ``--machine-seeds`` (5) seeds sharded
over 2 host devices. Stable-Baselines3 (PyTorch CPU) runs one process with ``torch`` threads
from ``--sb3-threads`` for (a), and one single-threaded process per core at once for (b);
SBX (SB3's JAX port) the same with one host device per process; rejax vmaps its seeds and
shards them over 2 host devices like ours. The peers run in their own venvs as subprocesses
(``.venv-peer``: torch + stable-baselines3 + gymnasium, no jax; ``.venv-jaxpeers``: our exact
pins + rejax + sbx-rl); a missing venv is reported as such.

Every run: paper cart-pole sizes (MLP [256, 256], batch 128, lr 3e-4, gamma 0.99, tau 0.005,
alpha 0.1 fixed, one update per env step, buffer 2e5), ``--steps`` timed env steps after an
untimed warm-up (ours and rejax: one untimed chunk of the same length, which also compiles).
Results go to ``docs/bench/peer.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from experiments.bench import format_table, log, machine_meta, measure, xla_flags

ROOT = Path(__file__).resolve().parent.parent
PEER_VENV = ROOT / ".venv-peer"
JAXPEER_VENV = ROOT / ".venv-jaxpeers"
BUFFER = 200_000


def venv_python(venv: Path) -> Path | None:
    """The venv's interpreter, or None when the venv was not created."""
    python = venv / "bin" / "python"
    return python if python.exists() else None


def run_json(cmd: list[str], devices: int = 1) -> dict[str, Any]:
    """Run one peer command (cwd = repo root); its last JSON stdout line, or an error row."""
    env = dict(os.environ, XLA_FLAGS=xla_flags(devices))
    proc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    return _last_json(proc.stdout, proc.returncode)


def run_json_parallel(cmds: list[list[str]]) -> list[dict[str, Any]]:
    """Start every command at once (one per core) and collect each one's JSON line."""
    env = dict(os.environ, XLA_FLAGS=xla_flags(1))
    procs = [
        subprocess.Popen(c, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True) for c in cmds
    ]
    return [_last_json(p.communicate()[0], p.returncode) for p in procs]


def _last_json(stdout: str, returncode: int) -> dict[str, Any]:
    lines = [line for line in stdout.splitlines() if line.startswith("{")]
    if returncode or not lines:
        return {"error": f"exit {returncode}"}
    return json.loads(lines[-1])


def ours(method: str, seeds: int, devices: int, steps: int) -> dict[str, Any]:
    """Our training loop: one untimed chunk of ``steps`` steps, then one timed chunk."""
    spec = dict(
        kind="train",
        task="cartpole",
        method=method,
        seeds=seeds,
        buffer_size=BUFFER,
        chunk_steps=steps,
        warm_chunks=1,
        timed_chunks=1,
    )
    return measure(spec, devices)


def worker_cmd(python: Path, lib: str, args: argparse.Namespace, threads: int, seed: int = 0):
    """Command line of one ``peer_worker.py`` run."""
    return [
        str(python),
        str(ROOT / "experiments" / "peer_worker.py"),
        f"--lib={lib}",
        f"--steps={args.steps}",
        f"--warmup={args.warmup}",
        f"--threads={threads}",
        f"--seed={seed}",
        f"--buffer-size={BUFFER}",
    ]


def per_process_peer(lib: str, python: Path | None, args: argparse.Namespace) -> list[dict]:
    """SB3 / SBX: single-process runs, then one single-threaded process per core at once."""
    if python is None:
        return [{"impl": lib, "error": "venv missing (run make bench-peer)"}]
    rows = []
    threads_list = [int(t) for t in args.sb3_threads.split(",")] if lib == "sb3" else [1]
    for threads in threads_list:
        log(f"{lib}: one process, {threads} thread(s)")
        r = run_json(worker_cmd(python, lib, args, threads))
        rows.append({"impl": lib, "setting": f"1 process, {threads} thread(s)", "seeds": 1, **r})
    cores = os.cpu_count() or 1
    log(f"{lib}: {cores} processes at once, 1 thread each")
    results = run_json_parallel([worker_cmd(python, lib, args, 1, seed) for seed in range(cores)])
    ok = [r for r in results if "error" not in r]
    machine = {"impl": lib, "setting": f"{cores} processes x 1 thread", "seeds": cores}
    if len(ok) == len(results):
        machine["seed_steps_per_s"] = sum(r["steps_per_s"] for r in ok)
        machine["per_process"] = ok
    else:
        machine["error"] = "a process failed"
    rows.append(machine)
    return rows


def rejax_rows(python: Path | None, args: argparse.Namespace) -> list[dict]:
    """rejax: one seed on one device, then ``--machine-seeds`` vmapped over 2 devices."""
    if python is None:
        return [{"impl": "rejax", "error": "venv missing (run make bench-peer)"}]
    rows = []
    for seeds, devices in ((1, 1), (args.machine_seeds, 2)):
        log(f"rejax: {seeds} seed(s) on {devices} device(s)")
        cmd = [str(python), "-m", "experiments.peer_rejax", f"--steps={args.steps}"]
        r = run_json([*cmd, f"--seeds={seeds}", f"--buffer-size={BUFFER}"], devices)
        rows.append({"impl": "rejax", "setting": f"{seeds} seed(s), vmap", **r})
    return rows


def table_rows(rows: list[dict], reference: dict[str, float]) -> list[list[Any]]:
    """Rows of the printed table: impl, setting, per-seed rate, machine rate, ours / it."""
    out = []
    for r in rows:
        if "error" in r:
            out.append([r["impl"], r.get("setting", ""), "error: " + r["error"], None, None])
            continue
        single = r.get("steps_per_s_per_seed", r.get("steps_per_s"))
        machine = r.get("seed_steps_per_s") if r.get("seeds", 1) > 1 else None
        if r.get("seeds", 1) > 1:
            single = None
        ratio = None
        if single and reference.get("single"):
            ratio = f"{reference['single'] / single:.2f}x"
        if machine and reference.get("machine"):
            ratio = f"{reference['machine'] / machine:.2f}x"
        out.append([r["impl"], r.get("setting", ""), single, machine, ratio])
    return out


def build_parser() -> argparse.ArgumentParser:
    """The CLI."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench_peer",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=5_000, help="timed env steps (default 5000)")
    parser.add_argument(
        "--warmup", type=int, default=1_500, help="SB3/SBX untimed steps first (> 1000 starts)"
    )
    parser.add_argument("--quick", action="store_true", help="smoke run: a few hundred steps")
    parser.add_argument("--machine-seeds", type=int, default=5, help="ours/rejax seeds for (b)")
    parser.add_argument("--methods", default="sac,autosafe", help="our methods (default both)")
    parser.add_argument("--sb3-threads", default="1,2", help="torch threads for SB3's (a)")
    parser.add_argument("--peers", default="sb3,sbx,rejax", help="peers to run")
    parser.add_argument("--out", default=None, help="default docs/bench/peer.json")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.sb3_threads = 200, 1_100, "1"
    out = Path(args.out or ("runs/peer-quick.json" if args.quick else "docs/bench/peer.json"))
    rows: list[dict] = []
    methods = [m for m in args.methods.split(",") if m]
    for method in methods:
        log(f"ours ({method}): 1 seed, 1 device")
        rows.append(
            {"impl": f"ours/{method}", "setting": "1 seed", **ours(method, 1, 1, args.steps)}
        )
        log(f"ours ({method}): {args.machine_seeds} seeds, 2 devices")
        r = ours(method, args.machine_seeds, 2, args.steps)
        rows.append({"impl": f"ours/{method}", "setting": f"{args.machine_seeds} seeds", **r})
    peers = [p for p in args.peers.split(",") if p]
    if "sb3" in peers:
        rows += per_process_peer("sb3", venv_python(PEER_VENV), args)
    if "sbx" in peers:
        rows += per_process_peer("sbx", venv_python(JAXPEER_VENV), args)
    if "rejax" in peers:
        rows += rejax_rows(venv_python(JAXPEER_VENV), args)
    reference = reference_rates(rows, methods[0] if methods else "sac")
    result = {"meta": machine_meta(args), "reference": reference, "rows": rows}
    from autosafe_jax.runner import write_atomic

    write_atomic(out, json.dumps(result, indent=2) + "\n")
    headers = ["impl", "setting", "steps/s (1 seed)", "seed-steps/s (machine)", "ours / it"]
    print(f"reference for 'ours / it': ours/{reference.get('method')}")
    print(format_table(headers, table_rows(rows, reference)))
    log(f"wrote {out}")


def reference_rates(rows: list[dict], method: str) -> dict[str, Any]:
    """Our figures the ratios divide by: 1-seed steps/s and machine seed-steps/s."""
    mine = [r for r in rows if r["impl"] == f"ours/{method}" and "error" not in r]
    single = next((r["steps_per_s_per_seed"] for r in mine if r["seeds"] == 1), None)
    machine = next((r["seed_steps_per_s"] for r in mine if r["seeds"] > 1), None)
    return {"method": method, "single": single, "machine": machine}


if __name__ == "__main__":
    sys.exit(main())
