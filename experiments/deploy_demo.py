"""Continual learning on a mismatched plant, end to end (the paper's §6.3, Figure 6b):
``make deploy-demo``.

1. Pre-train AutoSafe on the nominal cart-pole in simulation (``--pretrain-steps``, one seed;
   the robust envelope, certified over the plant's mass and friction ranges) and export it.
2. Start three processes on localhost: the plant (``experiments.plant``: the cart-pole in real
   time at 50 Hz with friction, heavier masses, sensor noise and one period of actuation
   delay), the actor (``autosafe_jax.continual.actor``, no JAX: the exported policy at 50 Hz,
   exploring) and the learner (``autosafe_jax.continual.learner``: SAC on the streamed
   transitions mixed into the pre-trained run's own replay ring, updates from the
   ``--warmup``-th transition on, new weights every ``--publish-every`` seconds).
3. After ``--minutes``, stop them and write ``summary.json`` and ``deploy_demo.png`` (return
   per episode and violations over wall time, T, the weight version, deadline misses) in
   ``--out``; ``--publish`` copies both to ``docs/results/deploy-demo/`` and ``docs/images/``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from experiments.plant import PlantGap

ROOT = Path(__file__).resolve().parent.parent


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The JSONL rows of ``path`` (a torn last line from a killed process is skipped)."""
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def summarise(plant: list[dict], actor: list[dict], learner: list[dict]) -> dict[str, Any]:
    """The demo's figures from the three logs: episodes, returns (first and last fifth),
    violations, deadline misses (actor and plant), weight versions and staleness, T."""
    start = min((r["time"] for r in plant if r.get("event") == "actor_connected"), default=0.0)
    episodes = [r for r in plant if r.get("event") == "episode"]
    returns = [r["return"] for r in episodes]
    fifth = max(1, len(returns) // 5)
    steps = [r for r in actor if r.get("event") == "step_summary"]
    staleness = [r["staleness_s"] for r in steps if r["version"] > 0]
    versions = [r for r in actor if r.get("event") == "weights" and r.get("source") == "learner"]
    return {
        "seconds": max(r["time"] for r in plant) - start if plant else 0.0,
        "episodes": len(episodes),
        "violations": sum(bool(r["violated"]) for r in episodes),
        "return_first_fifth": float(np.mean(returns[:fifth])) if returns else None,
        "return_last_fifth": float(np.mean(returns[-fifth:])) if returns else None,
        "actor_steps": sum(r["steps"] for r in steps),
        "actor_deadline_misses": sum(r["deadline_missed"] for r in steps),
        "plant_missed_actions": sum(r.get("event") == "missed_deadline" for r in plant),
        "max_compute_ms": max((r["max_compute_ms"] or 0.0 for r in steps), default=None),
        "weight_versions": len(versions),
        "last_version": max((r["version"] for r in versions), default=0),
        "weights_rejected": sum(r.get("event") == "weights_rejected" for r in actor),
        "staleness_median_s": float(np.median(staleness)) if staleness else None,
        "staleness_max_s": float(np.max(staleness)) if staleness else None,
        "T_first": next((r["mean_T"] for r in steps if r["mean_T"] is not None), None),
        "T_last": next((r["mean_T"] for r in reversed(steps) if r["mean_T"] is not None), None),
        "learner_updates": max((r.get("updates", 0) for r in learner), default=0),
    }


def plot(plant: list[dict], actor: list[dict], path: Path) -> None:
    """Figure 6b's panels over wall time: return per episode with the violations, T, the
    weight version and the deadline misses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = min((r["time"] for r in plant if r.get("event") == "actor_connected"), default=0.0)
    minutes = lambda rows: [(r["time"] - start) / 60 for r in rows]  # noqa: E731
    episodes = [r for r in plant if r.get("event") == "episode"]
    steps = [r for r in actor if r.get("event") == "step_summary"]
    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
    axes[0].plot(minutes(episodes), [r["return"] for r in episodes], "o-", ms=3)
    bad = [r for r in episodes if r["violated"]]
    axes[0].plot(minutes(bad), [r["return"] for r in bad], "rx", ms=8, label="violation")
    axes[0].set_ylabel("episode return")
    axes[0].set_title(f"{len(episodes)} episodes, {len(bad)} violations")
    T = [r["mean_T"] for r in steps]
    axes[1].plot(minutes(steps), T)
    axes[1].set_ylim(0.0, 1.1 * max((t for t in T if t is not None), default=1.0))
    axes[1].set_ylabel("T (mean per s)")
    axes[2].step(minutes(steps), [r["version"] for r in steps], where="post")
    axes[2].set_ylabel("weight version")
    axes[3].plot(minutes(steps), np.cumsum([r["deadline_missed"] for r in steps]), label="actor")
    plant_misses = [r for r in plant if r.get("event") == "missed_deadline"]
    axes[3].plot(minutes(plant_misses), np.arange(1, len(plant_misses) + 1), label="plant")
    axes[3].set_ylabel("missed deadlines")
    axes[3].set_xlabel("wall time (min)")
    axes[3].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def pretrain(out: Path, steps: int, smoke: bool = False) -> Path:
    """Train (or resume) the nominal-plant AutoSafe run and export it; the export directory.
    ``smoke``: the tests' tiny networks and budget instead of the paper's sizes."""
    from autosafe_jax.config import paper_config, smoke_config
    from autosafe_jax.deploy import export_run
    from autosafe_jax.runner import run

    sizes = dict(seeds=1, robust_envelope=True)
    if smoke:
        config = smoke_config("cartpole", "autosafe", eval_episodes=1, **sizes)
    else:
        config = paper_config("cartpole", "autosafe", total_steps=steps, **sizes)
    run(config, out / "pretrain")
    export_run(out / "pretrain", out / "deployed")
    return out / "deployed"


def processes(out: Path, seconds: float, args: argparse.Namespace) -> list[list[str]]:
    """The plant, learner and actor command lines (ports from ``args.port``)."""
    p = args.port
    py = [sys.executable, "-m"]
    plant = py + ["experiments.plant", "--state-port", str(p), "--action-port", str(p + 1)]
    plant += ["--log", str(out / "plant.jsonl"), "--seconds", str(seconds)]
    learner = py + ["autosafe_jax.continual.learner", "--run", str(out / "pretrain")]
    learner += ["--ports", f"{p + 2},{p + 3}", "--state", str(out / "learner")]
    learner += ["--log", str(out / "learner.jsonl"), "--seconds", str(seconds + 20)]
    learner += ["--publish-every", str(args.publish_every), "--warmup", str(args.warmup)]
    learner += [] if args.fresh_ring else ["--keep-simulated"]
    actor = py + ["autosafe_jax.continual.actor", "--policy", str(out / "deployed/policy.npz")]
    actor += ["--store", str(out / "weights"), "--plant", f"{p},{p + 1}"]
    actor += ["--learner", f"{p + 2},{p + 3}", "--log", str(out / "actor.jsonl")]
    actor += [
        "--delay",
        str(PlantGap().delay),
        "--predictor",
        "experiments.plant:cartpole_predictor",
    ]
    actor += ["--seconds", str(seconds + 5)]  # the plant, timed from the first action, ends first
    return [plant, learner, actor]


def core_of(name: str, cores: list[int]) -> set[int]:
    """The cores a demo process may use: with two or more, the learner gets all but the first
    and the plant and actor share the first (the device and its plant are not the workstation:
    a learner's burst of work must not delay a control step)."""
    if len(cores) < 2:
        return set(cores)
    return set(cores[1:]) if name == "learner" else {cores[0]}


def run_demo(args: argparse.Namespace) -> dict[str, Any]:
    """Pre-train, run the three processes for ``args.minutes``, summarise and plot."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pretrain(out, args.pretrain_steps, args.smoke)
    for name in ("plant.jsonl", "actor.jsonl", "learner.jsonl"):
        (out / name).unlink(missing_ok=True)
    for stale in ("weights", "learner"):
        shutil.rmtree(out / stale, ignore_errors=True)
    seconds = 60.0 * args.minutes
    cores = sorted(os.sched_getaffinity(0))
    started = []  # pinned after the start: a preexec_fn would fork this JAX process
    for name, cmd in zip(("plant", "learner", "actor"), processes(out, seconds, args), strict=True):
        started.append(subprocess.Popen(cmd))
        os.sched_setaffinity(started[-1].pid, core_of(name, cores))
    try:
        for proc in reversed(started):
            proc.wait(timeout=seconds + 120)
    finally:
        for proc in started:
            proc.kill() if proc.poll() is None else None
    logs = [read_rows(out / f"{n}.jsonl") for n in ("plant", "actor", "learner")]
    figures = summarise(*logs)
    (out / "summary.json").write_text(json.dumps(figures, indent=1) + "\n")
    plot(logs[0], logs[1], out / "deploy_demo.png")
    if args.publish:
        target = ROOT / "docs/results/deploy-demo"
        target.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "summary.json", target / "summary.json")
        shutil.copy(out / "deploy_demo.png", ROOT / "docs/images/deploy_demo.png")
    return figures


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments.deploy_demo [--minutes M] [--out DIR] [--publish]``."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.deploy_demo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", default="runs/deploy-demo")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--pretrain-steps", type=int, default=20_000)
    parser.add_argument("--publish-every", type=float, default=10.0, help="seconds")
    parser.add_argument("--warmup", type=int, default=1_000, help="transitions before learning")
    parser.add_argument(
        "--fresh-ring", action="store_true", help="learn from the plant's transitions only"
    )
    parser.add_argument("--port", type=int, default=5601, help="first of four localhost ports")
    parser.add_argument("--publish", action="store_true", help="copy the results into docs/")
    parser.add_argument("--smoke", action="store_true", help="tiny pre-training (tests)")
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.pretrain_steps <= 0:
        parser.error(
            f"--minutes and --pretrain-steps must be > 0, got {args.minutes}, {args.pretrain_steps}"
        )
    print(json.dumps(run_demo(args), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
