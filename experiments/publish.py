"""Publish a sweep's results: copy its small files into the repository, redraw its figure, and
regenerate every table of numbers in the docs from the committed files.

    make publish TASK=glucose                           # both steps below
    python -m experiments.publish --task glucose        # runs/glucose -> docs/results/glucose
    python -m experiments.publish --tables-only         # rewrite the docs' tables
    python -m experiments.publish --tables-only --check # exit 1 if a table is stale

With ``--task``: for every method directory under ``<runs>/<task>/`` that holds
``metrics.jsonl``, copies ``config.json``, ``metrics.jsonl`` and (when the run finished)
``done.json`` into ``<to>/<task>/<method>/`` (checkpoints stay behind: they are large and
machine-specific), draws Figure 4 from the copies into ``<images>/figure4_<task>.png`` and prints
the task's table. Unfinished runs are copied too and reported as such.

With ``--tables-only``: README.md and every page under docs/ may hold generated tables between
marker comments,

    <!-- table:cartpole:summary -->
    | ... rewritten from docs/results/cartpole/<method>/ ... |
    <!-- /table -->

``table:<source>:<kind>`` names a directory under ``--to`` and one of the kinds in ``KINDS``.
Everything between the markers is replaced by the table computed from the files, so the docs'
numbers cannot drift from the data (``tests/test_docs_tables.py`` checks that they have not).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from autosafe_jax.config import MATMUL_DTYPES, TrainConfig
from autosafe_jax.storage import atomic_write

RESULT_FILES = ("config.json", "metrics.jsonl", "done.json")

# Display names and row order of the tables (the sweep's order, then any others).
LABELS = {
    "autosafe": "AutoSafe",
    "sac": "SAC",
    "simplex": "Simplex",
    "adalam": "AdaLam",
    "residual": "Residual",
    "lyapunov": "Lyapunov",
    "lagrangian": "SAC-Lagrangian",
    "cbf": "CBF",
    "adalam-exp": "AdaLam (exponential decay)",
    "adalam-learned": "AdaLam (learned lam)",
    "autosafe-linear": "AutoSafe (T linear schedule)",
    "autosafe-exp": "AutoSafe (T exponential schedule)",
}

# A block's markers each stand alone at the start of a line (an indented example is no block).
BLOCK = re.compile(
    r"^<!-- table:(?P<source>[^:\s]+):(?P<kind>[\w-]+) -->\n(?P<body>.*?)^<!-- /table -->$",
    re.S | re.M,
)
OPENING = re.compile(r"^<!-- table:", re.M)


def publish_task(
    task: str, runs: Path | list[Path], to: Path, names: list[str] | None = None
) -> dict[str, bool]:
    """Copy each method's result files from ``<root>/task`` to ``to/task`` (each written
    atomically, so an interrupted publish never leaves a partial file).

    ``runs`` is one sweep output root or several: where several roots hold the same method
    (a sweep run in seed groups, ``--seed 0 --seeds 2`` then ``--seed 2 --seeds 2`` ...), its
    groups are merged into one run directory (``merge_seed_groups``). Returns {method:
    finished}. A method directory without ``metrics.jsonl`` is skipped; a previously published
    ``done.json`` is removed when the source run has none. ``names``: only these run
    directories (default: all).
    """
    roots = [runs] if isinstance(runs, Path) else list(runs)
    groups: dict[str, list[Path]] = {}
    for root in roots:
        source = root / task
        if not source.is_dir():
            raise SystemExit(f"error: no results under {source} (run the sweep first)")
        for run_dir in sorted(p for p in source.iterdir() if (p / "metrics.jsonl").exists()):
            if names is None or run_dir.name in names:
                groups.setdefault(run_dir.name, []).append(run_dir)
    if not groups:
        raise SystemExit(
            f"error: no method under {', '.join(str(r / task) for r in roots)} "
            "has metrics.jsonl yet"
        )
    # every merge is checked before anything is written
    merged = {
        name: merge_seed_groups(dirs) if len(dirs) > 1 else read_result_files(dirs[0])
        for name, dirs in sorted(groups.items())
    }
    for name, files in merged.items():
        target = to / task / name
        target.mkdir(parents=True, exist_ok=True)
        for file_name in RESULT_FILES:
            if file_name in files:
                data = files[file_name]
                atomic_write(target / file_name, lambda f, data=data: f.write(data))
            elif (target / file_name).exists():
                (target / file_name).unlink()
    published = {name: "done.json" in files for name, files in merged.items()}
    return published


def read_result_files(run_dir: Path) -> dict[str, bytes]:
    """{file name: bytes} of the ``RESULT_FILES`` a run directory holds."""
    return {n: (run_dir / n).read_bytes() for n in RESULT_FILES if (run_dir / n).exists()}


# Config keys that differ between the seed groups of one experiment.
GROUP_KEYS = ("seed", "seeds")


def written_defaults() -> dict:
    """``TrainConfig``'s field defaults as a ``config.json`` writes them (JSON types): a field
    that an older run's config lacks (written before the field existed) took its default."""
    fields = dataclasses.fields(TrainConfig)
    given = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    return json.loads(json.dumps(given))


def merge_seed_groups(run_dirs: list[Path]) -> dict[str, bytes]:
    """One run's result files from the seed groups of one experiment (run directories whose
    configs agree except for ``seed`` and ``seeds``, and whose seeds together are one
    contiguous range): metric rows renumbered by ``seed_index = seed - first seed``, a config
    with the whole range and ``seed_groups`` ([first seed, seeds] of each program, so the runs
    can be repeated), and a ``done.json`` only when every group finished (times summed, the
    seed-steps/s of all of them together). Raises ``ValueError`` naming what does not fit."""
    configs = [json.loads((d / "config.json").read_text()) for d in run_dirs]
    defaults = written_defaults()
    for d, c in zip(run_dirs[1:], configs[1:], strict=True):
        differ = sorted(
            k
            for k in set(c) | set(configs[0])
            if k not in GROUP_KEYS
            and c.get(k, defaults.get(k)) != configs[0].get(k, defaults.get(k))
        )
        if differ:
            raise ValueError(f"{d} cannot be merged with {run_dirs[0]}: config differs in {differ}")
    spans = sorted((c["seed"], c["seeds"]) for c in configs)
    seeds = [s for first, n in spans for s in range(first, first + n)]
    first = spans[0][0]
    if seeds != list(range(first, first + len(seeds))):
        raise ValueError(
            f"the seed groups {spans} ([first seed, seeds]) of {run_dirs[0].name} "
            "overlap or leave a gap; expected one contiguous range of seeds"
        )
    from autosafe_jax.runner import read_metrics

    rows = [dict(r, seed_index=r["seed"] - first) for d in run_dirs for r in read_metrics(d)]
    rows.sort(key=lambda r: (r["chunk"], r["seed"]))
    config = dict(configs[0], seed=first, seeds=len(seeds), seed_groups=[list(s) for s in spans])
    files = {
        "config.json": (json.dumps(config, indent=2) + "\n").encode(),
        "metrics.jsonl": "".join(json.dumps(r) + "\n" for r in rows).encode(),
    }
    dones = [d / "done.json" for d in run_dirs]
    if all(p.exists() for p in dones):
        files["done.json"] = merged_done([json.loads(p.read_text()) for p in dones], configs)
    return files


