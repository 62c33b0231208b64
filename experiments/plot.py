"""The paper's Figure 4 for one task: evaluation return (mean ± standard error over seeds) and
cumulative training safety violations, one line per method that has results.

    python -m experiments.plot --task cartpole --out runs
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def load_curves(run_dir: Path) -> dict[str, np.ndarray]:
    """Arrays (seeds, chunks) of step, eval_return and train_violations for one run."""
    from autosafe_jax.runner import read_metrics

    rows = read_metrics(run_dir)
    if not rows:
        return {}
    seeds = sorted({r["seed_index"] for r in rows})
    chunks = sorted({r["chunk"] for r in rows})
    table = {(r["seed_index"], r["chunk"]): r for r in rows}
    complete = [c for c in chunks if all((s, c) in table for s in seeds)]

    def grid(key: str) -> np.ndarray:
        return np.array([[table[(s, c)][key] for c in complete] for s in seeds], dtype=float)

    return {k: grid(k) for k in ("step", "eval_return", "train_violations", "lam_mean", "T_mean")}


def plot_task(task: str, out: str | Path, path: str | Path | None = None) -> Path:
    """Draw ``<out>/<task>/figure4.png`` (or ``path``) from every method directory found."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(out) / task
    methods = sorted(p.name for p in root.iterdir() if (p / "metrics.jsonl").exists())
    if not methods:
        raise SystemExit(f"error: no results under {root} (run the sweep first)")
    fig, (ax_ret, ax_vio) = plt.subplots(1, 2, figsize=(11, 4))
    for method in methods:
        curves = load_curves(root / method)
        if not curves:
            continue
        steps = curves["step"][0]
        ret = curves["eval_return"]
        mean = ret.mean(0)
        se = ret.std(0, ddof=1) / np.sqrt(ret.shape[0]) if ret.shape[0] > 1 else 0 * mean
        (line,) = ax_ret.plot(steps, mean, label=f"{method} ({ret.shape[0]} seeds)")
        ax_ret.fill_between(steps, mean - se, mean + se, color=line.get_color(), alpha=0.2)
        vio = curves["train_violations"]
        vmean = vio.mean(0)
        vse = vio.std(0, ddof=1) / np.sqrt(vio.shape[0]) if vio.shape[0] > 1 else 0 * vmean
        ax_vio.plot(steps, vmean, color=line.get_color(), label=method)
        ax_vio.fill_between(steps, vmean - vse, vmean + vse, color=line.get_color(), alpha=0.2)
    ax_ret.set(title=f"{task}: evaluation return", xlabel="env steps", ylabel="return")
    ax_vio.set(
        title=f"{task}: total safety violations (training)",
        xlabel="env steps",
        ylabel="violation episodes per seed (cumulative)",
    )
    ax_vio.set_ylim(bottom=0, top=max(1.0, ax_vio.get_ylim()[1]))
    for ax in (ax_ret, ax_vio):
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    ax_ret.legend(loc="lower right")
    fig.suptitle("mean ± standard error over seeds", fontsize=9)
    fig.tight_layout()
    from lmi.envelope import atomic_write

    target = Path(path) if path else root / "figure4.png"
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(target, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    return target


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__)
    parser.add_argument("--task", required=True, help="task whose results to plot")
    parser.add_argument("--out", default="runs", help="results root (default: runs/)")
    parser.add_argument(
        "--path", default=None, help="image path (default <out>/<task>/figure4.png)"
    )
    args = parser.parse_args(argv)
    print(plot_task(args.task, args.out, args.path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
