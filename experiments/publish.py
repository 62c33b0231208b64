"""Copy a sweep's small result files into the repository and redraw its figure from them.

    python -m experiments.publish --task glucose             # runs/glucose -> docs/results/glucose
    make publish TASK=glucose

For every method directory under ``<runs>/<task>/`` that holds ``metrics.jsonl``, copies
``config.json``, ``metrics.jsonl`` and (when the run finished) ``done.json`` into
``<to>/<task>/<method>/`` (checkpoints stay behind: they are large and machine-specific), then
draws Figure 4 from the copies into ``<images>/figure4_<task>.png``, so the README's figure is
reproducible from committed files, and prints a Markdown table of each method's headline
numbers (evaluation return, training violations). Unfinished runs are copied too and reported
as such.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lmi.envelope import atomic_write

RESULT_FILES = ("config.json", "metrics.jsonl", "done.json")


def publish_task(task: str, runs: Path, to: Path) -> dict[str, bool]:
    """Copy each method's result files from ``runs/task`` to ``to/task`` (each written
    atomically, so an interrupted publish never leaves a partial file).

    Returns {method: finished}. A method directory without ``metrics.jsonl`` is skipped; a
    previously published ``done.json`` is removed when the source run has none.
    """
    source = runs / task
    if not source.is_dir():
        raise SystemExit(f"error: no results under {source} (run the sweep first)")
    published: dict[str, bool] = {}
    for run_dir in sorted(p for p in source.iterdir() if (p / "metrics.jsonl").exists()):
        target = to / task / run_dir.name
        target.mkdir(parents=True, exist_ok=True)
        for name in RESULT_FILES:
            if (run_dir / name).exists():
                data = (run_dir / name).read_bytes()
                atomic_write(target / name, lambda f, data=data: f.write(data))
            elif (target / name).exists():
                (target / name).unlink()
        published[run_dir.name] = (run_dir / "done.json").exists()
    if not published:
        raise SystemExit(f"error: no method under {source} has metrics.jsonl yet")
    return published


def summarise(run_dir: Path) -> dict[str, float | int]:
    """Headline numbers of one run: final evaluation return (mean and standard error over
    seeds), the return after the first and second chunks, and the training episodes that ended
    in a violation (summed over seeds), at the last chunk every seed finished."""
    from experiments.plot import load_curves, mean_and_error

    curves = load_curves(run_dir)
    ret, vio = curves["eval_return"], curves["train_violations"]
    seeds = ret.shape[0]
    se = float(mean_and_error(ret)[1][-1])
    return {
        "seeds": seeds,
        "steps": int(curves["step"][0, -1]),
        "first_return": float(ret[:, 0].mean()),
        "second_return": float(ret[:, min(1, ret.shape[1] - 1)].mean()),
        "final_return": float(ret[:, -1].mean()),
        "final_return_se": se,
        "violations": int(vio[:, -1].sum()),
    }


def summary_table(root: Path, methods: list[str]) -> str:
    """A Markdown table of ``summarise`` for each method directory under ``root``."""
    lines = [
        "| method | steps | eval return: 1st / 2nd / last evaluation | training violations |",
        "| --- | --- | --- | --- |",
    ]
    for method in methods:
        n = summarise(root / method)
        lines.append(
            f"| {method} | {n['steps']} | {n['first_return']:.1f} / {n['second_return']:.1f} / "
            f"{n['final_return']:.1f} ± {n['final_return_se']:.1f} | {n['violations']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point: publish one task's results and redraw its figure from the copies."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", required=True, help="task whose sweep results to publish")
    parser.add_argument("--runs", default="runs", help="sweep output root (default: runs/)")
    parser.add_argument("--to", default="docs/results", help="destination root (docs/results)")
    parser.add_argument("--images", default="docs/images", help="figure directory (docs/images)")
    args = parser.parse_args(argv)
    published = publish_task(args.task, Path(args.runs), Path(args.to))
    from experiments.plot import plot_task

    figure = plot_task(args.task, args.to, Path(args.images) / f"figure4_{args.task}.png")
    for method, finished in published.items():
        state = "finished" if finished else "NOT finished (partial curves)"
        print(f"{args.task}/{method}: {state}", file=sys.stderr)
    print(summary_table(Path(args.to) / args.task, list(published)), file=sys.stderr)
    print(json.dumps({"task": args.task, "methods": published, "figure": str(figure)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