def merged_done(dones: list[dict], configs: list[dict]) -> bytes:
    """``done.json`` of merged seed groups: compile and chunk times summed (so mean chunk time
    x chunks is the wall time of all the programs), seed-steps/s over all of them, and each
    group's own record under ``groups``."""
    chunk_s = sum(d["mean_chunk_s"] for d in dones)
    seed_steps = sum(c["seeds"] * c["chunk_steps"] for c in configs)
    summary = {
        "compile_s": sum(d["compile_s"] for d in dones),
        "mean_chunk_s": chunk_s,
        "seed_steps_per_s": seed_steps / chunk_s,
        "devices": max(d["devices"] for d in dones),
        "groups": [
            dict(d, seed=c["seed"], seeds=c["seeds"]) for d, c in zip(dones, configs, strict=True)
        ],
    }
    return (json.dumps(summary, indent=2) + "\n").encode()


def summarise(run_dir: Path) -> dict:
    """Headline numbers of one run, at the last chunk every seed finished: the evaluation
    return (mean over seeds) after the first, the second and the last chunk and at its best
    chunk, the last one's standard error and per-seed values, and the training episodes that
    ended in a violation (summed over seeds, and per seed)."""
    from experiments.plot import load_curves, mean_and_error

    curves = load_curves(run_dir)
    if not curves:
        raise ValueError(f"{run_dir} has no metrics (metrics.jsonl missing or empty)")
    ret, vio, step = curves["eval_return"], curves["train_violations"], curves["step"]
    second = min(1, ret.shape[1] - 1)
    return {
        "seeds": ret.shape[0],
        "chunks": ret.shape[1],
        "steps": int(step[0, -1]),
        "first_step": int(step[0, 0]),
        "second_step": int(step[0, second]),
        "first_return": float(ret[:, 0].mean()),
        "second_return": float(ret[:, second].mean()),
        "best_return": float(ret.mean(0).max()),
        "final_return": float(ret[:, -1].mean()),
        "final_return_se": float(mean_and_error(ret)[1][-1]),
        "final_returns": [float(x) for x in ret[:, -1]],
        "violations": int(vio[:, -1].sum()),
        "violations_per_seed": [int(x) for x in vio[:, -1]],
        "finished": (run_dir / "done.json").exists(),
        "matmul_dtype": matmul_dtype(run_dir),
    }


def matmul_dtype(run_dir: Path) -> str:
    """The products' dtype the run trained with. Read from ``config.json`` as plain fields: a
    merged directory's config adds ``seed_groups``, so it is no ``TrainConfig``; a run without
    one trained in float32, the only dtype before the field existed."""
    path = run_dir / "config.json"
    fields = json.loads(path.read_text()) if path.exists() else {}
    return fields.get("matmul_dtype", "float32")


# --- number formats -------------------------------------------------------------------------------


def decimals(values: list[float]) -> int:
    """One decimal for returns of tens, none for hundreds (by the median magnitude)."""
    magnitudes = sorted(abs(v) for v in values)
    return 0 if magnitudes[len(magnitudes) // 2] >= 99.5 else 1


def number(x: float, places: int) -> str:
    """``x`` to ``places`` decimals, one where that would show a small value as 0; no "-0"."""
    text = f"{x:.{places if abs(x) >= 0.95 else max(places, 1)}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def mean_se(mean: float, se: float, seeds: int, places: int) -> str:
    """``mean ± se`` at ``places`` (one significant digit for an error below 1)."""
    if seeds < 2:
        return number(mean, places)
    error = f"{se:.1g}" if places == 0 and se < 0.95 else f"{se:.{places}f}"
    return f"{number(mean, places)} ± {error}"


def steps_text(n: int) -> str:
    """10000 -> 1e4, 150000 -> 1.5e5."""
    mantissa, exponent = f"{n:e}".split("e")
    return f"{float(mantissa):g}e{int(exponent)}"


def violations_text(total: int, per_seed: list[int]) -> str:
    """``total (per seed, ...)``, or just ``0``."""
    if total == 0 or len(per_seed) < 2:
        return str(total)
    return f"{total} ({', '.join(map(str, per_seed))})"


# --- tables ---------------------------------------------------------------------------------------


def method_dirs(root: Path) -> list[Path]:
    """Figure 4's method directories under ``root`` with results (``plot.in_figure4``), in the
    sweep's order, then the rest; variants (``method@key=value``) and the registry's ablation
    methods are published but not tabled here (the report shows them)."""
    from experiments.plot import in_figure4

    if not root.is_dir():
        raise ValueError(f"no results directory {root}")
    found = {
        p.name: p for p in root.iterdir() if (p / "metrics.jsonl").exists() and in_figure4(p.name)
    }
    if not found:
        raise ValueError(f"no method under {root} has metrics.jsonl")
    order = list(LABELS)
    rank = {m: (order.index(m) if m in order else len(order), m) for m in found}
    return [found[m] for m in sorted(found, key=rank.__getitem__)]


def label(run_dir: Path, n: dict) -> str:
    """A row's method name, marked when it trained with bfloat16 products and when its run
    has not finished."""
    name = LABELS.get(run_dir.name, run_dir.name)
    name = f"{name} (bfloat16)" if n.get("matmul_dtype") == "bfloat16" else name
    return name if n["finished"] else f"{name} (unfinished)"


def budget(rows: list[dict]) -> tuple[int, int] | None:
    """(seeds, steps) when every row shares them, else None (then each row says its own)."""
    pairs = {(n["seeds"], n["steps"]) for n in rows}
    return next(iter(pairs)) if len(pairs) == 1 else None


def table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table of ``header`` and ``rows`` (strings), ending with a newline."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows]) + "\n"


def summary_kind(root: Path) -> str:
    """Final evaluation return and training violations of every method (the README's)."""
    dirs = method_dirs(root)
    stats = [summarise(d) for d in dirs]
    shared = budget(stats)
    where = f" after {steps_text(shared[1])} steps, {shared[0]} seeds" if shared else ""
    places = decimals([n["final_return"] for n in stats])
    rows = []
    for d, n in zip(dirs, stats, strict=True):
        own = "" if shared else f" ({n['seeds']} seeds, {steps_text(n['steps'])} steps)"
        rows.append(
            [
                label(d, n),
                mean_se(n["final_return"], n["final_return_se"], n["seeds"], places) + own,
                str(n["violations"]),
            ]
        )
    header = [
        "method",
        f"eval return{where} (mean ± s.e.)",
        "training episodes ended by a violation (all seeds)",
    ]
    return table(header, rows)


def curve_kind(root: Path) -> str:
    """The return after the first, second and last chunk, the last one per seed, and the
    violations in total and per seed (the results pages')."""
    dirs = method_dirs(root)
    stats = [summarise(d) for d in dirs]
    shared = budget(stats)
    first = stats[0]
    at = " / ".join(steps_text(first[k]) for k in ("first_step", "second_step", "steps"))
    seeds = f"{shared[0]} seeds" if shared else "seeds"
    places = decimals([n["final_return"] for n in stats])
    rows = []
    for d, n in zip(dirs, stats, strict=True):
        if (n["first_step"], n["second_step"], n["steps"]) != (
            first["first_step"],
            first["second_step"],
            first["steps"],
        ):
            raise ValueError(f"{d} was evaluated at other steps than {dirs[0]}")
        returns = (
            f"{number(n['first_return'], places)} / {number(n['second_return'], places)} / "
            f"{mean_se(n['final_return'], n['final_return_se'], n['seeds'], places)}"
        )
        rows.append(
            [
                label(d, n),
                returns,
                ", ".join(number(x, places) for x in n["final_returns"]),
                violations_text(n["violations"], n["violations_per_seed"]),
            ]
        )
    header = [
        "method",
        f"eval return at {at} steps (mean over {seeds}; last ± s.e.)",
        "last eval return per seed",
        "training episodes ended by a violation: all seeds (per seed)",
    ]
    return table(header, rows)


def share_text(shares: np.ndarray) -> str:
    """``mean %`` of one chunk's per-seed shares (shape (seeds,), in [0, 1]), with the lowest
    and highest seed's in brackets when they are at least a percentage point apart."""
    text = f"{100 * shares.mean():.1f} %"
    if shares.max() - shares.min() >= 0.01:
        text += f" ({100 * shares.min():.0f}–{100 * shares.max():.0f})"
    return text


def intervention_kind(root: Path) -> str:
    """How much of training the safe controller carried: for each method whose safe
    controller ever took charge, the share of training steps in which it was in charge (the
    sweep's ``intervention_rate``: lam > 0.5 for the blends, the switch for Simplex, a
    correction for the CBF filter) in the first chunk, a quarter, half and three quarters of
    the way and in the last chunk (the mean over seeds, and the lowest and highest seed's),
    and the mean lam of the first and last chunk (means over seeds)."""
    from experiments.plot import load_curves

    rows, at = [], None
    for d in method_dirs(root):
        curves = load_curves(d)
        per_seed, lam = curves["intervention_rate"], curves["lam_mean"].mean(0)
        share = per_seed.mean(0)
        if not np.nanmax(share) > 0:
            continue
        n = len(share)
        picks = [0, n // 4, n // 2, 3 * n // 4, n - 1]
        here = " / ".join(steps_text(int(curves["step"][0, i])) for i in picks)
        at = at or here
        lams = f"{lam[0]:.2f} / {lam[-1]:.2f}" if np.nanmax(lam) > 0 else "—"
        shares = " / ".join(share_text(per_seed[:, i]) for i in picks)
        if here != at:  # a run of another length (an unfinished one): its own chunks
            shares += f" (chunks ending at {here} steps)"
        rows.append([label(d, summarise(d)), shares, lams])
    if not rows:
        raise ValueError(f"no method under {root} records a safe controller in charge")
    header = [
        "method",
        f"training steps with the safe controller in charge (mean over seeds; lowest–highest "
        f"seed where they differ), chunks ending at {at} steps",
        "mean lam, first / last chunk",
    ]
    return table(header, rows)


def trained_on(done: dict) -> str:
    """Where a run trained, from its ``done.json``: the CPU model and host fingerprint, or for
    merged seed groups each distinct one with its seeds (``seeds 0-1``); "not recorded" for
    runs older than the record. Numbers repeat only on the same kind of CPU."""

    def where(record: dict) -> str:
        if "host" not in record:
            return "not recorded"
        return f"{record.get('cpu') or 'unknown CPU'} {record['host']}"

    groups = done.get("groups")
    if not groups:
        return where(done)
    seeds: dict[str, list[str]] = {}
    for g in groups:
        last = g["seed"] + g["seeds"] - 1
        span = str(g["seed"]) if last == g["seed"] else f"{g['seed']}-{last}"
        seeds.setdefault(where(g), []).append(span)
    if len(seeds) == 1:
        return next(iter(seeds))
    return "; ".join(f"{w} (seeds {', '.join(s)})" for w, s in seeds.items())


def timing_kind(root: Path) -> str:
    """Compile time, speed, wall time, devices and CPU (``trained_on``) of every method's run,
    from its ``done.json``."""
    rows = []
    for d in method_dirs(root):
        n = summarise(d)
        if not n["finished"]:
            rows.append([label(d, n), "—", "—", "—", "—", "—"])
            continue
        done = json.loads((d / "done.json").read_text())
        rows.append(
            [
                label(d, n),
                f"{done['compile_s']:.1f}",
                f"{done['seed_steps_per_s']:.0f}",
                f"{done['mean_chunk_s'] * n['chunks'] / 60:.0f}",
                str(done["devices"]),
                trained_on(done),
            ]
        )
    header = ["method", "compile (s)", "seed-steps/s", "time in chunks (min)", "devices", "CPU"]
    return table(header, rows)


def runs_kind(root: Path) -> str:
    """One row per run directory anywhere under ``root`` (the pilots): its budget, the return
    after the first chunk, at its best chunk and at the end, and its violations."""
    found = (p.parent.relative_to(root) for p in root.rglob("metrics.jsonl"))
    dirs = [root / r for r in sorted(found, key=lambda r: (len(r.parts), r.as_posix()))]
    if not dirs:
        raise ValueError(f"no run under {root} has metrics.jsonl")
    rows = []
    for d in dirs:
        n = summarise(d)
        name = d.relative_to(root).as_posix() + ("" if n["finished"] else " (unfinished)")
        places = decimals([n["final_return"]])
        returns = (
            f"{number(n['first_return'], places)} / {number(n['best_return'], places)} / "
            f"{mean_se(n['final_return'], n['final_return_se'], n['seeds'], places)}"
        )
        rows.append(
            [
                f"`{name}`",
                f"{n['seeds']} × {steps_text(n['steps'])}",
                returns,
                violations_text(n["violations"], n["violations_per_seed"]),
            ]
        )
    header = [
        "run",
        "seeds × steps",
        "eval return: first / best / last evaluation (mean over seeds; last ± s.e.)",
        "training episodes ended by a violation: all seeds (per seed)",
    ]
    return table(header, rows)


def deploy_kind(root: Path) -> str:
    """The continual-learning demo's figures (``root/summary.json``, ``make deploy-demo``)."""
    n = json.loads((root / "summary.json").read_text())
    fmt = lambda x, places=1: "n/a" if x is None else f"{x:,.{places}f}"  # noqa: E731
    rows = [
        ["live learning on the mismatched plant", f"{n['seconds'] / 60:.1f} min"],
        ["episodes / ended by a violation", f"{n['episodes']} / {n['violations']}"],
        ["return, first fifth of the episodes -> last fifth",
         f"{fmt(n['return_first_fifth'])} -> {fmt(n['return_last_fifth'])}"],
        ["actor steps / missed 50 Hz deadlines (actor; plant)",
         f"{n['actor_steps']:,} / {n['actor_deadline_misses']}; {n['plant_missed_actions']}"],
        ["slowest control step (policy and send)", f"{fmt(n['max_compute_ms'], 2)} ms"],
        ["weight versions taken / rejected", f"{n['weight_versions']} / {n['weights_rejected']}"],
        ["weight staleness, median / max",
         f"{fmt(n['staleness_median_s'])} s / {fmt(n['staleness_max_s'])} s"],
        ["mean T, first second -> last second", f"{fmt(n['T_first'])} -> {fmt(n['T_last'])}"],
        ["learner updates", f"{n['learner_updates']:,}"],
    ]  # fmt: skip
    return table(["", "measured"], rows)


def latency_kind(root: Path) -> str:
    """The deployment row of ``make bench`` (``root/bench.json``'s ``deploy`` section)."""
    point = json.loads((root / "bench.json").read_text())["deploy"]
    rows = [
        [name, f"{point[name]['p50_us']:.0f}", f"{point[name]['p99_us']:.0f}",
         f"{point[name]['max_us']:.0f}"]
        for name in ("numpy", "onnxruntime")
    ]  # fmt: skip
    return table(["runtime (one core, one observation)", "p50 µs", "p99 µs", "max µs"], rows)


def cluster_kind(root: Path) -> str:
    """The Ray scaling note's figures (``root/cluster.json``, ``python -m experiments.cluster
    --measure``): the same tiny sweep locally and on the local cluster."""
    n = json.loads((root / "cluster.json").read_text())
    loads = [x for r in n["rounds"] for x in r["load_before"]]
    times = [r[k] for r in n["rounds"] for k in ("local_s", "cluster_s")]
    rows = [
        ["local sweep (median of rounds)", f"{n['local_s']:.1f} s"],
        [f"{n['nodes']}-node local Ray cluster (median)", f"{n['cluster_s']:.1f} s"],
        ["cluster / local", f"{n['cluster_over_local']:.2f}"],
        ["starting the cluster (once)", f"{n['cluster_start_s']:.1f} s"],
        ["single rounds", f"{min(times):.1f} to {max(times):.1f} s"],
        ["load average before the rounds", f"{min(loads):.1f} to {max(loads):.1f}"],
        ["metrics equal", "yes" if n["metrics_equal"] else "no"],
    ]
    return table(["", "measured"], rows)


def profile_kind(root: Path) -> str:
    """Where one update's time goes (``root/bench.json``'s ``profile`` section, XLA's per-op
    profile by kind: ``experiments.profile_update``)."""
    from experiments.profile_update import CATEGORIES

    point = json.loads((root / "bench.json").read_text())["profile"]
    rows = [
        [name, f"{point['ms_per_update'][name]:.3f}", f"{100 * point['share'][name]:.1f}%"]
        for name in CATEGORIES
    ]
    rows.append(["all operations", f"{point['op_ms_per_update']:.3f}", "100%"])
    header = f"{point['task']}/{point['method']}, one device: what the ops do"
    return table([header, "ms per update", "share of op time"], rows)


def profile_dtypes_kind(root: Path) -> str:
    """One update's time by kind with float32 and with bfloat16 products, side by side
    (``root/profile-quadrotor-<dtype>.json``, written by ``experiments.profile_update --task
    quadrotor --matmul-dtype <dtype> --json ...``), and the wall time of an update."""
    from experiments.profile_update import CATEGORIES

    points = [
        json.loads((root / f"profile-quadrotor-{dtype}.json").read_text()) for dtype in PRODUCTS
    ]
    rows = [
        [name] + [f"{p['ms_per_update'][name]:.3f} ({100 * p['share'][name]:.0f}%)" for p in points]
        for name in CATEGORIES
    ]
    rows.append(["all operations"] + [f"{p['op_ms_per_update']:.3f}" for p in points])
    rows.append(["wall time of an update"] + [f"{p['wall_ms_per_update']:.3f}" for p in points])
    header = f"{points[0]['task']}/{points[0]['method']}, one device: what the ops do"
    return table([header] + [f"{d} products, ms per update (share)" for d in PRODUCTS], rows)


def tried_kind(root: Path) -> str:
    """The two cuts of the update tried against the shipped code, timed side by side in the
    ``profile`` section (``root/bench.json``'s ``profile.alternatives``)."""
    tried = json.loads((root / "bench.json").read_text())["profile"]["alternatives"]
    o, t = tried["optimizer"], tried["twin_critic"]
    rows = [
        [
            "critic's Adam step + Polyak average, µs per step",
            f"{o['optax_us']:.0f} (optax)",
            f"{o['fused_us']:.0f} (one pass per leaf)",
            "bit-identical" if o["bit_identical"] else "differs",
        ],
        [
            "whole update, updates/s",
            f"{t['vmap_updates_per_s']:.0f} (nn.vmap twins)",
            f"{t['unrolled_updates_per_s']:.0f} (unrolled twins)",
            f"critic weights differ by up to {t['max_weight_difference']:.1e} "
            f"after {tried['update_reps']} updates",
        ],
    ]
    return table(["cut tried", "shipped", "tried", "numbers"], rows)


def products_ceiling(mix_gflops: float, update_flops: float) -> float:
    """Seed-steps/s of a loop whose one update per seed-step (``update_flops``) is nothing but
    products running at ``mix_gflops`` GFLOP/s: what XLA's products allow at best."""
    return mix_gflops * 1e9 / update_flops


def peak_kind(root: Path) -> str:
    """The products' rates of ``make bench``'s ``peak`` section: the single products' mix and
    the layer chain at 1, 3 and 8 runs per device (``root/bench.json``, or the JSON file
    ``root``). Where the file has the ``flops`` section too, a last column gives the
    seed-steps/s at which the loop would run if one update's FLOPs all ran at the mix's rate
    and nothing else took time: the ceiling XLA's products put on the loop."""
    path = root if root.suffix == ".json" else root / "bench.json"
    data = json.loads(path.read_text())
    by_devices = data["peak"]["by_devices"]
    update_flops = data.get("flops", {}).get("update_flops")
    runs = sorted({r for v in by_devices.values() for r in v.get("chain_gflops", {})}, key=int)
    rows = [
        [d, f"{v['mix_gflops']:.0f}"]
        + [f"{v['chain_gflops'][r]:.0f}" if r in v.get("chain_gflops", {}) else "" for r in runs]
        + ([f"{products_ceiling(v['mix_gflops'], update_flops):.0f}"] if update_flops else [])
        for d, v in sorted(by_devices.items())
    ]
    header = ["devices", "single products (mix), GFLOP/s"]
    header += [f"layer chain, {r} run(s)/device" for r in runs]
    if update_flops:
        header.append(f"seed-steps/s if one update ({update_flops / 1e6:.0f} MFLOP) ran at the mix")
    return table(header, rows)


PRODUCTS = MATMUL_DTYPES  # float32, then bfloat16: the tables' order


def precision_kind(root: Path) -> str:
    """``make bench-precision``'s rows (``root/precision.json``, or the JSON file ``root``):
    per task, one program with float32 and with bfloat16 products side by side, the loop's
    matmul GFLOP/s, the layer chain's in the same dtype, the hours of the task's Figure 4
    panel (7 methods x 5 seeds at its paper budget) at that rate, and the ratios."""
    from autosafe_jax.config import paper_config

    path = root if root.suffix == ".json" else root / "precision.json"
    section = json.loads(path.read_text())["precision"]
    chain = section.get("chain_gflops") or {}
    rows = []
    for task, numbers in section["tasks"].items():
        panel = 7 * 5 * paper_config(task).total_steps
        for dtype in PRODUCTS:
            point = numbers[dtype]
            rate = point["seed_steps_per_s"]
            rows.append(
                [task, dtype, str(point["seeds"]), f"{rate:.0f}", f"{point['loop_gflops']:.0f}"]
                + [f"{chain[dtype]:.0f}" if dtype in chain else "—", f"{panel / rate / 3600:.1f}"]
            )
        ratio = chain["bfloat16"] / chain["float32"] if len(chain) == 2 else None
        rows.append(
            [task, "bfloat16 / float32", "", f"{numbers['speedup']:.2f}x", ""]
            + [f"{ratio:.2f}x" if ratio else "—", ""]
        )
    header = ["task", "products", "seeds (one program)", "seed-steps/s", "loop matmul GFLOP/s"]
    return table(header + ["layer chain GFLOP/s", "Figure 4 panel at this rate, h"], rows)


def sweep_rate_of(numbers: dict[str, Any], mode: str) -> float:
    """The whole-sweep seed-steps/s of ``mode`` (``grid``, ``single`` or ``grid-<dtype>``) in
    one task's grid section."""
    if mode.startswith("grid-"):
        return numbers["by_dtype"][mode.removeprefix("grid-")]["grid_seed_steps_per_s"]
    return numbers[f"{mode}_seed_steps_per_s"]


def grid_kind(path: Path) -> str:
    """The grid against one method at a time (``make bench``'s ``grid`` section of the JSON
    file ``path``): per task, each program of both sweeps with its runs (padded on the
    devices), compile seconds and seed-steps/s, then each whole sweep's rate and compile
    seconds (its programs' summed) and the grid's ratio to it."""
    section = json.loads(path.read_text())["grid"]
    rows = []
    for task, numbers in section.items():
        modes = [("grid", "grid"), ("single", "one method at a time")]
        modes += [(f"grid-{d}", f"grid, {d} products") for d in numbers.get("by_dtype", {})]
        for mode, how in modes:
            for point in numbers["programs"][mode]:
                names = " + ".join(LABELS.get(m, m) for m in point["methods"])
                runs = f"{point['runs']} ({point['padded_runs']})"
                timing = [f"{point['compile_s']:.1f}", f"{point['seed_steps_per_s']:.0f}"]
                rows.append([task, how, names, runs, *timing])
        for mode, how in modes:
            compile_s = sum(point["compile_s"] for point in numbers["programs"][mode])
            rate = sweep_rate_of(numbers, mode)
            rows.append([task, how, "**whole sweep**", "", f"{compile_s:.1f}", f"**{rate:.0f}**"])
        ratio = f"**{numbers['grid_speedup']:.2f}x**"
        rows.append([task, "grid / one at a time", "", "", "", ratio])
        for dtype, other in numbers.get("by_dtype", {}).items():
            ratio = f"**{other['grid_speedup']:.2f}x**"
            rows.append([task, f"grid in {dtype} / one at a time", "", "", "", ratio])
    header = ["task", "sweep", "program", "runs (padded)", "compile (s)", "seed-steps/s"]
    return table(header, rows)


def layout_kind(path: Path) -> str:
    """How the runs of one program share the cores (the JSON file ``path``, the bench's
    scaling section with ``--scale-task``): per product dtype and runs per program, the
    seed-steps/s, the ratio to the fewest runs of that dtype, and the hours of the task's
    Figure 4 panel (7 methods x 5 seeds at its paper budget) at that rate."""
    from autosafe_jax.config import paper_config

    points = json.loads(path.read_text())["scaling"]
    rows, fewest = [], {}
    for point in sorted(
        points, key=lambda p: (PRODUCTS.index(p.get("matmul_dtype", "float32")), p["seeds"])
    ):
        dtype, rate = point.get("matmul_dtype", "float32"), point["seed_steps_per_s"]
        fewest.setdefault(dtype, rate)
        panel = 7 * 5 * paper_config(point["task"]).total_steps
        rows.append(
            [point["task"], dtype, str(point["seeds"]), str(point["devices"]), f"{rate:.0f}"]
            + [f"{rate / fewest[dtype]:.2f}x", f"{panel / rate / 3600:.1f}"]
        )
    header = ["task", "products", "runs (one program)", "devices", "seed-steps/s"]
    return table(header + ["against the fewest runs", "Figure 4 panel at this rate, h"], rows)


def side_by_side_kind(path: Path) -> str:
    """``make bench``'s ``side-by-side`` section (the JSON file ``path``): per task and layout,
    the seed-steps/s of two runs (a pair of processes: each one's and their sum) and the
    layout's ratio to the two runs as one program."""
    section = json.loads(path.read_text())["side-by-side"]
    rows = []
    for task, numbers in section.items():
        for layout, points in numbers["points"].items():
            each = " + ".join(f"{p['seed_steps_per_s']:.0f}" for p in points)
            ratio = numbers["against_one_program"][layout]
            rows.append(
                [task, layout, each if len(points) > 1 else ""]
                + [f"{numbers['seed_steps_per_s'][layout]:.0f}", f"{ratio:.2f}x"]
            )
    header = ["task", "two runs as", "each process, seed-steps/s", "seed-steps/s"]
    return table(header + ["against one program"], rows)


# The grid measurements the README's speed table shows, each with the same host's peak file.
SPEED_MEASUREMENTS = (
    ("bench.json", "bench.json"),
    ("grid-avx2-pairs.json", "peak-avx2.json"),
    ("grid-avx512.json", "grid-avx512.json"),
)
# XLA's count of each method's update per task, for the measurements whose peak file predates
# the per-method count: a count depends on the jax version and the shapes, not on the host.
METHOD_FLOPS = "method-flops.json"


def method_flops(root: Path, flops: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per task and method, XLA's FLOPs of one update: from a peak file's ``flops`` section,
    or else from ``METHOD_FLOPS`` under ``root``, which must count under the same jax version
    and give the same count for the section's own update (else a one-line error)."""
    if flops.get("method_update_flops"):
        return flops["method_update_flops"]
    counts = json.loads((root / METHOD_FLOPS).read_text())["flops"]
    own = counts["method_update_flops"][flops["task"]][flops["method"]]
    if counts["jax_version"] != flops["jax_version"] or own != flops["update_flops"]:
        raise SystemExit(
            f"{root / METHOD_FLOPS}: counts {flops['task']}/{flops['method']} as {own:.0f} "
            f"FLOPs under jax {counts['jax_version']}; expected {flops['update_flops']:.0f} "
            f"under jax {flops['jax_version']}, as its peak file does"
        )
    return counts["method_update_flops"]


def sweep_flops(counts: dict[str, float], programs: list[dict[str, Any]]) -> float:
    """The mean FLOPs of one update over the runs of a sweep's ``programs`` (each with its
    ``methods`` and ``runs``, the runs split evenly between the methods)."""
    weighted = [(counts[m], p["runs"] / len(p["methods"])) for p in programs for m in p["methods"]]
    return sum(f * n for f, n in weighted) / sum(n for _, n in weighted)


def speed_rows(machine: str, task: str, numbers: dict[str, Any], ceiling: str) -> list[list]:
    """The speed table's rows of one task's grid section: the float32 grid against one method
    at a time, then the grid in each other product dtype against the same float32 sweep."""
    single = f"{numbers['single_seed_steps_per_s']:.0f}"
    rows = [
        [machine, task, "float32", f"{numbers['grid_seed_steps_per_s']:.0f}", single]
        + [f"{numbers['grid_speedup']:.2f}x", f"{numbers['grid_compile_s']:.0f}", ceiling]
    ]
    for dtype, other in numbers.get("by_dtype", {}).items():
        rows.append(
            [machine, task, dtype, f"{other['grid_seed_steps_per_s']:.0f}", single]
            + [f"{other['grid_speedup']:.2f}x", f"{other['grid_compile_s']:.0f}", ""]
        )
    return rows


def speed_kind(root: Path) -> str:
    """The README's speed at a glance, from the ``SPEED_MEASUREMENTS`` files under ``root``:
    per measurement and task, the machine, the whole sweep's seed-steps/s as the grid (per
    product dtype measured) and one method at a time in float32 (measured in the same run),
    their ratio, the grid's compile seconds, and the ceiling XLA's float32 products put on the
    sweep (``products_ceiling`` at the peak file's fastest mix, on however many devices it was
    measured, for the sweep's mean update, ``sweep_flops``)."""
    rows = []
    for grid_file, peak_file in SPEED_MEASUREMENTS:
        data, peak = (json.loads((root / f).read_text()) for f in (grid_file, peak_file))
        meta = data["meta"]
        flags = "+".join(meta.get("cpu_flags") or []) or "flags not recorded"
        machine = f"{meta['cpu']} ({flags}), {meta['when'][:10]}"
        mix = max(v["mix_gflops"] for v in peak["peak"]["by_devices"].values())
        counts = method_flops(root, peak["flops"])
        for task, numbers in data["grid"].items():
            flops = sweep_flops(counts[task], numbers["programs"]["grid"])
            ceiling = f"{products_ceiling(mix, flops):.0f}"
            rows += speed_rows(machine, task, numbers, ceiling)
    header = ["machine (2 cores)", "task", "grid's products", "grid, seed-steps/s"]
    header += ["one method at a time (float32)", "grid / one at a time", "grid compile, s"]
    return table(header + ["ceiling set by XLA's float32 products"], rows)


def within(value: float, values: list[float]) -> str:
    """``yes`` when ``value`` lies in [min, max] of ``values``, else ``no``."""
    return "yes" if min(values) <= value <= max(values) else "no"


def precision_check_kind(root: Path) -> str:
    """The learning check of bfloat16 products: every ``<task>/<method>`` run under ``root``
    (trained with ``matmul_dtype`` bfloat16) beside its float32 run in
    ``root.parent/<task>/<method>`` (the Figure 4 one): ``precision_rows`` for each pair."""
    rows = []
    for run_dir in sorted(d for d in root.glob("*/*") if (d / "metrics.jsonl").exists()):
        rows += precision_rows(root.parent / run_dir.parent.name / run_dir.name, run_dir)
    if not rows:
        raise ValueError(f"no <task>/<method> run under {root}")
    header = ["run", "products", "seeds x steps", "final eval return (mean ± s.e.)"]
    return table(header + ["per-seed range", "training violations"], rows)


def precision_rows(plain: Path, bf16: Path) -> list[list[str]]:
    """A float32 run and its bfloat16 twin: final return (mean, per-seed range) and
    violations of each, then whether the bfloat16 run's mean return and mean violations per
    seed lie in the float32 seeds' range; it also names any configuration field the two
    differ in besides ``matmul_dtype``, and says when the bfloat16 run is unfinished."""
    from autosafe_jax.config import read_run_config

    ref, new = summarise(plain), summarise(bf16)
    dtypes = (ref["matmul_dtype"], new["matmul_dtype"])
    if dtypes != PRODUCTS:
        raise ValueError(f"{plain} and {bf16} trained with {dtypes}, expected {PRODUCTS}")
    configs = [read_run_config(d) for d in (plain, bf16)]
    other = [f for f in configs[0].differences(configs[1]) if f != "matmul_dtype"]
    places = decimals([ref["final_return"], new["final_return"]])
    name = f"{plain.parent.name}/{LABELS.get(plain.name, plain.name)}"
    rows = []
    for dtype, n in zip(PRODUCTS, (ref, new), strict=True):
        finals = n["final_returns"]
        rows.append(
            [name, dtype if n["finished"] else f"{dtype} (unfinished)"]
            + [f"{n['seeds']} x {steps_text(n['steps'])}"]
            + [mean_se(n["final_return"], n["final_return_se"], n["seeds"], places)]
            + [f"{number(min(finals), places)} – {number(max(finals), places)}"]
            + [violations_text(n["violations"], n["violations_per_seed"])]
        )
    per_seed = [float(v) for v in ref["violations_per_seed"]]
    note = f"; the configurations also differ in {', '.join(other)}" if other else ""
    verdict = [
        "",
        "bfloat16 within float32's seeds",
        "",
        within(new["final_return"], ref["final_returns"]),
    ]
    return rows + [verdict + ["", within(new["violations"] / new["seeds"], per_seed) + note]]


def at_step(run_dir: Path, step: int) -> dict:
    """One run's evaluation return (mean, s.e., seeds) after the chunk ending at ``step`` and its
    training violations up to then (total and per seed); a ``ValueError`` if it never got there."""
    from experiments.plot import load_curves, mean_and_error

    curves = load_curves(run_dir)
    steps = curves["step"][0] if curves else []
    if step not in steps:
        raise ValueError(f"{run_dir} has no evaluation at step {step} (it has {list(steps)})")
    col = list(steps).index(step)
    ret, vio = curves["eval_return"][:, : col + 1], curves["train_violations"][:, col]
    return {
        "seeds": ret.shape[0],
        "return": float(ret[:, -1].mean()),
        "return_se": float(mean_and_error(ret)[1][-1]),
        "violations": int(vio.sum()),
        "violations_per_seed": [int(x) for x in vio],
    }


def plant_text(config: dict) -> str:
    """The plant a run trained on: its environment overrides, drawn per episode, or nominal."""
    if config.get("randomise_plant"):
        return "drawn per episode from the range"
    overrides = config.get("env_overrides") or []
    return ", ".join(f"{k}={v:g}" for k, v in overrides) if overrides else "nominal (the model's)"


def mismatch_kind(root: Path) -> str:
    """Runs of one task on plants other than the model's (``<results>/mismatch/<task>/``): per
    plant, method and envelope, the return at the shared budget and the training violations;
    on the nominal plant also the task's Figure 4 run of the same method at the same step."""
    from autosafe_jax.methods import get_method

    runs = [p for p in root.iterdir() if (p / "metrics.jsonl").exists()] if root.is_dir() else []
    if not runs:
        raise ValueError(f"no run under {root} has metrics.jsonl")
    configs = {p: json.loads((p / "config.json").read_text()) for p in runs}
    steps = min(summarise(p)["steps"] for p in runs)
    order = list(LABELS)

    def rank(p: Path) -> tuple:
        c = configs[p]
        nominal_plant = not c.get("env_overrides") and not c.get("randomise_plant")
        method = order.index(c["method"]) if c["method"] in order else len(order)
        return (nominal_plant, plant_text(c), method, bool(c.get("robust_envelope")))

    rows, stats = [], []
    for p in sorted(runs, key=rank):
        c = configs[p]
        envelope = "robust" if c.get("robust_envelope") else "nominal"
        if not get_method(c["method"]).needs_envelope:
            envelope = "none (model-free)"
        rows.append((plant_text(c), LABELS.get(c["method"], c["method"]), envelope))
        stats.append(at_step(p, steps))
        figure4 = root.parent.parent / root.name / c["method"]
        if (
            plant_text(c).startswith("nominal")
            and c.get("robust_envelope")
            and (figure4 / "metrics.jsonl").exists()
        ):
            rows.append((plant_text(c), rows[-1][1], "nominal (Figure 4 run)"))
            stats.append(at_step(figure4, steps))
    places = decimals([s["return"] for s in stats])
    body = [
        [
            *row,
            mean_se(s["return"], s["return_se"], s["seeds"], places),
            violations_text(s["violations"], s["violations_per_seed"]),
        ]
        for row, s in zip(rows, stats, strict=True)
    ]
    seeds = stats[0]["seeds"]
    header = [
        "plant",
        "method",
        "envelope",
        f"eval return after {steps_text(steps)} steps, {seeds} seeds",
        "training episodes ended by a violation (per seed)",
    ]
    return table(header, body)


def safe_controller_kind(root: Path) -> str:
    """The safe controller alone on the range's plants and on the nominal plant, nominal
    against robust envelope (``root/safe_controller.json``, from ``experiments.mismatch``)."""
    result = json.loads((root / "safe_controller.json").read_text())
    rows = []
    for task, r in result.items():
        plants = len(r["nominal"]["plants"])
        for kind in ("nominal", "robust"):
            k = r[kind]
            rows.append(
                [
                    task,
                    kind,
                    f"{k['plants_violated']} of {plants} ({r['corners']} corners)",
                    f"{k['violating_starts']} of {plants * r['starts']}",
                    f"{k['largest_risk']:.2f}",
                    f"{k['nominal_plant']['violating_starts']} of {r['starts']}, "
                    f"{k['nominal_plant']['largest_risk']:.2f}",
                ]
            )
    header = [
        "task",
        "envelope",
        "plants with a violation",
        "closed loops ending in a violation",
        "largest e'Pe",
        "nominal plant: closed loops ending in a violation, largest e'Pe",
    ]
    return table(header, rows)


KINDS: dict[str, Callable[[Path], str]] = {
    "summary": summary_kind,
    "curve": curve_kind,
    "timing": timing_kind,
    "intervention": intervention_kind,
    "runs": runs_kind,
    "deploy": deploy_kind,
    "latency": latency_kind,
    "cluster": cluster_kind,
    "profile": profile_kind,
    "peak": peak_kind,
    "tried": tried_kind,
    "profile-dtypes": profile_dtypes_kind,
    "precision": precision_kind,
    "layout": layout_kind,
    "grid": grid_kind,
    "speed": speed_kind,
    "side-by-side": side_by_side_kind,
    "precision-check": precision_check_kind,
    "mismatch": mismatch_kind,
    "safe-controller": safe_controller_kind,
}


def render(results: Path, source: str, kind: str) -> str:
    """The Markdown table ``kind`` of ``results/source``, ending with a newline."""
    if kind not in KINDS:
        raise ValueError(f"unknown table kind {kind!r}; valid: {', '.join(KINDS)}")
    return KINDS[kind](results / source)


def refresh(text: str, results: Path, where: str = "text") -> str:
    """``text`` with every generated block recomputed from ``results``."""
    if len(OPENING.findall(text)) != len(BLOCK.findall(text)):
        raise ValueError(f"{where}: a '<!-- table:...' marker has no '<!-- /table -->' after it")

    def replace(match: re.Match) -> str:
        try:
            body = render(results, match["source"], match["kind"])
        except ValueError as error:
            line = text.count("\n", 0, match.start()) + 1
            raise ValueError(f"{where} line {line}: {error}") from None
        return f"<!-- table:{match['source']}:{match['kind']} -->\n{body}<!-- /table -->"

    return BLOCK.sub(replace, text)


def stale_blocks(text: str, results: Path, where: str = "text") -> list[str]:
    """``source:kind`` of every block in ``text`` whose table differs from the data."""
    fresh = BLOCK.finditer(refresh(text, results, where))
    return [
        f"{old['source']}:{old['kind']}"
        for old, new in zip(BLOCK.finditer(text), fresh, strict=True)
        if old["body"] != new["body"]
    ]


def documents(repo: Path) -> list[Path]:
    """README.md and every Markdown page under docs/ (not the data under docs/results/)."""
    docs = repo / "docs"
    pages = [p for p in sorted(docs.rglob("*.md")) if p.relative_to(docs).parts[0] != "results"]
    return [repo / "README.md", *pages]


def rewrite_tables(repo: Path, results: Path) -> list[Path]:
    """Rewrite every stale generated block of ``documents(repo)``; returns the files changed."""
    changed = []
    for path in documents(repo):
        text = path.read_text()
        new = refresh(text, results, str(path))
        if new != text:
            data = new.encode()
            atomic_write(path, lambda f, data=data: f.write(data))
            changed.append(path)
    return changed


def check_only(task: str, roots: list[Path], names: list[str] | None) -> None:
    """``--only``: a one-line error, before anything is written, for each named run that no
    ``<root>/<task>/`` holds with ``metrics.jsonl``."""
    found = {
        run.name
        for root in roots
        if (root / task).is_dir()
        for run in (root / task).iterdir()
        if (run / "metrics.jsonl").exists()
    }
    if names and (missing := sorted(set(names) - found)):
        where = ", ".join(str(r / task) for r in roots)
        raise SystemExit(
            f"error: --only {', '.join(missing)}: no such run with metrics.jsonl under {where} "
            f"(found: {', '.join(sorted(found)) or 'none'})"
        )


def build_parser() -> argparse.ArgumentParser:
    """The CLI."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.publish",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", help="task whose sweep results to publish")
    parser.add_argument(
        "--runs",
        action="append",
        help="sweep output root (default: runs/); repeat it to merge a sweep run in seed groups "
        "(--runs runs/seed0 --runs runs/seed2 ...) into one run per method",
    )
    parser.add_argument(
        "--only",
        action="append",
        metavar="RUN",
        help="publish only this run directory (e.g. autosafe; repeatable): a method whose "
        "seed groups are all there, while another method's are not",
    )
    parser.add_argument("--to", default="docs/results", help="destination root (docs/results)")
    parser.add_argument("--images", default="docs/images", help="figure directory (docs/images)")
    parser.add_argument(
        "--no-figure",
        action="store_true",
        help="copy the files and print the table only (e.g. a seed group's runs kept for merging)",
    )
    parser.add_argument(
        "--tables-only",
        action="store_true",
        help="copy nothing: rewrite the generated tables of README.md and docs/ from --to",
    )
    parser.add_argument(
        "--check", action="store_true", help="with --tables-only: write nothing, exit 1 if stale"
    )
    parser.add_argument("--repo", default=".", help="where README.md and docs/ are (default .)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: publish one task's results, or (``--tables-only``) rewrite the docs' tables."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.tables_only:
        return tables_main(Path(args.repo), Path(args.to), args.check)
    if args.task is None:
        parser.error("--task is required (or --tables-only)")
    try:
        roots = [Path(r) for r in args.runs or ["runs"]]
        check_only(args.task, roots, args.only)
        published = publish_task(args.task, roots, Path(args.to), args.only)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    from experiments.plot import methods_with_results, plot_runs, plot_task

    root = Path(args.to) / args.task
    if args.no_figure:
        figure, summary = None, runs_kind(root)
    elif methods_with_results(root):
        figure = plot_task(args.task, args.to, Path(args.images) / f"figure4_{args.task}.png")
        summary = curve_kind(root)
    else:  # only variants (e.g. the runs on mismatched plants): every run in one figure
        name = f"{Path(args.to).name}_{args.task}.png"
        figure = plot_runs(root, Path(args.images) / name, args.task)
        summary = mismatch_kind(root)
    for method, finished in published.items():
        state = "finished" if finished else "NOT finished (partial curves)"
        print(f"{args.task}/{method}: {state}", file=sys.stderr)
    print(summary, file=sys.stderr)
    figure = None if figure is None else str(figure)
    print(json.dumps({"task": args.task, "methods": published, "figure": figure}))
    return 0


def tables_main(repo: Path, results: Path, check: bool) -> int:
    """``--tables-only``: rewrite (or with ``check`` only list) the stale tables."""
    try:
        if check:
            stale = {
                str(p): s for p in documents(repo) if (s := stale_blocks(p.read_text(), results))
            }
            for path, blocks in stale.items():
                print(f"{path}: stale table(s) {', '.join(blocks)}", file=sys.stderr)
            return 1 if stale else 0
        for path in rewrite_tables(repo, results):
            print(f"rewrote the tables of {path}", file=sys.stderr)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
