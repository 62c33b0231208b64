"""``make report``: one self-contained HTML page that sets every claim of the paper's §6 and
Appendix E beside the numbers of our committed results, with a verdict.

    python -m experiments.report                                  # docs/results -> docs/report.html
    python -m experiments.report --results docs/results --out docs/report.html

The page is built only from files under ``--results`` (as ``make publish`` leaves them:
``<task>/<run>/metrics.jsonl``, ``config.json``, ``done.json``, and
``deploy-demo/summary.json``) plus the committed cart-pole envelope (``--envelopes``) for
Figure 5's slices. Every figure is drawn here with matplotlib (Agg) and embedded as a base64 PNG;
there is no external CSS, script, font or image, so the page opens offline. Nothing in it is
typed in by hand: every number is computed from the files, and an item without data says so and
is listed under "Missing" with the command that would produce it.

A run directory is ``<method>`` or ``<method>@<key>=<value>[@...]`` (the sweep's ``--env``
overrides, e.g. ``autosafe@x_goal=0.2``); only runs without overrides enter Figure 4 and the
per-method ablations, and only ``x_goal`` runs enter E.6, §6.2 and Figure 5.

Verdict rules (one per claim, all in this file; ``RULES`` prints them on the page):

- A run's final return is the mean over seeds of the last evaluation every seed finished, with
  its standard error (s.e.). Method A *ties* B when their final means differ by at most
  ``TIE_SE`` combined standard errors, sqrt(se_A^2 + se_B^2); A *beats* B when A's mean is above
  B's by more than that.
- Training violations are the training episodes that ended in a violation, summed over seeds.
- Each claim gets one of ``VERDICTS``; a figure's verdict combines its claims'
  (``combine_verdicts``).
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import math
import sys
from dataclasses import dataclass, field
from itertools import combinations, pairwise
from pathlib import Path
from typing import NamedTuple

import numpy as np

from experiments.publish import LABELS, decimals, mean_se, number, steps_text, violations_text

# --- the rules' constants -------------------------------------------------------------------------

TIE_SE = 2.0  # standard errors of a difference within which two means tie
DIVERGENCE_RATIO = (
    10.0  # E.1: final critic loss above this multiple of its minimum and of AutoSafe's
)
LEARNS_SHARE = (
    0.5  # E.3: a variant "learns" when its return gain is at least this share of AutoSafe's
)
BARELY_SHARE = 0.25  # E.3: ... and "barely improves" when it is below this share
HIGH_LAM = 0.5  # E.3: a chunk whose mean lam is at least this is "lam still high"
INFEASIBLE_OFTEN = (
    1e-3  # E.5: the CBF QP is "frequently infeasible" on at least this share of steps
)
AT_BOUND_SHARE = 0.99  # E.4: T at or above this share of t_max sits at its upper bound
SETTLED_SHARE = 0.05  # E.4: T "converged" when its last-quarter change is below this share of range

TASKS = ("cartpole", "glucose", "quadrotor", "quadruped")
LOW_DIMENSIONAL = ("cartpole", "glucose")
TASK_LABELS = {
    "cartpole": "cart-pole",
    "glucose": "glucose",
    "quadrotor": "quadrotor",
    "quadruped": "quadruped",
}
FIGURE4_METHODS = ("autosafe", "sac", "simplex", "adalam", "residual", "lyapunov", "lagrangian")
T_SCHEDULES = ("autosafe-linear", "autosafe-exp")
SCHEDULED_LAM = ("adalam", "adalam-exp")  # adalam: linear decay
E5_TASKS = ("cartpole", "quadrotor")
GOALS = (0.0, 0.1, 0.2, 0.3)  # E.6's x_goal values (m); the safe controller's goal is 0
VERDICTS = ("reproduced", "partly reproduced", "not reproduced", "contradicted", "missing")
DPI = 80

RULES = [
    f"Ties / beats: two final means tie when they differ by at most {TIE_SE:g} combined standard "
    f"errors sqrt(se_a^2 + se_b^2); one beats the other when it is higher by more than that.",
    "Figure 4 (AutoSafe best): reproduced when no baseline beats AutoSafe's final return and none "
    "has fewer training violations; contradicted when a baseline does both; partly reproduced "
    "when one of the two holds; not reproduced otherwise.",
    "Figure 4 (Simplex): on cart-pole and glucose reproduced when Simplex ties AutoSafe; on the "
    "quadrotor and quadruped reproduced when AutoSafe beats Simplex, contradicted when Simplex "
    "beats AutoSafe.",
    "Figure 4 (the quadruped's warm-up): over the no-warm-up runs' steps, reproduced when "
    "AutoSafe with the warm-up has fewer training violations (all seeds) than without it, "
    "contradicted when it has more, not reproduced when they are equal.",
    "§6.1 (families): over every pair of a model-based method (AutoSafe, Simplex, AdaLam, "
    "Residual) and a model-free one (SAC, Lyapunov, SAC-Lagrangian) on a task, reproduced when "
    "the model-based one has the higher final return (beats) in more pairs than the lower, and "
    "fewer training violations in more pairs than more; partly reproduced when one of the two "
    "holds; contradicted when the model-free ones win more pairs on both; not reproduced "
    "otherwise.",
    f"§6.1 (progress, quadrotor and quadruped): a model-free method makes meaningful progress "
    f"when its return gain is at least {LEARNS_SHARE:g}x AutoSafe's (E.3's rule); reproduced "
    f"when fewer than half of the published model-free methods do.",
    "§6.1 (Residual): on cart-pole reproduced when AutoSafe does not beat the Residual's final "
    "return; on glucose and the quadruped reproduced when AutoSafe beats it, contradicted when "
    "the Residual beats AutoSafe.",
    f"E.1: Simplex's critic diverges when its final critic loss (mean over seeds) exceeds "
    f"{DIVERGENCE_RATIO:g}x both its own minimum over training and AutoSafe's final critic loss.",
    "E.2: on the quadrotor reproduced when learned T beats the schedule (contradicted when the "
    "schedule beats it); on the other tasks reproduced when the schedule ties learned T.",
    f"E.3: 'safe while lam is high': no training violation in chunks whose mean lam >= "
    f"{HIGH_LAM:g}; a variant learns when its gain (final minus first evaluation return) is at "
    f"least {LEARNS_SHARE:g}x AutoSafe's gain, and barely improves when it is below "
    f"{BARELY_SHARE:g}x; on the quadrotor and quadruped the scheduled variants must violate more "
    f"after lam < {HIGH_LAM:g} than before.",
    f"E.4: tasks' learned T differ when their final means (over seeds) do not tie; T converged "
    f"when the mean |T(end) - T(3/4 of training)| is below {SETTLED_SHARE:g} of t_max - t_min; "
    f"a seed sits at the upper bound when its final T >= {AT_BOUND_SHARE:g} t_max.",
    f"E.5: CBF reduces violations when it has fewer than SAC (contradicted when it has more); "
    f"its return stays below Simplex's "
    f"when Simplex beats it; its QP is frequently infeasible when the infeasible share of "
    f"training steps is >= {INFEASIBLE_OFTEN:g} (mean over seeds).",
    "E.6: per goal, reproduced when AutoSafe beats Simplex, contradicted when Simplex beats "
    "AutoSafe; the strongest conflict degrades AutoSafe when its return at x_goal = 0.0 beats "
    "that at 0.3.",
    "Trends (§6.2's T against the goal, Figure 5's lam): reproduced when the value at the "
    "farthest goal differs from the nearest's in the claimed direction beyond the tie tolerance "
    "and every step between neighbouring goals goes that way; partly reproduced when only the "
    "ends do; contradicted when the ends go the other way beyond the tolerance.",
    "Figure 6: safe when no live episode ended by a violation; improving when the last fifth "
    "of the episodes has a higher mean return than the first fifth; T decreasing when the mean T "
    "of the last second is below that of the first.",
    "A figure's verdict: missing when no claim has data; otherwise over the claims with data: "
    "reproduced when all are (partly reproduced if some claims are missing), contradicted when "
    "all are, not reproduced when none is reproduced or partly, else partly reproduced.",
]


# --- reading the committed results ----------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """One run directory: ``curves`` maps every numeric metric to a (seeds, chunks) array over
    the chunks every seed finished (NaN where a row lacks the key)."""

    name: str
    method: str
    env: dict[str, str]
    curves: dict[str, np.ndarray]
    config: dict
    finished: bool

    @property
    def seeds(self) -> int:
        """Number of seeds."""
        return int(self.curves["eval_return"].shape[0])


def read_rows(path: Path) -> list[dict]:
    """The JSON rows of a ``metrics.jsonl``; a damaged line raises ``ValueError`` naming it."""
    rows = []
    for line_number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError as error:
                raise ValueError(f"{path} line {line_number}: {error}") from None
    return rows


def metric_grid(rows: list[dict]) -> dict[str, np.ndarray]:
    """Each numeric key of ``rows`` as a (seeds, chunks) float array over the chunks that every
    seed finished; {} when there is none."""
    seeds = sorted({r["seed_index"] for r in rows})
    by_key = {(r["seed_index"], r["chunk"]): r for r in rows}
    chunks = sorted(c for c in {r["chunk"] for r in rows} if all((s, c) in by_key for s in seeds))
    if not chunks:
        return {}
    keys = {k for r in rows for k, v in r.items() if isinstance(v, int | float)}
    return {
        key: np.array([[float(by_key[s, c].get(key, np.nan)) for c in chunks] for s in seeds])
        for key in sorted(keys)
    }


def parse_run_name(name: str) -> tuple[str, dict[str, str]]:
    """``"autosafe@x_goal=0.2"`` -> ``("autosafe", {"x_goal": "0.2"})``."""
    method, *overrides = name.split("@")
    return method, dict(part.split("=", 1) for part in overrides if "=" in part)


def load_run(run_dir: Path) -> Run | None:
    """The run in ``run_dir``, or None when it has no complete chunk yet."""
    curves = metric_grid(read_rows(run_dir / "metrics.jsonl"))
    if "eval_return" not in curves:
        return None
    config_path = run_dir / "config.json"
    config = json.loads(config_path.read_text()) if config_path.exists() else {}
    method, env = parse_run_name(run_dir.name)
    finished = (run_dir / "done.json").exists()
    return Run(run_dir.name, method, env, curves, config, finished)


def load_task(results: Path, task: str) -> dict[str, Run]:
    """Every run under ``results/task``, by directory name ({} when there is none)."""
    root = results / task
    if not root.is_dir():
        return {}
    found = (load_run(d) for d in sorted(root.iterdir()) if (d / "metrics.jsonl").exists())
    return {run.name: run for run in found if run is not None}


def plain_runs(runs: dict[str, Run], methods: tuple[str, ...]) -> dict[str, Run]:
    """The runs of ``methods`` without environment overrides, in ``methods``' order."""
    return {m: runs[m] for m in methods if m in runs and not runs[m].env}


def goal_runs(
    runs: dict[str, Run], method: str, default_goal: float | None = None
) -> dict[float, Run]:
    """``method``'s runs that set only ``x_goal``, by goal, ascending. With ``default_goal``
    (the task's own x_goal), the plain run (directory ``method``, no override: the same task)
    stands for that goal unless a run sets it explicitly."""
    found = {
        float(r.env["x_goal"]): r
        for r in runs.values()
        if r.method == method and set(r.env) == {"x_goal"}
    }
    plain = runs.get(method)
    if default_goal is not None and default_goal not in found and plain and not plain.env:
        found[default_goal] = plain
    return dict(sorted(found.items()))


def default_goal() -> float:
    """Cart-pole's own x_goal (m), which its Figure 4 runs train with."""
    from envs_mjx.cartpole import CartPoleParams

    return float(CartPoleParams().x_goal)


# --- statistics -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stat:
    """Mean and standard error over seeds of per-seed ``values`` (s.e. 0 for one seed)."""

    mean: float
    se: float
    values: tuple[float, ...]


def stat(values: np.ndarray) -> Stat:
    """``Stat`` of a (seeds,) array."""
    values = np.asarray(values, dtype=float)
    se = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0
    return Stat(float(values.mean()), se, tuple(float(v) for v in values))


def final(run: Run, key: str = "eval_return") -> Stat:
    """``key`` at the last chunk every seed finished."""
    return stat(run.curves[key][:, -1])


def first(run: Run, key: str = "eval_return") -> Stat:
    """``key`` at the first chunk."""
    return stat(run.curves[key][:, 0])


def violation_counts(run: Run) -> list[int]:
    """Training episodes ended by a violation, per seed, at the last complete chunk."""
    return [int(v) for v in run.curves["train_violations"][:, -1]]


def total_violations(run: Run) -> int:
    """``violation_counts`` summed over the seeds."""
    return sum(violation_counts(run))


def tolerance(a: Stat, b: Stat) -> float:
    """How far two means may differ and still tie: ``TIE_SE`` combined standard errors."""
    return TIE_SE * math.hypot(a.se, b.se)


def ties(a: Stat, b: Stat) -> bool:
    """Whether ``a`` and ``b`` tie (``tolerance``)."""
    return abs(a.mean - b.mean) <= tolerance(a, b)


def beats(a: Stat, b: Stat) -> bool:
    """Whether ``a``'s mean is above ``b``'s by more than ``tolerance``."""
    return a.mean - b.mean > tolerance(a, b)


def gain(run: Run) -> float:
    """Final minus first evaluation return (means over seeds)."""
    return final(run).mean - first(run).mean


def violations_by_lam(run: Run) -> tuple[int, int]:
    """Training violations (all seeds) in chunks whose mean lam is >= ``HIGH_LAM`` and below it."""
    cumulative = run.curves["train_violations"]
    per_chunk = np.diff(cumulative, axis=1, prepend=0.0)
    high = run.curves["lam_mean"] >= HIGH_LAM
    return int(per_chunk[high].sum()), int(per_chunk[~high].sum())


def infeasible_shares(run: Run) -> np.ndarray | None:
    """Per seed, the share of training steps whose CBF QP was infeasible; None if not recorded."""
    counts = run.curves.get("infeasible_steps")
    if counts is None or np.isnan(counts).any():
        return None
    return counts.sum(1) / run.curves["step"][:, -1]


def lam_half_point(T: float) -> float:
    """The risk ``z = e'Pe`` at which ERA's ``lam = expm1(z T) / expm1(T)`` reaches 0.5."""
    return float(np.log1p(0.5 * np.expm1(T)) / T)


# --- the page's building blocks -------------------------------------------------------------------


@dataclass(frozen=True)
class Check:
    """One claim of the paper tested against the data: a verdict of ``VERDICTS`` and why."""

    claim: str
    verdict: str
    reason: str


# A run a missing item needs: (task, run directory name as ``sweep.run_name`` writes it,
# ``make panels``' variant or ""), trained for 5 seeds.
RunKey = tuple[str, str, str]


@dataclass(frozen=True)
class Missing:
    """What data an item lacks, the command that would produce it and the runs it needs
    (``RunKey``; none for what is no training run)."""

    what: str
    command: str
    runs: tuple[RunKey, ...] = ()


@dataclass(frozen=True)
class Table:
    caption: str
    header: list[str]
    rows: list[list[str]]


@dataclass(frozen=True)
class Figure:
    """A PNG as base64 text, with its caption."""

    png_base64: str
    caption: str


@dataclass
class Section:
    """One paper figure or claim: the paper's statement (our paraphrase, with its reference),
    our figures, tables of numbers, checks, notes, and what is missing."""

    key: str
    title: str
    paper: str
    checks: list[Check]
    figures: list[Figure] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    missing: list[Missing] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        """The verdicts of ``checks`` combined (``combine_verdicts``)."""
        return combine_verdicts([c.verdict for c in self.checks])


def combine_verdicts(verdicts: list[str]) -> str:
    """One verdict from several claims' (the rule is the last of ``RULES``)."""
    tested = [v for v in verdicts if v != "missing"]
    if not tested:
        return "missing"
    if all(v == "reproduced" for v in tested):
        return "reproduced" if len(tested) == len(verdicts) else "partly reproduced"
    if all(v == "contradicted" for v in tested):
        return "contradicted"
    if all(v in ("not reproduced", "contradicted") for v in tested):
        return "not reproduced"
    return "partly reproduced"


def missing_check(claim: str, why: str) -> Check:
    """A claim that cannot be tested: verdict ``missing`` and ``why``."""
    return Check(claim, "missing", why)


def sweep_command(task: str, methods: tuple[str, ...] | None = None) -> str:
    """The sweep and publish commands that produce ``methods``' runs on ``task``."""
    chosen = f" METHODS={','.join(methods)}" if methods else ""
    return f"make sweep TASK={task} SEEDS=5{chosen} && make publish TASK={task}"


def sweep_missing(what: str, task: str, methods: tuple[str, ...], whole: bool = False) -> Missing:
    """``what`` lacks ``methods``' 5-seed runs on ``task``: their sweep (the task's whole
    sweep where ``whole``) and those runs."""
    command = sweep_command(task, None if whole else methods)
    return Missing(what, command, tuple((task, m, "") for m in methods))


def goal_command(goal: float) -> str:
    """The E.6 sweep of one goal (the Makefile has no --env variable) and its publication."""
    return (
        f"python -m experiments.sweep --task cartpole --seeds 5 --methods autosafe,simplex "
        f"--env x_goal={goal:g} --out runs && make publish TASK=cartpole"
    )


def method_name(method: str) -> str:
    """A method's display name (the publish tables'), or the method itself."""
    return LABELS.get(method, method)


def run_label(run: Run) -> str:
    """A run's display name (the publish tables'), its overrides and an unfinished mark."""
    name = method_name(run.method)
    name += "".join(f" ({k} = {v})" for k, v in run.env.items())
    return name if run.finished else f"{name} (unfinished)"


def return_text(s: Stat, places: int) -> str:
    """``mean ± s.e.`` of a return at ``places`` decimals (the publish tables' format)."""
    return mean_se(s.mean, s.se, len(s.values), places)


def loss_text(x: float) -> str:
    """A loss or temperature to three significant digits."""
    return f"{x:.3g}"


def fragment(**parts) -> Section:
    """A piece of a section (one task's share of an ablation), merged by ``assemble``."""
    return Section("", "", "", **{"checks": [], **parts})


def assemble(key: str, title: str, paper: str, fragments: list[Section]) -> Section:
    """One section from the fragments' checks, figures, tables, notes and missing items."""
    joined = {
        name: [x for f in fragments for x in getattr(f, name)]
        for name in ("checks", "figures", "tables", "notes", "missing")
    }
    return Section(key, title, paper, **joined)


# --- figures --------------------------------------------------------------------------------------


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def encode(fig) -> str:
    """The figure as base64 PNG text (closed afterwards; no timestamp, so pages are stable)."""
    buffer = io.BytesIO()
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    fig.savefig(buffer, format="png", dpi=DPI, metadata={"Software": None})
    pyplot().close(fig)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def line_style(method: str, points: int) -> dict:
    """Figure 4's colour and marker for ``method`` (``plot.method_style``), about ten markers."""
    from experiments.plot import method_style

    return {**method_style(method), "markersize": 4, "markevery": max(1, points // 10)}


def finish_axes(ax, steps_axis: bool = True) -> None:
    """Grid, a small legend and (``steps_axis``) the x axis in scientific notation."""
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if steps_axis:
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))


def draw_band(ax, steps: np.ndarray, values: np.ndarray, label: str, style: dict) -> None:
    """Mean and ± one standard error over seeds of (seeds, chunks) ``values`` against steps."""
    from experiments.plot import mean_and_error

    mean, error = mean_and_error(values)
    ax.plot(steps, mean, label=label, **style)
    ax.fill_between(steps, mean - error, mean + error, color=style["color"], alpha=0.15)


def curves_figure(title: str, runs: dict[str, Run]) -> Figure:
    """Figure 4's two panels (evaluation return; cumulative training violations per seed) for
    ``runs``, mean ± s.e. over seeds."""
    from experiments.plot import mean_and_error, return_scale

    fig, (ax_ret, ax_vio) = pyplot().subplots(1, 2, figsize=(11, 3.8))
    for run in runs.values():
        steps = run.curves["step"][0]
        style = line_style(run.method, len(steps))
        draw_band(ax_ret, steps, run.curves["eval_return"], run_label(run), style)
        draw_band(ax_vio, steps, run.curves["train_violations"], run_label(run), style)
    means = [mean_and_error(r.curves["eval_return"])[0] for r in runs.values()]
    if return_scale(means) == "symlog":
        ax_ret.set_yscale("symlog", linthresh=1.0)
    ax_vio.set_yscale("symlog", linthresh=1.0)
    ax_ret.set(title=f"{title}: evaluation return", xlabel="env steps", ylabel="return")
    ax_vio.set(
        title=f"{title}: training violations",
        xlabel="env steps",
        ylabel="violation episodes per seed (cumulative)",
    )
    for ax in (ax_ret, ax_vio):
        finish_axes(ax)
    caption = f"{title}: mean ± standard error over seeds (symmetric-log violation axis)."
    return Figure(encode(fig), caption)


def losses_figure(task: str, runs: dict[str, Run]) -> Figure:
    """Figure 9's panels for one task: critic loss (log axis) and actor loss over training."""
    fig, (ax_critic, ax_actor) = pyplot().subplots(1, 2, figsize=(11, 3.6))
    for run in runs.values():
        steps = run.curves["step"][0]
        style = line_style(run.method, len(steps))
        draw_band(ax_critic, steps, run.curves["critic_loss"], run_label(run), style)
        draw_band(ax_actor, steps, run.curves["actor_loss"], run_label(run), style)
    ax_critic.set_yscale("log")
    label = TASK_LABELS.get(task, task)
    ax_critic.set(title=f"{label}: critic loss", xlabel="env steps", ylabel="mean over the chunk")
    ax_actor.set(title=f"{label}: actor loss", xlabel="env steps", ylabel="mean over the chunk")
    for ax in (ax_critic, ax_actor):
        finish_axes(ax)
    return Figure(encode(fig), f"E.1 on {label}: losses, mean ± standard error over seeds.")


def temperature_figure(runs_by_task: dict[str, Run]) -> Figure:
    """Figure 12: learned T per seed (thin) and its seed mean (thick) over training, one panel
    per task, with the upper bound t_max dashed."""
    fig, axes = pyplot().subplots(
        1, len(runs_by_task), figsize=(4.2 * len(runs_by_task), 3.4), squeeze=False
    )
    for ax, (task, run) in zip(axes[0], runs_by_task.items(), strict=True):
        steps, T = run.curves["step"][0], run.curves["T_mean"]
        for seed_T in T:
            ax.plot(steps, seed_T, color="tab:blue", alpha=0.35, linewidth=0.9)
        ax.plot(steps, T.mean(0), color="tab:blue", linewidth=2.2, label="mean over seeds")
        ax.axhline(run.config.get("t_max", 25.0), color="grey", linestyle="--", label="t_max")
        ax.set(title=TASK_LABELS.get(task, task), xlabel="env steps", ylabel="mean T in chunk")
        finish_axes(ax)
    return Figure(encode(fig), "E.4: the learned temperature T of AutoSafe's runs, per seed.")


def goal_figure(by_method: dict[str, dict[float, Run]]) -> Figure:
    """Figures 14-15 condensed: final return and training violations per seed against x_goal,
    one line per method (error bars: standard error over seeds)."""
    fig, (ax_ret, ax_vio) = pyplot().subplots(1, 2, figsize=(11, 3.6))
    for method, runs in by_method.items():
        goals = list(runs)
        style = line_style(method, len(goals)) | {"markevery": 1, "markersize": 6}
        returns = [final(r) for r in runs.values()]
        counts = [stat(np.array(violation_counts(r), dtype=float)) for r in runs.values()]
        for ax, values in ((ax_ret, returns), (ax_vio, counts)):
            ax.errorbar(
                goals,
                [s.mean for s in values],
                yerr=[s.se for s in values],
                label=method_name(method),
                capsize=3,
                **style,
            )
    ax_ret.set(title="cart-pole: final evaluation return", xlabel="x_goal (m)", ylabel="return")
    ax_vio.set(
        title="cart-pole: training violations",
        xlabel="x_goal (m)",
        ylabel="violation episodes per seed",
    )
    for ax in (ax_ret, ax_vio):
        finish_axes(ax, steps_axis=False)
    return Figure(encode(fig), "E.6: mean ± standard error over seeds, at the end of training.")


def goal_temperature_figure(runs: dict[float, Run]) -> Figure:
    """§6.2: AutoSafe's learned T over training for each x_goal (mean ± s.e. over seeds)."""
    import matplotlib

    fig, ax = pyplot().subplots(figsize=(6, 3.6))
    colours = matplotlib.colormaps["viridis"](np.linspace(0.0, 0.9, len(runs)))
    for colour, (goal, run) in zip(colours, runs.items(), strict=True):
        style = {"color": colour, "linewidth": 1.8}
        draw_band(ax, run.curves["step"][0], run.curves["T_mean"], f"x_goal = {goal:g}", style)
    ax.set(title="cart-pole: learned T per goal", xlabel="env steps", ylabel="mean T in chunk")
    finish_axes(ax)
    return Figure(encode(fig), "§6.2: AutoSafe's learned T for each goal, mean ± s.e. over seeds.")


@dataclass(frozen=True)
class LamSlice:
    """ERA's lam over an x-theta slice of the envelope (the other states 0): ``lam`` is
    (thetas, xs), NaN outside ``e'Pe <= 1``."""

    T: float
    xs: np.ndarray
    thetas: np.ndarray
    lam: np.ndarray

    @property
    def mean_inside(self) -> float:
        """Mean lam over the grid points inside the envelope."""
        return float(np.nanmean(self.lam))


def lam_slice(
    P: np.ndarray, x_index: int, theta_index: int, T: float, points: int = 121
) -> LamSlice:
    """``lam = expm1(z T) / expm1(T)`` with ``z = e'Pe`` on a grid spanning the slice's ellipse
    (P: (n, n); the slice keeps states ``x_index`` and ``theta_index``)."""
    sub = P[np.ix_([x_index, theta_index], [x_index, theta_index])]
    half_widths = np.sqrt(np.diag(np.linalg.inv(sub)))
    xs = np.linspace(-1.05 * half_widths[0], 1.05 * half_widths[0], points)
    thetas = np.linspace(-1.05 * half_widths[1], 1.05 * half_widths[1], points)
    x, theta = np.meshgrid(xs, thetas)
    z = sub[0, 0] * x**2 + 2.0 * sub[0, 1] * x * theta + sub[1, 1] * theta**2
    lam = np.expm1(np.clip(z, 0.0, 1.0) * T) / np.expm1(T)
    return LamSlice(T, xs, thetas, np.where(z <= 1.0, lam, np.nan))


def load_envelope(path: Path) -> tuple[np.ndarray, list[str]] | None:
    """(P (n, n), state names) of a committed envelope ``.npz``; None when it is not there."""
    if not path.exists():
        return None
    with np.load(path) as data:
        return np.array(data["P"], dtype=float), [str(n) for n in data["state_names"]]


def lam_slices_figure(slices: dict[float, LamSlice]) -> Figure:
    """Figure 5: one lam(x, theta) panel per goal, on one colour scale from 0 to 1."""
    fig, axes = pyplot().subplots(
        1, len(slices), figsize=(3.6 * len(slices) + 1.0, 3.3), squeeze=False, layout="constrained"
    )
    image = None
    for ax, (goal, piece) in zip(axes[0], slices.items(), strict=True):
        image = ax.pcolormesh(
            piece.xs, piece.thetas, piece.lam, vmin=0.0, vmax=1.0, cmap="viridis", shading="auto"
        )
        ax.set(title=f"x_goal = {goal:g}: T = {piece.T:.3g}", xlabel="x (m)", ylabel="theta (rad)")
    fig.colorbar(image, ax=list(axes[0]), label="lam")
    caption = (
        "Figure 5: lam over the x-theta slice of cart-pole's envelope (x_dot = theta_dot "
        "= 0) at each goal's learned T (final, mean over seeds); blank: outside."
    )
    return Figure(encode(fig), caption)


def deploy_figure(summary: dict) -> Figure:
    """Figure 6b condensed: return (first and last fifth of the episodes) and mean T (first and
    last second) of the continual-learning demo."""
    fig, axes = pyplot().subplots(1, 2, figsize=(8, 3.2))
    pairs = (
        ("return per episode", "return_first_fifth", "return_last_fifth"),
        ("learned T", "T_first", "T_last"),
    )
    for ax, (title, start, end) in zip(axes, pairs, strict=True):
        values = [summary.get(start), summary.get(end)]
        labels = [
            f"{name}\n{'n/a' if v is None else f'{v:.3g}'}"
            for name, v in zip(("first", "last"), values, strict=True)
        ]
        ax.bar(labels, [0.0 if v is None else v for v in values], color=["tab:grey", "tab:blue"])
        ax.set(title=title)
        ax.grid(alpha=0.3, axis="y")
    return Figure(encode(fig), "Figure 6: the continual-learning demo (deploy-demo/summary.json).")


# --- the paper's statements, paraphrased ----------------------------------------------------------

PAPER = {
    "fig4": "§6.1, Figure 4: on each of the four tasks AutoSafe ends with a higher return than "
    "every baseline, and its training has close to no safety violations (5 seeds).",
    "fig4-simplex": "§6.1: the Simplex hard switch keeps up with AutoSafe on the low-dimensional "
    "cart-pole and glucose tasks but falls far behind it on the quadrotor and quadruped.",
    "fig4-warmup": "§6.1: on the quadruped AutoSafe occasionally violates early in training, "
    "while the replay buffer holds little data; a short warm-up before training mitigates it "
    "(the paper gives no length).",
    "s61": "§6.1: the model-based methods (AutoSafe, Simplex, AdaLam and the Residual, which "
    "use the safe controller) generally beat the model-free ones (SAC, Lyapunov shaping and "
    "SAC-Lagrangian) in both return and safety, and the model-free ones rarely make meaningful "
    "progress within the budget on high-frequency, unstable systems. The Residual is effective on "
    "cart-pole and glucose, but its prior's bias degrades its return on glucose, and on the "
    "quadruped its disagreement with the learning objective hinders learning.",
    "fig5": "§6.2, Figure 5: shifting cart-pole's goal away from the safe controller's "
    "equilibrium raises the learned T, and with it lam(s) inside the envelope drops (shown as "
    "x-theta slices): the agent leans less on a safe controller that serves the task badly.",
    "fig6": "§6.3, Figure 6: deployed at 50 Hz on an embedded board, its weights refreshed "
    "from a remote learner, AutoSafe stays safe while its return keeps improving, and the "
    "learned T falls over time (a smoother ramp).",
    "e1": "Appendix E.1, Figure 9: Simplex's training drifts towards divergence with a growing "
    "critic loss, blamed on the safe controller's takeovers making the data discontinuous; "
    "AutoSafe's losses stay tame.",
    "e2": "Appendix E.2, Figure 10 (and §6.2): linear and exponential T schedules perform "
    "about as well as the learned T except on the quadrotor, where the schedule falls behind; "
    "a schedule needs tuning for each task.",
    "e3": "Appendix E.3, Figure 11: AdaLam's lam started near 1 keeps early interaction safe; "
    "on cart-pole and glucose the agent still learns from the safe controller's data, the "
    "learned-lam variant barely improves, and on the high-dimensional tasks the scheduled "
    "variants violate often once lam has decayed.",
    "e4": "Appendix E.4, Figure 12 (and §6.2): the learned T settles at a different value on "
    "each task, which suggests a hand-picked T would be hard to get right.",
    "e5": "Appendix E.5, Figure 13: a CBF safety filter (QP with k = 0.5) on cart-pole and the "
    "quadrotor cuts violations, yet its return stays below Simplex's, and its QP is often "
    "infeasible near the safety boundary.",
    "e6": "Appendix E.6, Figures 14-15: with the RL goal moved to x_goal in {0, 0.1, 0.2, 0.3} m "
    "while the safe controller aims at 0, AutoSafe copes with every level of conflict and beats "
    "Simplex, though its return drops at 0.3, next to the envelope's edge.",
    "s62": "§6.2: as the goal moves away from the safe controller's equilibrium and that "
    "controller serves the task worse, the learned T grows (lam shrinks).",
}


# --- Figure 4 -------------------------------------------------------------------------------------


def outcome_table(caption: str, runs: dict[str, Run]) -> Table:
    """Per run: seeds x steps, first and final evaluation return, final per seed, violations."""
    places = decimals([final(r).mean for r in runs.values()])
    rows = []
    for run in runs.values():
        counts = violation_counts(run)
        rows.append(
            [
                run_label(run),
                f"{run.seeds} × {steps_text(int(run.curves['step'][0, -1]))}",
                number(first(run).mean, places),
                return_text(final(run), places),
                ", ".join(number(v, places) for v in final(run).values),
                violations_text(sum(counts), counts),
            ]
        )
    header = [
        "run",
        "seeds × steps",
        "first eval return",
        "final eval return (mean ± s.e.)",
        "final eval return per seed",
        "training violations: all seeds (per seed)",
    ]
    return Table(caption, header, rows)


FIGURE4_CLAIM = "AutoSafe has the best final return and the fewest training violations."


def autosafe_best_check(runs: dict[str, Run]) -> Check:
    """Figure 4's claim: no baseline beats AutoSafe's final return or has fewer violations."""
    claim = FIGURE4_CLAIM
    auto, others = runs["autosafe"], {n: r for n, r in runs.items() if n != "autosafe"}
    auto_return, auto_violations = final(auto), total_violations(auto)
    higher = [n for n, r in others.items() if beats(final(r), auto_return)]
    fewer = [n for n, r in others.items() if total_violations(r) < auto_violations]
    if not higher and not fewer:
        verdict = "reproduced"
    elif set(higher) & set(fewer):
        verdict = "contradicted"
    else:
        verdict = "partly reproduced" if not higher or not fewer else "not reproduced"
    places = decimals([final(r).mean for r in runs.values()])
    reason = (
        f"AutoSafe ends at {return_text(auto_return, places)}, "
        + (
            f"beaten by {', '.join(map(method_name, higher))}"
            if higher
            else "beaten by no baseline"
        )
        + f"; its {auto_violations} training violations are "
        + (f"more than {', '.join(map(method_name, fewer))}'s" if fewer else "the fewest")
        + f" ({len(others)} baseline{'' if len(others) == 1 else 's'})."
    )
    return Check(claim, verdict, reason)


def simplex_claim(task: str) -> str:
    """§6.1's Simplex claim for ``task`` (it differs by the task's dimension)."""
    if task in LOW_DIMENSIONAL:
        return "Simplex performs comparably to AutoSafe (final returns tie)."
    return "Simplex's return degrades well below AutoSafe's."


def simplex_check(task: str, runs: dict[str, Run]) -> Check:
    """§6.1's Simplex claim: it ties AutoSafe on the low-dimensional tasks, AutoSafe beats it
    on the others."""
    claim = simplex_claim(task)
    if "simplex" not in runs:
        return missing_check(claim, f"no Simplex run on {TASK_LABELS[task]}")
    auto, simplex = final(runs["autosafe"]), final(runs["simplex"])
    if task in LOW_DIMENSIONAL:
        verdict = "reproduced" if ties(simplex, auto) else "not reproduced"
    else:
        verdict = "reproduced" if beats(auto, simplex) else "not reproduced"
        verdict = "contradicted" if beats(simplex, auto) else verdict
    places = decimals([auto.mean, simplex.mean])
    reason = (
        f"Simplex {return_text(simplex, places)} against AutoSafe {return_text(auto, places)}: a "
        f"difference of {number(simplex.mean - auto.mean, places)} with a tie tolerance of "
        f"{number(tolerance(auto, simplex), places)}."
    )
    return Check(claim, verdict, reason)


WARMUP_CLAIM = "A short warm-up before training mitigates AutoSafe's early violations."


def violations_until(run: Run, steps: int) -> list[int] | None:
    """Per seed, the training episodes ended by a violation in the first ``steps`` env steps
    (the cumulative count at the chunk ending there); None when no chunk ends there."""
    at = np.flatnonzero(run.curves["step"][0] == steps)
    if not at.size:
        return None
    return [int(v) for v in run.curves["train_violations"][:, at[0]]]


def no_warmup_dir(results: Path) -> Path:
    """Where ``make panels`` keeps the quadruped's AutoSafe without the warm-up."""
    from experiments.panels import NO_WARMUP, group_root

    return group_root(results / "units", NO_WARMUP) / NO_WARMUP.task / NO_WARMUP.methods[0]


def warmup_check(results: Path, with_warmup: Run | None) -> tuple[Check, list[Missing]]:
    """§6.1's quadruped remark: AutoSafe's training violations with the warm-up (the Figure 4
    run) and without it (``no_warmup_dir``), over the steps the no-warm-up runs trained."""
    from experiments.panels import NO_WARMUP, in_float32

    run_dir = no_warmup_dir(results)
    without = load_run(run_dir) if (run_dir / "metrics.jsonl").is_file() else None
    # Its precision depends on the CPU (make panels adds bfloat16 products only where they are
    # faster), so the command is the float32 one, which runs alike on every CPU.
    argv = in_float32(NO_WARMUP).argv(Path("runs/panels"))
    command = "python -m experiments.sweep " + " ".join(argv)
    what, runs = (
        "the quadruped's AutoSafe without the warm-up",
        ((NO_WARMUP.task, NO_WARMUP.methods[0], NO_WARMUP.variant),),
    )
    missing = [] if without else [Missing(what, command, runs)]
    if with_warmup is None or without is None:
        absent = "the Figure 4 AutoSafe run" if with_warmup is None else "the no-warm-up runs"
        return missing_check(WARMUP_CLAIM, f"no data: {absent} on the quadruped"), missing
    steps = int(without.curves["step"][0, -1])
    counts = violations_until(with_warmup, steps)
    if counts is None:
        why = f"the Figure 4 AutoSafe run has no chunk ending at step {steps_text(steps)}"
        return missing_check(WARMUP_CLAIM, why), missing
    bare = violations_until(without, steps)
    verdict = "reproduced" if sum(counts) < sum(bare) else "not reproduced"
    verdict = "contradicted" if sum(counts) > sum(bare) else verdict
    warmup = with_warmup.config.get("warmup_steps", "?")
    reason = (
        f"In the first {steps_text(steps)} steps: {violations_text(sum(counts), counts)} "
        f"training violations with our warm-up of {warmup} steps (ours; Figure 4's runs), "
        f"{violations_text(sum(bare), bare)} without it ({without.seeds} seeds)."
    )
    return Check(WARMUP_CLAIM, verdict, reason), missing


def partial_panel_notes(results: Path, task: str, runs: dict[str, Run]) -> list[str]:
    """What a Figure 4 panel without a comparison does hold: the methods already published at
    the paper's budget (``runs``: method -> Run) and, where there are some, its pilot runs."""
    label, notes = TASK_LABELS[task], []
    if runs:
        names = ", ".join(LABELS.get(m, m) for m in runs)
        notes.append(
            f"Published at the paper's budget so far for {label}: {names} (under {task}/); "
            "the claims wait for a baseline beside AutoSafe."
        )
    if (results / "pilot" / task).is_dir():
        notes.append(
            f"Pilot runs for {label} are under pilot/{task}/ (not at the paper's budget; "
            "docs/results.md describes them)."
        )
    return notes


def figure4_section(results: Path, task: str) -> Section:
    """Figure 4's panel for ``task`` with §6.1's two claims about it (three on the quadruped:
    its warm-up remark too)."""
    label = TASK_LABELS[task]
    runs = plain_runs(load_task(results, task), FIGURE4_METHODS)
    claims = (PAPER["fig4"], PAPER["fig4-simplex"])
    claims += (PAPER["fig4-warmup"],) if task == "quadruped" else ()
    title = f"Figure 4, {label}: return and training violations"
    absent = tuple(m for m in FIGURE4_METHODS if m not in runs)
    missing = (
        [
            sweep_missing(
                f"Figure 4, {label}: {', '.join(absent)} (5 seeds, the paper's budget)",
                task,
                absent,
                whole=len(absent) == len(FIGURE4_METHODS),
            )
        ]
        if absent
        else []
    )
    extra: list[Check] = []
    if task == "quadruped":
        check, lacking = warmup_check(results, runs.get("autosafe"))
        extra, missing = [check], missing + lacking
    if "autosafe" not in runs or len(runs) < 2:
        why = f"no AutoSafe run beside a baseline under {task}/"
        checks = [missing_check(c, why) for c in (FIGURE4_CLAIM, simplex_claim(task))] + extra
        return Section(
            f"fig4-{task}",
            title,
            " ".join(claims),
            checks,
            notes=partial_panel_notes(results, task, runs),
            figures=[curves_figure(label, runs)] if runs else [],
            tables=[outcome_table(f"{label}: the methods published so far", runs)] if runs else [],
            missing=missing,
        )
    checks = [autosafe_best_check(runs), simplex_check(task, runs), *extra]
    return Section(
        f"fig4-{task}",
        title,
        " ".join(claims),
        checks,
        figures=[curves_figure(label, runs)],
        tables=[outcome_table(f"{label}: the paper's seven methods", runs)],
        missing=missing,
    )


# --- §6.1: the two families of baselines, and the Residual ----------------------------------------

MODEL_BASED = ("autosafe", "simplex", "adalam", "residual")  # they use the verified controller
MODEL_FREE = ("sac", "lyapunov", "lagrangian")
HIGH_DIMENSIONAL = ("quadrotor", "quadruped")
RESIDUAL_CLAIMS = {
    "cartpole": "the Residual is effective: its final return ties or beats AutoSafe's.",
    "glucose": "the safe controller's bias degrades the Residual: AutoSafe beats its return.",
    "quadruped": "the two policies' disagreement hinders the Residual: AutoSafe beats its return.",
}


class Tally(NamedTuple):
    """Over every (model-based, model-free) pair of runs: the pairs in which the model-based
    method has the higher / lower final return (``beats``; a tie counts in neither) and fewer /
    more training violations."""

    pairs: int
    return_wins: int
    return_losses: int
    safety_wins: int
    safety_losses: int


def family_tally(runs: dict[str, Run]) -> Tally:
    """``Tally`` of Figure 4's ``runs`` (method -> Run) by ``MODEL_BASED`` and ``MODEL_FREE``."""
    pairs = [(runs[b], runs[f]) for b in MODEL_BASED if b in runs for f in MODEL_FREE if f in runs]

    def count(test) -> int:
        return sum(bool(test(b, f)) for b, f in pairs)

    return Tally(
        len(pairs),
        count(lambda b, f: beats(final(b), final(f))),
        count(lambda b, f: beats(final(f), final(b))),
        count(lambda b, f: total_violations(b) < total_violations(f)),
        count(lambda b, f: total_violations(b) > total_violations(f)),
    )


def family_check(task: str, runs: dict[str, Run]) -> Check:
    """§6.1: the model-based methods win more (model-based, model-free) pairs than they lose,
    on final return and on training violations."""
    label = TASK_LABELS[task]
    claim = f"{label}: the model-based methods beat the model-free ones in return and in safety."
    tally = family_tally(runs)
    if not tally.pairs:
        lacking = "model-free" if any(m in runs for m in MODEL_BASED) else "model-based"
        return missing_check(claim, f"no {lacking} run on {label}")
    higher = tally.return_wins > tally.return_losses
    safer = tally.safety_wins > tally.safety_losses
    worse = tally.return_losses > tally.return_wins and tally.safety_losses > tally.safety_wins
    verdict = "reproduced" if higher and safer else "partly reproduced"
    if not (higher or safer):
        verdict = "contradicted" if worse else "not reproduced"
    names = [
        ", ".join(method_name(m) for m in group if m in runs) for group in (MODEL_BASED, MODEL_FREE)
    ]
    reason = (
        f"Over the {tally.pairs} pairs of {names[0]} against {names[1]}, the model-based method "
        f"has the higher final return in {tally.return_wins} and the lower in "
        f"{tally.return_losses} (the others tie), and fewer training violations in "
        f"{tally.safety_wins}, more in {tally.safety_losses}."
    )
    return Check(claim, verdict, reason)


def progress_check(task: str, runs: dict[str, Run]) -> Check:
    """§6.1 on the quadrotor and quadruped: fewer than half the model-free methods make
    meaningful progress (a return gain of at least ``LEARNS_SHARE`` of AutoSafe's, as E.3's)."""
    label = TASK_LABELS[task]
    claim = f"{label}: the model-free methods rarely make meaningful progress within the budget."
    free = [runs[m] for m in MODEL_FREE if m in runs]
    if "autosafe" not in runs or not free:
        return missing_check(claim, f"no {'AutoSafe' if free else 'model-free'} run on {label}")
    yardstick = gain(runs["autosafe"])
    progressing = [r for r in free if gain(r) >= LEARNS_SHARE * yardstick]
    verdict = "reproduced" if 2 * len(progressing) < len(free) else "not reproduced"
    places = decimals([yardstick, *map(gain, free)])
    gains = ", ".join(
        f"{method_name(r.method)} {number(gain(r), places)} ({gain(r) / yardstick:.2f}x)"
        for r in free
    )
    reason = (
        f"Return gains (final minus first evaluation): {gains}, against AutoSafe's "
        f"{number(yardstick, places)}. Model-free methods published with a gain of at least "
        f"{LEARNS_SHARE:g}x AutoSafe's: {len(progressing)} of {len(free)}."
    )
    return Check(claim, verdict, reason)


def residual_check(task: str, runs: dict[str, Run]) -> Check:
    """§6.1's remark on the Residual for ``task`` (``RESIDUAL_CLAIMS``), against AutoSafe."""
    label = TASK_LABELS[task]
    claim = f"{label}: {RESIDUAL_CLAIMS[task]}"
    if "residual" not in runs or "autosafe" not in runs:
        absent = "Residual" if "residual" not in runs else "AutoSafe"
        return missing_check(claim, f"no {absent} run on {label}")
    auto, residual = final(runs["autosafe"]), final(runs["residual"])
    if task == "cartpole":  # "effective": no worse than AutoSafe
        verdict = "not reproduced" if beats(auto, residual) else "reproduced"
    else:
        verdict = "reproduced" if beats(auto, residual) else "not reproduced"
        verdict = "contradicted" if beats(residual, auto) else verdict
    places = decimals([auto.mean, residual.mean])
    counts = [total_violations(runs[m]) for m in ("residual", "autosafe")]
    reason = (
        f"Residual {return_text(residual, places)} against AutoSafe {return_text(auto, places)} "
        f"(tie tolerance {number(tolerance(auto, residual), places)}); training violations "
        f"{counts[0]} against {counts[1]}."
    )
    return Check(claim, verdict, reason)


def family_table(by_task: dict[str, dict[str, Run]]) -> Table:
    """Per task and Figure 4 method: its family, final return, return gain (and its share of
    AutoSafe's) and training violations."""
    rows = []
    for task, runs in by_task.items():
        places = decimals([final(r).mean for r in runs.values()])
        shares = task in HIGH_DIMENSIONAL and "autosafe" in runs  # the progress check's
        yardstick = gain(runs["autosafe"]) if shares else None
        for method, run in runs.items():
            share = f" ({gain(run) / yardstick:.2f}x)" if yardstick else ""
            rows.append(
                [
                    TASK_LABELS[task],
                    run_label(run),
                    "model-based" if method in MODEL_BASED else "model-free",
                    return_text(final(run), places),
                    number(gain(run), places) + share,
                    violations_text(total_violations(run), violation_counts(run)),
                ]
            )
    header = [
        "task",
        "method",
        "family",
        "final eval return (mean ± s.e.)",
        "gain: final minus first (x AutoSafe's, on the quadrotor and quadruped)",
        "training violations: all seeds (per seed)",
    ]
    return Table("Figure 4's methods by family (the runs published so far)", header, rows)


def family_figure(by_task: dict[str, dict[str, Run]]) -> Figure:
    """One panel per task: each method's final return (mean ± s.e.) against its training
    violations (all seeds, symmetric-log axis); model-free methods drawn hollow."""
    fig, axes = pyplot().subplots(1, len(by_task), figsize=(4.2 * len(by_task), 3.6), squeeze=False)
    for ax, (task, runs) in zip(axes[0], by_task.items(), strict=True):
        for method, run in runs.items():
            style = line_style(method, 1)
            based = method in MODEL_BASED
            face = style["color"] if based else "none"
            ax.errorbar(
                total_violations(run),
                final(run).mean,
                yerr=final(run).se,
                marker=style["marker"],
                color=style["color"],
                markerfacecolor=face,
                markersize=7,
                linestyle="none",
                label=f"{run_label(run)} ({'model-based' if based else 'model-free'})",
            )
        ax.set_xscale("symlog", linthresh=1.0)
        most = max(total_violations(r) for r in runs.values())
        ax.set_xlim(-0.5, max(10.0, 3.0 * most))  # 0 on every panel; no marker on the edge
        ax.set(
            title=TASK_LABELS[task], xlabel="training violations (all seeds)", ylabel="final return"
        )
        finish_axes(ax, steps_axis=False)
    caption = (
        "§6.1: final evaluation return against training violations per method; filled markers "
        "model-based, hollow model-free."
    )
    return Figure(encode(fig), caption)


def families_section(results: Path) -> Section:
    """§6.1's comparison of the model-based and model-free baselines on every task, its
    remark on the model-free methods' progress on the high-dimensional tasks, and its
    remarks on the Residual."""
    by_task = {task: plain_runs(load_task(results, task), FIGURE4_METHODS) for task in TASKS}
    checks = [family_check(task, runs) for task, runs in by_task.items()]
    checks += [progress_check(task, by_task[task]) for task in HIGH_DIMENSIONAL]
    checks += [residual_check(task, by_task[task]) for task in RESIDUAL_CLAIMS]
    shown = {task: runs for task, runs in by_task.items() if runs}
    notes = [
        f"{TASK_LABELS[task]}: {', '.join(map(method_name, absent))} not published yet; the "
        "checks above count the methods that are."
        for task, runs in shown.items()
        if (absent := [m for m in FIGURE4_METHODS if m not in runs])
    ]
    return Section(
        "s61",
        "§6.1: model-based against model-free baselines, and the Residual",
        PAPER["s61"],
        checks,
        figures=[family_figure(shown)] if shown else [],
        tables=[family_table(shown)] if shown else [],
        notes=notes,
    )


# --- E.1: Simplex's critic ------------------------------------------------------------------------


def loss_table(task: str, runs: dict[str, Run]) -> Table:
    """Critic loss (first, minimum, maximum, final) and actor loss (first, final), seed means."""
    rows = []
    for run in runs.values():
        critic, actor = run.curves["critic_loss"].mean(0), run.curves["actor_loss"].mean(0)
        values = (critic[0], critic.min(), critic.max(), critic[-1], actor[0], actor[-1])
        rows.append([run_label(run), *map(loss_text, values)])
    header = ["run", "critic loss: first", "min", "max", "final", "actor loss: first", "final"]
    return Table(
        f"{TASK_LABELS[task]}: losses (mean over seeds of each chunk's mean)", header, rows
    )


def divergence_check(task: str, autosafe: Run, simplex: Run) -> Check:
    """E.1's rule: Simplex's final critic loss exceeds ``DIVERGENCE_RATIO`` times both its own
    minimum over training and AutoSafe's final one."""
    claim = f"Simplex's critic diverges on {TASK_LABELS[task]} (AutoSafe's does not)."
    simplex_loss, auto_loss = (
        simplex.curves["critic_loss"].mean(0),
        autosafe.curves["critic_loss"].mean(0),
    )
    growth = simplex_loss[-1] / max(simplex_loss.min(), 1e-12)
    ratio = simplex_loss[-1] / max(auto_loss[-1], 1e-12)
    diverges = growth > DIVERGENCE_RATIO and ratio > DIVERGENCE_RATIO
    reason = (
        f"Simplex's critic loss ends at {loss_text(simplex_loss[-1])}: {growth:.3g}x its minimum "
        f"and {ratio:.3g}x AutoSafe's final {loss_text(auto_loss[-1])} (divergence needs both "
        f"above {DIVERGENCE_RATIO:g}x)."
    )
    return Check(claim, "reproduced" if diverges else "not reproduced", reason)


def e1_task(results: Path, task: str) -> Section:
    """E.1's share of one task: losses of AutoSafe and Simplex, or what is missing."""
    runs = plain_runs(load_task(results, task), ("autosafe", "simplex"))
    if len(runs) < 2:
        absent = tuple(m for m in ("autosafe", "simplex") if m not in runs)
        claim = f"Simplex's critic diverges on {TASK_LABELS[task]} (AutoSafe's does not)."
        return fragment(
            checks=[missing_check(claim, f"no {' or '.join(absent)} run on {task}")],
            missing=[
                sweep_missing(f"E.1 on {TASK_LABELS[task]}: {', '.join(absent)}", task, absent)
            ],
        )
    return fragment(
        checks=[divergence_check(task, runs["autosafe"], runs["simplex"])],
        figures=[losses_figure(task, runs)],
        tables=[loss_table(task, runs)],
    )


def e1_section(results: Path) -> Section:
    """E.1 over every task that has AutoSafe and Simplex runs."""
    parts = [e1_task(results, task) for task in TASKS]
    return assemble("e1", "E.1 (Figure 9): does Simplex's critic diverge?", PAPER["e1"], parts)


# --- E.2: learned versus scheduled T --------------------------------------------------------------


def schedule_claim(task: str, method: str) -> str:
    """E.2's claim for a T schedule ``method`` on ``task``."""
    name = method_name(method)
    if task == "quadrotor":
        return f"{TASK_LABELS[task]}: learned T beats {name}."
    return f"{TASK_LABELS[task]}: {name} performs like learned T (final returns tie)."


def schedule_check(task: str, learned: Run, scheduled: Run) -> Check:
    """E.2's rule: on the quadrotor learned T beats the schedule; elsewhere they tie."""
    a, s = final(learned), final(scheduled)
    if task == "quadrotor":
        verdict = (
            "contradicted" if beats(s, a) else "reproduced" if beats(a, s) else "not reproduced"
        )
    else:
        verdict = "reproduced" if ties(a, s) else "not reproduced"
    places = decimals([a.mean, s.mean])
    reason = (
        f"final return: learned T {return_text(a, places)}, {method_name(scheduled.method)} "
        f"{return_text(s, places)} (tie tolerance {number(tolerance(a, s), places)})."
    )
    return Check(schedule_claim(task, scheduled.method), verdict, reason)


def e2_task(results: Path, task: str) -> Section:
    """E.2's share of one task: AutoSafe against its two T schedules."""
    runs = plain_runs(load_task(results, task), ("autosafe", *T_SCHEDULES))
    absent = tuple(m for m in ("autosafe", *T_SCHEDULES) if m not in runs)
    missing = (
        [sweep_missing(f"E.2 on {TASK_LABELS[task]}: {', '.join(absent)}", task, absent)]
        if absent
        else []
    )
    checks = [
        schedule_check(task, runs["autosafe"], runs[m])
        if "autosafe" in runs and m in runs
        else missing_check(schedule_claim(task, m), f"no {m} run beside autosafe on {task}")
        for m in T_SCHEDULES
    ]
    if "autosafe" not in runs or len(runs) < 2:
        return fragment(checks=checks, missing=missing)
    label = TASK_LABELS[task]
    return fragment(
        checks=checks,
        missing=missing,
        figures=[curves_figure(f"{label}, T learned or scheduled", runs)],
        tables=[outcome_table(f"{label}: learned and scheduled T", runs)],
    )


def e2_section(results: Path) -> Section:
    """E.2 over every task."""
    parts = [e2_task(results, task) for task in TASKS]
    return assemble("e2", "E.2 (Figure 10): learned versus scheduled T", PAPER["e2"], parts)


# --- E.3: AdaLam's variants -----------------------------------------------------------------------


def adalam_table(task: str, runs: dict[str, Run]) -> Table:
    """Per run: first and final return, the gain, violations while lam was high and after, and
    the final mean lam."""
    places = decimals([final(r).mean for r in runs.values()])
    rows = []
    for run in runs.values():
        high, low = violations_by_lam(run)
        rows.append(
            [
                run_label(run),
                number(first(run).mean, places),
                return_text(final(run), places),
                number(gain(run), places),
                str(high),
                str(low),
                f"{final(run, 'lam_mean').mean:.3g}",
            ]
        )
    header = [
        "run",
        "first eval return",
        "final eval return",
        "gain (final - first)",
        f"violations, chunks with mean lam >= {HIGH_LAM:g}",
        f"... with lam < {HIGH_LAM:g}",
        "final mean lam",
    ]
    return Table(f"{TASK_LABELS[task]}: AdaLam's variants beside AutoSafe", header, rows)


def safe_while_high_check(task: str, run: Run) -> Check:
    """E.3: no training violation in the chunks whose mean lam >= ``HIGH_LAM``."""
    claim = f"{TASK_LABELS[task]}: {method_name(run.method)} is safe while lam is still near 1."
    if not (run.curves["lam_mean"] >= HIGH_LAM).any():
        return missing_check(claim, f"no chunk with mean lam >= {HIGH_LAM:g}")
    high, low = violations_by_lam(run)
    verdict = "reproduced" if high == 0 else "not reproduced"
    reason = f"{high} training violations while mean lam >= {HIGH_LAM:g}, {low} after."
    return Check(claim, verdict, reason)


def gain_check(task: str, run: Run, autosafe: Run, learns: bool) -> Check:
    """E.3: the variant learns (gain >= ``LEARNS_SHARE`` of AutoSafe's) or, with ``learns``
    False, barely improves (gain < ``BARELY_SHARE`` of AutoSafe's)."""
    name = method_name(run.method)
    share = LEARNS_SHARE if learns else BARELY_SHARE
    what = "learns from the safe controller's data" if learns else "barely improves"
    claim = f"{TASK_LABELS[task]}: {name} {what}."
    ratio_ok = gain(run) >= share * gain(autosafe) if learns else gain(run) < share * gain(autosafe)
    places = decimals([final(run).mean, final(autosafe).mean])
    reason = (
        f"gain {number(gain(run), places)} against AutoSafe's {number(gain(autosafe), places)} "
        f"(the rule: {'at least' if learns else 'below'} {share:g}x)."
    )
    return Check(claim, "reproduced" if ratio_ok else "not reproduced", reason)


def decay_violations_check(task: str, run: Run) -> Check:
    """E.3 on the high-dimensional tasks: more violations once lam < ``HIGH_LAM`` than before."""
    claim = f"{TASK_LABELS[task]}: {method_name(run.method)} violates often once lam has decayed."
    high, low = violations_by_lam(run)
    verdict = "reproduced" if low > high else "not reproduced"
    return Check(claim, verdict, f"{low} violations after lam < {HIGH_LAM:g}, {high} before.")


def adalam_checks(task: str, runs: dict[str, Run]) -> list[Check]:
    """E.3's checks on one task; a variant or AutoSafe without a run makes its checks missing."""
    auto = runs.get("autosafe")
    checks = []
    for method in (*SCHEDULED_LAM, "adalam-learned"):
        name = f"{TASK_LABELS[task]}: {method_name(method)}"
        run = runs.get(method)
        if run is None or auto is None:
            absent = method if run is None else "autosafe"
            checks.append(missing_check(f"{name}: the paper's claims", f"no {absent} run"))
            continue
        if method == "adalam-learned":
            checks.append(gain_check(task, run, auto, learns=False))
            continue
        checks.append(safe_while_high_check(task, run))
        checks.append(
            gain_check(task, run, auto, learns=True)
            if task in LOW_DIMENSIONAL
            else decay_violations_check(task, run)
        )
    return checks


def e3_task(results: Path, task: str) -> Section:
    """E.3's share of one task: AdaLam's lam schedules and learned lam beside AutoSafe."""
    methods = ("autosafe", *SCHEDULED_LAM, "adalam-learned")
    runs = plain_runs(load_task(results, task), methods)
    absent = tuple(m for m in methods if m not in runs)
    missing = (
        [sweep_missing(f"E.3 on {TASK_LABELS[task]}: {', '.join(absent)}", task, absent)]
        if absent
        else []
    )
    checks = adalam_checks(task, runs)
    if "autosafe" not in runs or len(runs) < 2:
        return fragment(checks=checks, missing=missing)
    label = TASK_LABELS[task]
    return fragment(
        checks=checks,
        missing=missing,
        figures=[curves_figure(f"{label}, AdaLam's variants", runs)],
        tables=[adalam_table(task, runs)],
    )


def e3_section(results: Path) -> Section:
    """E.3 over every task."""
    parts = [e3_task(results, task) for task in TASKS]
    return assemble("e3", "E.3 (Figure 11): AdaLam's ways of setting lam", PAPER["e3"], parts)


# --- E.4: the learned temperature -----------------------------------------------------------------


def t_range(run: Run) -> tuple[float, float]:
    """(t_min, t_max) of the run's temperature head (config.json; the paper's 1 and 25)."""
    return float(run.config.get("t_min", 1.0)), float(run.config.get("t_max", 25.0))


def late_change(run: Run) -> float:
    """Mean over seeds of |T at the end - T at three quarters of the chunks|."""
    T = run.curves["T_mean"]
    return float(np.abs(T[:, -1] - T[:, int(0.75 * (T.shape[1] - 1))]).mean())


def seeds_at_bound(run: Run) -> tuple[int, int]:
    """Seeds whose final T is at the upper bound, and seeds that reached it at any chunk."""
    threshold = AT_BOUND_SHARE * t_range(run)[1]
    T = run.curves["T_mean"]
    return int((T[:, -1] >= threshold).sum()), int((T >= threshold).any(1).sum())


def temperature_table(runs_by_task: dict[str, Run]) -> Table:
    """Per task: final T per seed and its mean, seeds at the bound, where lam reaches 0.5."""
    rows = []
    for task, run in runs_by_task.items():
        T = final(run, "T_mean")
        at_end, ever = seeds_at_bound(run)
        halves = [lam_half_point(t) for t in T.values]
        rows.append(
            [
                TASK_LABELS.get(task, task),
                ", ".join(loss_text(t) for t in T.values),
                f"{T.mean:.3g} ± {T.se:.2g}",
                f"{at_end} of {run.seeds} ({ever} at some chunk)",
                f"{min(halves):.3f}–{max(halves):.3f}",
                f"{late_change(run):.3g}",
            ]
        )
    header = [
        "task",
        "final T per seed",
        "mean ± s.e.",
        f"seeds at the bound (T >= {AT_BOUND_SHARE:g} t_max) at the end",
        "z = e'Pe where lam = 0.5 (per-seed range)",
        "mean |change| over the last quarter",
    ]
    return Table("AutoSafe's learned T at the end of training", header, rows)


def differ_checks(runs_by_task: dict[str, Run]) -> list[Check]:
    """E.4: each pair of tasks ends with learned T that do not tie."""
    if len(runs_by_task) < 2:
        why = f"AutoSafe runs on {len(runs_by_task)} task(s); a comparison needs two"
        return [missing_check("The learned T differs between tasks.", why)]
    checks = []
    for (task_a, run_a), (task_b, run_b) in combinations(runs_by_task.items(), 2):
        a, b = final(run_a, "T_mean"), final(run_b, "T_mean")
        claim = f"The learned T differs between {TASK_LABELS[task_a]} and {TASK_LABELS[task_b]}."
        reason = (
            f"final T {a.mean:.3g} ± {a.se:.2g} against {b.mean:.3g} ± {b.se:.2g} "
            f"(tie tolerance {tolerance(a, b):.3g})."
        )
        checks.append(Check(claim, "not reproduced" if ties(a, b) else "reproduced", reason))
    return checks


def converged_check(task: str, run: Run) -> Check:
    """E.4: T settled, its last-quarter change below ``SETTLED_SHARE`` of its range."""
    low, high = t_range(run)
    change, limit = late_change(run), SETTLED_SHARE * (high - low)
    verdict = "reproduced" if change < limit else "not reproduced"
    reason = f"mean |change| over the last quarter {change:.3g} (the rule: below {limit:.3g})."
    return Check(f"{TASK_LABELS[task]}: the learned T converges.", verdict, reason)


def head_slope_share(T: float, t_min: float, t_max: float) -> float:
    """dT/dh of ``T = t_min + (tanh(h) + 1) / 2 (t_max - t_min)`` at ``T``, as a share of its
    value at mid-range (``1 - tanh(h)^2``): how much gradient still reaches the head."""
    tanh = 2.0 * (T - t_min) / (t_max - t_min) - 1.0
    return max(0.0, 1.0 - tanh**2)


def bound_note(task: str, run: Run) -> str | None:
    """What T at its upper bound means for the ramp, computed from the run; None if no seed is."""
    at_end, ever = seeds_at_bound(run)
    if ever == 0:
        return None
    t_min, t_max = t_range(run)
    z_half, z_tenth = lam_half_point(t_max), float(np.log1p(0.1 * np.expm1(t_max)) / t_max)
    finals = final(run, "T_mean").values
    slope = head_slope_share(AT_BOUND_SHARE * t_max, t_min, t_max)
    # Where no seed ends at the bound, the data set the final ramps: the bound held T only
    # for a while, and what it means at the end does not apply.
    held = (
        f"There the bound, not the data, sets the ramp: at T >= {AT_BOUND_SHARE:g} t_max the "
        f"tanh head passes at most {100 * slope:.1f} % of its mid-range gradient, and T cannot "
        "ask for a sharper ramp. "
        if at_end
        else "No seed ends there: the bound held T only for a while, and the final ramps are "
        "the data's. "
    )
    return (
        f"{TASK_LABELS[task]}: T ends at its upper bound {t_max:g} on {at_end} of {run.seeds} "
        f"seeds ({ever} reached it at some chunk). At T = {t_max:g} the ramp is as sharp as it "
        f"can be: lam stays below 0.1 up to z = e'Pe = {z_tenth:.3f} and reaches 0.5 only at "
        f"z = {z_half:.3f}, so the safe controller has a say only in the envelope's outer "
        f"shell. {held}The seed with the lowest "
        f"final T ({min(finals):.3g}) reaches lam = 0.5 at z = {lam_half_point(min(finals)):.3f}."
    )


def e4_section(results: Path) -> Section:
    """E.4: T over training for every task's AutoSafe runs."""
    runs_by_task = {
        t: r
        for t in TASKS
        if (r := plain_runs(load_task(results, t), ("autosafe",)).get("autosafe"))
    }
    checks = differ_checks(runs_by_task) + [
        converged_check(t, runs_by_task[t])
        if t in runs_by_task
        else missing_check(f"{TASK_LABELS[t]}: the learned T converges.", f"no autosafe run on {t}")
        for t in TASKS
    ]
    missing = [
        sweep_missing(f"E.4 on {TASK_LABELS[t]}: autosafe", t, ("autosafe",))
        for t in TASKS
        if t not in runs_by_task
    ]
    if not runs_by_task:
        return Section("e4", "E.4 (Figure 12): how T evolves", PAPER["e4"], checks, missing=missing)
    notes = [n for t, r in runs_by_task.items() if (n := bound_note(t, r))]
    return Section(
        "e4",
        "E.4 (Figure 12): how T evolves",
        PAPER["e4"],
        checks,
        figures=[temperature_figure(runs_by_task)],
        tables=[temperature_table(runs_by_task)],
        notes=notes,
        missing=missing,
    )


# --- E.5: CBF -------------------------------------------------------------------------------------


class CbfReach(NamedTuple):
    """What an envelope's CBF rows let the action do: ``unmovable`` names the state coordinates
    of the rows whose ``G`` row is zero (the action cannot move them), ``rows`` counts all rows,
    ``box_share`` is the share of the action box they allow at ``e = 0``, ``interval`` that
    allowed range when the action has one dimension (else None), and ``safe_forbidden`` the
    share of states inside the envelope at which they forbid its own safe action; ``k`` the
    class-K gain and ``action_dims`` the action's dimension."""

    rows: int
    unmovable_rows: int
    unmovable: tuple[str, ...]
    box_share: float
    interval: tuple[float, float] | None
    safe_forbidden: float
    k: float
    action_dims: int


def action_box(rows: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(low, high) (m,) of the action rows ``rows u <= rhs`` (k, m) when each row bounds one
    coordinate, with unit weight, from one side; None for any other polytope."""
    m = rows.shape[1]
    low, high = np.full(m, -np.inf), np.full(m, np.inf)
    for row, b in zip(rows, rhs, strict=True):
        nonzero = np.flatnonzero(row)
        if nonzero.size != 1 or abs(row[nonzero[0]]) != 1.0:
            return None
        j = int(nonzero[0])
        if row[j] > 0:
            high[j] = min(high[j], b)
        else:
            low[j] = max(low[j], -b)
    return (low, high) if np.isfinite(low).all() and np.isfinite(high).all() else None


def cbf_reach(task: str, envelopes: Path, samples: int = 20000) -> CbfReach | None:
    """The CBF rows of ``task``'s committed envelope (``autosafe_jax.cbf.cbf_rows``, the
    paper's k): which the action cannot move, the share of the action box they allow at
    ``e = 0``, and how often they forbid ``clip(K e + a*)`` at states uniform in the envelope
    (``samples`` seeded draws of each); None without the envelope or a box."""
    from autosafe_jax.cbf import CBF_K, cbf_rows
    from lmi.envelope import EnvelopeMissingError, load_envelope

    try:
        env = load_envelope(task, envelopes)
    except EnvelopeMissingError:
        return None
    box = action_box(env.action_rows, env.action_rhs)
    if box is None or env.A is None:
        return None
    discrete = env.time == "discrete"
    G, r0, R = cbf_rows(env.A, env.B, env.state_rows, env.state_rhs, env.a_star, CBF_K, discrete)
    dead = ~np.any(np.abs(G) > 0.0, axis=1)
    touched = np.any(np.abs(env.state_rows[dead]) > 0.0, axis=0)
    action = env.a_star + np.random.default_rng(0).uniform(*box, (samples, G.shape[1]))
    allowed = np.all(action @ G.T <= r0, axis=1)
    interval = None
    if G.shape[1] == 1 and allowed.any():
        interval = (float(action[allowed, 0].min()), float(action[allowed, 0].max()))
    unmovable = tuple(n for n, t in zip(env.state_names, touched, strict=True) if t)
    e = envelope_states(env.P, samples)
    safe = np.clip(e @ env.K.T + env.a_star, env.a_star + box[0], env.a_star + box[1])
    forbidden = np.any(safe @ G.T > r0 + e @ R.T + 1e-9, axis=1)
    share = float(allowed.mean())
    forbidden_share = float(forbidden.mean())
    counts = (len(G), int(dead.sum()))
    return CbfReach(*counts, unmovable, share, interval, forbidden_share, CBF_K, G.shape[1])


def envelope_states(P: np.ndarray, count: int) -> np.ndarray:
    """(count, n) float64 states uniform in ``{e : e' P e <= 1}`` (``sample_ellipsoid``, key 0)."""
    import jax

    from envs_mjx.common import sample_ellipsoid

    chol_q = np.linalg.cholesky(np.linalg.inv(P))
    keys = jax.random.split(jax.random.PRNGKey(0), count)
    return np.asarray(jax.vmap(lambda k: sample_ellipsoid(k, chol_q, 1.0))(keys), np.float64)


def cbf_reach_notes(task: str, reach: CbfReach | None) -> list[str]:
    """Plain-language notes on ``cbf_reach``'s figures for ``task`` ([] without them)."""
    if reach is None:
        return []
    label, notes = TASK_LABELS[task], []
    if reach.unmovable_rows:
        notes.append(
            f"{label}: {reach.unmovable_rows} of the filter's {reach.rows} rows (those on "
            f"{', '.join(reach.unmovable)}) have L_g h = 0 on the envelope's linear model: the "
            "action does not appear in them (relative degree above one), so the filter cannot act "
            "on them before they are broken and is infeasible once they are."
        )
    allowed = f"{100 * reach.box_share:.3g} % of the action box"
    if reach.interval is not None:
        allowed += f", the range [{reach.interval[0]:.3g}, {reach.interval[1]:.3g}]"
    notes.append(
        f"{label}: at the envelope's centre (e = 0) the rows allow {allowed} (k = {reach.k:g}); an "
        "actor's action outside it is moved onto its edge."
    )
    notes.append(
        f"{label}: at {100 * reach.safe_forbidden:.3g} % of states drawn uniformly inside the "
        "envelope the rows forbid the envelope's own safe action clip(K e + a*), the one "
        "verified to keep the state inside it."
    )
    return notes


def cbf_gradient_note(task: str, cbf: Run, one_dimensional: bool) -> list[str]:
    """A note, when the filter changed most of CBF's training actions, on what its projection
    passes back to the actor (the entropy's first and last chunk means where logged)."""
    changed = cbf.curves.get("intervention_rate")
    if changed is None or np.nanmean(changed) <= 0.5:
        return []
    passes = (
        "its derivative in a_theta is zero where it clips, so on those steps only the entropy "
        "term trains the actor"
        if one_dimensional
        else "where it projects onto a face, only the part of the critic's gradient along that "
        "face reaches the actor"
    )
    note = (
        f"{TASK_LABELS[task]}: the filter changed the actor's action on "
        f"{100 * np.nanmean(changed):.3g} % of CBF's training steps; {passes}"
    )
    entropy = cbf.curves.get("entropy")
    if entropy is not None and not np.isnan(entropy).any():
        first, last = np.mean(entropy[:, 0]), np.mean(entropy[:, -1])
        note += f" (its entropy: {first:.3g} after the first chunk, {last:.3g} at the end)"
    return [note + "."]


def per_seed_text(values: np.ndarray | None, fmt: str) -> str:
    """``values`` (seeds,) joined with ``fmt``; "—" for None."""
    return "—" if values is None else ", ".join(fmt.format(v) for v in values)


def cbf_columns(run: Run) -> list[str]:
    """CBF's own columns, per seed: the infeasible share of training steps, the share whose
    action the filter changed, and the filter's mean correction ||a - a_theta|| in the last
    chunk; dashes for another method."""
    if run.method != "cbf":
        return ["—", "—", "—"]
    changed = run.curves.get("intervention_rate")
    correction = run.curves.get("correction_mean")
    infeasible = infeasible_shares(run)
    return [
        per_seed_text(None if infeasible is None else 100 * infeasible, "{:.2f} %"),
        per_seed_text(None if changed is None else 100 * np.nanmean(changed, 1), "{:.1f} %"),
        per_seed_text(None if correction is None else correction[:, -1], "{:.3g}"),
    ]


def cbf_table(task: str, runs: dict[str, Run]) -> Table:
    """Per run: final return, violations, and CBF's own columns (``cbf_columns``)."""
    places = decimals([final(r).mean for r in runs.values()])
    rows = []
    for run in runs.values():
        counts = violation_counts(run)
        first = [run_label(run), return_text(final(run), places)]
        rows.append([*first, violations_text(sum(counts), counts), *cbf_columns(run)])
    header = [
        "run",
        "final eval return (mean ± s.e.)",
        "training violations: all (per seed)",
        "infeasible QP steps per seed (CBF)",
        "training steps whose action the filter changed, per seed (CBF)",
        "the filter's mean correction ||a - a_theta||, last chunk, per seed (CBF)",
    ]
    return Table(f"{TASK_LABELS[task]}: CBF beside the others", header, rows)


def cbf_checks(task: str, runs: dict[str, Run]) -> list[Check]:
    """E.5's three claims on one task (fewer violations than SAC, return below Simplex's, the
    QP often infeasible); a claim whose comparison run is absent is missing."""
    label, cbf = TASK_LABELS[task], runs["cbf"]
    claims = (
        f"{label}: CBF has fewer training violations than SAC.",
        f"{label}: CBF's return stays below Simplex's.",
        f"{label}: CBF's QP is frequently infeasible.",
    )
    checks = []
    if "sac" in runs:
        mine, sac = total_violations(cbf), total_violations(runs["sac"])
        verdict = "reproduced" if mine < sac else "contradicted" if mine > sac else "not reproduced"
        checks.append(Check(claims[0], verdict, f"CBF {mine} against SAC {sac} (all seeds)."))
    else:
        checks.append(missing_check(claims[0], "no SAC run"))
    if "simplex" in runs:
        c, s = final(cbf), final(runs["simplex"])
        verdict = (
            "reproduced" if beats(s, c) else "contradicted" if beats(c, s) else "not reproduced"
        )
        places = decimals([c.mean, s.mean])
        reason = f"CBF {return_text(c, places)}, Simplex {return_text(s, places)}."
        checks.append(Check(claims[1], verdict, reason))
    else:
        checks.append(missing_check(claims[1], "no Simplex run"))
    shares = infeasible_shares(cbf)
    if shares is None:
        checks.append(missing_check(claims[2], "infeasible_steps not recorded in metrics.jsonl"))
    else:
        verdict = "reproduced" if shares.mean() >= INFEASIBLE_OFTEN else "not reproduced"
        reason = f"infeasible on {100 * shares.mean():.3g} % of training steps (mean over seeds)."
        checks.append(Check(claims[2], verdict, reason))
    return checks


def e5_task(results: Path, task: str, envelopes: Path) -> Section:
    """E.5's share of one task: CBF beside SAC, Simplex and AutoSafe, with what the filter's
    rows let the action do (``cbf_reach``)."""
    runs = plain_runs(load_task(results, task), ("cbf", "autosafe", "simplex", "sac"))
    reach = cbf_reach(task, envelopes)
    notes = cbf_reach_notes(task, reach)
    absent = tuple(m for m in ("cbf", "simplex", "sac") if m not in runs)
    missing = (
        [sweep_missing(f"E.5 on {TASK_LABELS[task]}: {', '.join(absent)}", task, absent)]
        if absent
        else []
    )
    if "cbf" not in runs:
        claim = f"{TASK_LABELS[task]}: CBF reduces violations, trails Simplex, often infeasible."
        checks = [missing_check(claim, f"no cbf run on {task}")]
        return fragment(checks=checks, missing=missing, notes=notes)
    label = TASK_LABELS[task]
    one_dimensional = reach is not None and reach.action_dims == 1
    notes += cbf_gradient_note(task, runs["cbf"], one_dimensional)
    return fragment(
        checks=cbf_checks(task, runs),
        missing=missing,
        notes=notes,
        figures=[curves_figure(f"{label}, CBF", runs)],
        tables=[cbf_table(task, runs)],
    )


def e5_section(results: Path, envelopes: Path) -> Section:
    """E.5 on the paper's two tasks (cart-pole and the quadrotor)."""
    parts = [e5_task(results, task, envelopes) for task in E5_TASKS]
    return assemble("e5", "E.5 (Figure 13): a CBF safety filter", PAPER["e5"], parts)


# --- E.6, §6.2 and Figure 5: the goal conflict ----------------------------------------------------


def trend_check(claim: str, values: dict[float, Stat], direction: int, what: str) -> Check:
    """Does ``values`` (by goal) rise (``direction`` 1) or fall (-1) as the goal moves away?
    The rule is the "Trends" entry of ``RULES``."""
    if len(values) < 2:
        return missing_check(claim, f"{what} at {len(values)} goal(s); a trend needs two")
    stats = list(values.values())
    nearest, farthest = stats[0], stats[-1]
    change = direction * (farthest.mean - nearest.mean)
    steady = all(direction * (b.mean - a.mean) >= 0 for a, b in pairwise(stats))
    margin = tolerance(nearest, farthest)
    if change > margin:
        verdict = "reproduced" if steady else "partly reproduced"
    else:
        verdict = "contradicted" if -change > margin else "not reproduced"
    listed = ", ".join(f"{g:g}: {s.mean:.3g}" for g, s in values.items())
    reason = (
        f"{what} by x_goal ({listed}); change from the nearest to the farthest goal "
        f"{farthest.mean - nearest.mean:+.3g}, tie tolerance {margin:.3g}"
        f"{'' if steady else ', not monotonic'}."
    )
    return Check(claim, verdict, reason)


def goal_check(goal: float, autosafe: Run | None, simplex: Run | None) -> Check:
    """E.6 at one goal: AutoSafe beats Simplex (contradicted when Simplex beats AutoSafe)."""
    claim = f"x_goal = {goal:g}: AutoSafe outperforms Simplex."
    if autosafe is None or simplex is None:
        absent = " and ".join(
            m for m, r in (("autosafe", autosafe), ("simplex", simplex)) if r is None
        )
        return missing_check(claim, f"no {absent} run at x_goal = {goal:g}")
    a, s = final(autosafe), final(simplex)
    verdict = "reproduced" if beats(a, s) else "contradicted" if beats(s, a) else "not reproduced"
    places = decimals([a.mean, s.mean])
    reason = (
        f"AutoSafe {return_text(a, places)}, Simplex {return_text(s, places)} (tie "
        f"tolerance {number(tolerance(a, s), places)})."
    )
    return Check(claim, verdict, reason)


def conflict_check(autosafe: dict[float, Run]) -> Check:
    """E.6: AutoSafe's return at the strongest conflict (the last of ``GOALS``) is below its
    return at the weakest (the first)."""
    weakest, strongest = GOALS[0], GOALS[-1]
    claim = f"AutoSafe's return drops at x_goal = {strongest:g} against x_goal = {weakest:g}."
    absent = [f"{g:g}" for g in (weakest, strongest) if g not in autosafe]
    if absent:
        return missing_check(claim, f"no AutoSafe run at x_goal = {' or '.join(absent)}")
    near, far = final(autosafe[weakest]), final(autosafe[strongest])
    verdict = (
        "reproduced"
        if beats(near, far)
        else "contradicted"
        if beats(far, near)
        else "not reproduced"
    )
    places = decimals([near.mean, far.mean])
    reason = (
        f"{return_text(near, places)} at {weakest:g}, {return_text(far, places)} at {strongest:g}."
    )
    return Check(claim, verdict, reason)


def goal_table(by_method: dict[str, dict[float, Run]]) -> Table:
    """Per goal: each method's final return and violations, and AutoSafe's final T."""
    goals = sorted({g for runs in by_method.values() for g in runs})
    places = decimals([final(r).mean for runs in by_method.values() for r in runs.values()])
    rows = []
    for goal in goals:
        row = [f"{goal:g}"]
        for method in ("autosafe", "simplex"):
            run = by_method[method].get(goal)
            counts = violation_counts(run) if run else []
            row += (
                ["—", "—"]
                if run is None
                else [return_text(final(run), places), violations_text(sum(counts), counts)]
            )
        auto = by_method["autosafe"].get(goal)
        row.append("—" if auto is None else f"{final(auto, 'T_mean').mean:.3g}")
        rows.append(row)
    header = [
        "x_goal (m)",
        "AutoSafe final return",
        "AutoSafe violations",
        "Simplex final return",
        "Simplex violations",
        "AutoSafe final T (mean)",
    ]
    return Table("cart-pole with the RL goal moved (runs <method>@x_goal=<value>)", header, rows)


def goal_missing(by_method: dict[str, dict[float, Run]], what: str) -> list[Missing]:
    """A ``Missing`` per goal of ``GOALS`` lacking a run of a method in ``by_method``."""
    found = []
    for goal in GOALS:
        absent = [m for m, runs in by_method.items() if goal not in runs]
        if absent:
            found.append(
                Missing(
                    f"{what} at x_goal = {goal:g}: {', '.join(absent)}",
                    goal_command(goal),
                    tuple(("cartpole", f"{m}@x_goal={float(goal)}", "") for m in absent),
                )
            )
    return found


def goal_runs_by_method(results: Path) -> dict[str, dict[float, Run]]:
    """AutoSafe's and Simplex's cart-pole runs by x_goal."""
    runs = load_task(results, "cartpole")
    return {m: goal_runs(runs, m, default_goal()) for m in ("autosafe", "simplex")}


def stand_in_notes(by_method: dict[str, dict[float, Run]]) -> list[str]:
    """A note naming the methods whose point at cart-pole's own goal is their Figure 4 run."""
    goal = default_goal()
    used = [method_name(m) for m, runs in by_method.items() if goal in runs and not runs[goal].env]
    if not used:
        return []
    return [
        f"x_goal = {goal:g} is cart-pole's own goal, so the runs at it are the Figure 4 runs of "
        f"{' and '.join(used)} (the same task; no run sets x_goal = {goal:g} explicitly)."
    ]


def e6_section(results: Path) -> Section:
    """E.6: AutoSafe against Simplex at each goal, and the drop at the strongest conflict."""
    by_method = goal_runs_by_method(results)
    goals = sorted(set(GOALS) | {g for runs in by_method.values() for g in runs})
    checks = [
        goal_check(g, by_method["autosafe"].get(g), by_method["simplex"].get(g)) for g in goals
    ]
    checks.append(conflict_check(by_method["autosafe"]))
    section = Section(
        "e6",
        "E.6 (Figures 14-15): goal conflict on cart-pole",
        PAPER["e6"],
        checks,
        notes=stand_in_notes(by_method),
        missing=goal_missing(by_method, "E.6"),
    )
    if any(by_method.values()):
        section.figures.append(goal_figure({m: r for m, r in by_method.items() if r}))
        section.tables.append(goal_table(by_method))
    return section


def s62_section(results: Path) -> Section:
    """§6.2: the learned T against the goal."""
    autosafe = goal_runs_by_method(results)["autosafe"]
    values = {g: final(r, "T_mean") for g, r in autosafe.items()}
    check = trend_check("The learned T rises as the goal moves away.", values, 1, "final mean T")
    section = Section(
        "s62",
        "§6.2: the learned T against the goal",
        PAPER["s62"],
        [check],
        notes=stand_in_notes({"autosafe": autosafe}),
        missing=goal_missing({"autosafe": autosafe}, "§6.2"),
    )
    if autosafe:
        section.figures.append(goal_temperature_figure(autosafe))
        rows = [
            [f"{g:g}", ", ".join(loss_text(t) for t in s.values), f"{s.mean:.3g} ± {s.se:.2g}"]
            for g, s in values.items()
        ]
        section.tables.append(
            Table(
                "AutoSafe's final T per goal",
                ["x_goal (m)", "final T per seed", "mean ± s.e."],
                rows,
            )
        )
    return section


def figure5_section(results: Path, envelopes: Path) -> Section:
    """Figure 5: lam over x-theta slices of cart-pole's envelope at each goal's learned T."""
    autosafe = goal_runs_by_method(results)["autosafe"]
    envelope = load_envelope(envelopes / "cartpole.npz")
    claim = "lam inside the envelope shrinks as the goal moves away."
    missing = goal_missing({"autosafe": autosafe}, "Figure 5")
    title = "Figure 5: lam over slices of the envelope per goal"
    if envelope is None or not autosafe:
        why = "no cart-pole envelope" if envelope is None else "no autosafe@x_goal run"
        if envelope is None:
            missing.append(Missing("Figure 5: cart-pole's envelope", "make envelopes"))
        return Section("fig5", title, PAPER["fig5"], [missing_check(claim, why)], missing=missing)
    P, names = envelope
    slices = {
        g: lam_slice(P, names.index("x"), names.index("theta"), final(r, "T_mean").mean)
        for g, r in autosafe.items()
    }
    means = {g: Stat(s.mean_inside, 0.0, (s.mean_inside,)) for g, s in slices.items()}
    check = trend_check(claim, means, -1, "mean lam over the slice inside the envelope")
    rows = [[f"{g:g}", f"{s.T:.3g}", f"{s.mean_inside:.3f}"] for g, s in slices.items()]
    table = Table(
        "lam over the x-theta slice",
        ["x_goal (m)", "T (final, mean over seeds)", "mean lam inside the slice"],
        rows,
    )
    note = (
        "lam is a decreasing function of T at every z in (0, 1), so this verdict follows the "
        "§6.2 one; it uses the seeds' mean T where the policy's T varies with the state."
    )
    return Section(
        "fig5",
        title,
        PAPER["fig5"],
        [check],
        figures=[lam_slices_figure(slices)],
        tables=[table],
        notes=[note, *stand_in_notes({"autosafe": autosafe})],
        missing=missing,
    )


# --- Figure 6: continual learning -----------------------------------------------------------------

DEPLOY_ROWS = (
    ("seconds", "live learning (s)"),
    ("episodes", "episodes"),
    ("violations", "episodes ended by a violation"),
    ("return_first_fifth", "return, first fifth of the episodes"),
    ("return_last_fifth", "return, last fifth of the episodes"),
    ("actor_deadline_misses", "missed 50 Hz deadlines (actor)"),
    ("plant_missed_actions", "actions the plant missed"),
    ("weight_versions", "weight versions"),
    ("staleness_median_s", "weight staleness, median (s)"),
    ("staleness_max_s", "weight staleness, max (s)"),
    ("T_first", "mean T, first second"),
    ("T_last", "mean T, last second"),
    ("learner_updates", "learner updates"),
)


def summary_value(value: float | int | None) -> str:
    """A summary.json figure: integers with thousands separators, others to 4 digits."""
    if value is None:
        return "n/a"
    return f"{value:,}" if isinstance(value, int) else f"{value:.4g}"


def deploy_checks(summary: dict) -> list[Check]:
    """Figure 6's three claims: no violation, the return improves, the learned T falls."""

    def compare(claim: str, before: str, after: str, sign: int) -> Check:
        """``claim`` holds when ``after - before`` has the sign ``sign``."""
        a, b = summary.get(before), summary.get(after)
        if a is None or b is None:
            return missing_check(claim, f"{before} or {after} not in summary.json")
        verdict = "reproduced" if sign * (b - a) > 0 else "not reproduced"
        return Check(claim, verdict, f"{before} {a:.4g} -> {after} {b:.4g}.")

    violations = summary.get("violations")
    safe = (
        missing_check("No violation during live learning.", "no violations in summary.json")
        if violations is None
        else Check(
            "No violation during live learning.",
            "reproduced" if violations == 0 else "not reproduced",
            f"{violations} of {summary.get('episodes')} episodes ended by a violation.",
        )
    )
    return [
        safe,
        compare(
            "The return improves while learning.", "return_first_fifth", "return_last_fifth", 1
        ),
        compare("The learned T decreases over time.", "T_first", "T_last", -1),
    ]


def figure6_section(results: Path) -> Section:
    """Figure 6 / §6.3 from ``deploy-demo/summary.json`` (``make deploy-demo``, published)."""
    path = results / "deploy-demo" / "summary.json"
    title = "Figure 6 (§6.3): continual learning on a deployed policy"
    if not path.exists():
        claim = "Safe continual learning with a rising return and a falling T."
        return Section(
            "fig6",
            title,
            PAPER["fig6"],
            [missing_check(claim, "no deploy-demo/summary.json")],
            missing=[
                Missing(
                    "Figure 6: the continual-learning demo's summary",
                    "python -m experiments.deploy_demo --minutes 10 --publish",
                )
            ],
        )
    summary = json.loads(path.read_text())
    rows = [
        [label, summary_value(summary.get(key))] for key, label in DEPLOY_ROWS if key in summary
    ]
    note = (
        "Our plant is a simulated, mismatched cart-pole run in real time on localhost (plant, "
        "actor and learner processes; docs/deployment.md), not the paper's Raspberry Pi on "
        "hardware."
    )
    return Section(
        "fig6",
        title,
        PAPER["fig6"],
        deploy_checks(summary),
        figures=[deploy_figure(summary)],
        tables=[Table("deploy-demo/summary.json", ["", "measured"], rows)],
        notes=[note],
    )


# --- the page -------------------------------------------------------------------------------------

CSS = """
body { font-family: sans-serif; max-width: 70rem; margin: 2rem auto; padding: 0 1rem;
       line-height: 1.45; color: #222; }
table { border-collapse: collapse; margin: 0.6rem 0; font-size: 0.9rem; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.5rem; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
img { max-width: 100%; }
figure { margin: 0.8rem 0; }
figcaption, .caption { font-size: 0.85rem; color: #555; }
section { border-top: 1px solid #ddd; margin-top: 1.5rem; }
.paper { background: #f7f7fb; border-left: 4px solid #99a; padding: 0.4rem 0.8rem; }
.verdict { font-weight: bold; padding: 0 0.3rem; border-radius: 3px; white-space: nowrap; }
.v-reproduced { background: #cdeccd; }
.v-partly-reproduced { background: #f4ecc2; }
.v-not-reproduced { background: #f4d6c2; }
.v-contradicted { background: #f2b8b8; }
.v-missing { background: #ddd; }
code { background: #f3f3f3; padding: 0 0.2rem; }
"""


def esc(text: object) -> str:
    """``text`` escaped for HTML text and attribute values."""
    return html.escape(str(text), quote=True)


def verdict_html(verdict: str) -> str:
    """A coloured verdict label."""
    return f'<span class="verdict v-{verdict.replace(" ", "-")}">{esc(verdict)}</span>'


def table_html(table: Table) -> str:
    """A ``Table`` as an HTML table under its caption."""
    head = "".join(f"<th>{esc(h)}</th>" for h in table.header)
    body = "".join(
        "<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>" for row in table.rows
    )
    return f'<p class="caption">{esc(table.caption)}</p><table><tr>{head}</tr>{body}</table>'


def figure_html(figure: Figure) -> str:
    """A ``Figure`` as an embedded PNG (a data: URI) with its caption."""
    return (
        f'<figure><img alt="{esc(figure.caption)}" src="data:image/png;base64,'
        f'{figure.png_base64}"><figcaption>{esc(figure.caption)}</figcaption></figure>'
    )


def checks_html(checks: list[Check]) -> str:
    """The claims of a section with their verdicts and reasons."""
    rows = "".join(
        f'<tr data-verdict="{esc(c.verdict)}"><td>{esc(c.claim)}</td><td>{verdict_html(c.verdict)}'
        f"</td><td>{esc(c.reason)}</td></tr>"
        for c in checks
    )
    head = "<tr><th>claim</th><th>verdict</th><th>reason (from the data)</th></tr>"
    return f"<table>{head}{rows}</table>"


def section_html(section: Section) -> str:
    """One figure or claim: the paper's statement, our figures and numbers, the verdicts."""
    parts = [
        f'<section id="{section.key}" data-verdict="{esc(section.verdict)}">',
        f"<h2>{esc(section.title)} {verdict_html(section.verdict)}</h2>",
        f'<p class="paper"><b>The paper</b> (our paraphrase): {esc(section.paper)}</p>',
        "<h3>Our figures</h3>" if section.figures else "",
        *(figure_html(f) for f in section.figures),
        "<h3>Our numbers</h3>" if section.tables else "",
        *(table_html(t) for t in section.tables),
        *(f"<p>{esc(n)}</p>" for n in section.notes),
        "<h3>Verdict</h3>",
        checks_html(section.checks),
    ]
    if section.missing:
        items = "".join(f"<li>{esc(m.what)}</li>" for m in section.missing)
        parts.append(
            f'<p>Missing here (<a href="#missing">commands below</a>):</p><ul>{items}</ul>'
        )
    return "\n".join(p for p in parts if p) + "\n</section>"


def summary_html(sections: list[Section]) -> str:
    """The table of contents: every section's verdict and how many claims had data."""
    rows = []
    for s in sections:
        tested = sum(c.verdict != "missing" for c in s.checks)
        rows.append(
            f'<tr><td><a href="#{s.key}">{esc(s.title)}</a></td><td>'
            f"{verdict_html(s.verdict)}</td><td>{tested} of {len(s.checks)}</td></tr>"
        )
    head = "<tr><th>paper figure or claim</th><th>verdict</th><th>claims with data</th></tr>"
    return f'<section id="summary"><h2>Summary</h2><table>{head}{"".join(rows)}</table></section>'


def planned_runs(kept: Path) -> dict[RunKey, int]:
    """Seed-steps still to train of every run that ``make panels``' plan trains, by ``RunKey``:
    its seed groups added up, less those finished and kept under ``kept``."""
    from experiments.panels import PLAN, group_configs, group_state
    from experiments.sweep import run_name

    steps: dict[RunKey, int] = {}
    for group in PLAN:
        done = group_state(group, kept, kept) == "kept"
        for config in group_configs(group):
            key = (group.task, run_name(config), group.variant)
            left = 0 if done else config.seeds * config.total_steps
            steps[key] = steps.get(key, 0) + left
    return steps


def run_seed_steps(key: RunKey, planned: dict[RunKey, int]) -> int:
    """Seed-steps of one missing run: the plan's where it has the run, else 5 seeds at the
    paper's budget of its task and method."""
    from autosafe_jax.config import paper_config

    if key in planned:
        return planned[key]
    return 5 * paper_config(key[0], key[1].split("@")[0]).total_steps


def plan_text(keys: list[RunKey], planned: dict[RunKey, int]) -> str:
    """Whether ``make panels``' plan trains the runs ``keys``: all, none or how many."""
    inside = sum(key in planned for key in keys)
    if inside == len(keys):
        return "in make panels' plan"
    if not inside:
        return "not in make panels' plan"
    return f"{inside} of the {len(keys)} runs in make panels' plan"


def task_seed_steps(keys: list[RunKey], planned: dict[RunKey, int]) -> dict[str, int]:
    """The seed-steps of the runs ``keys``, added up by task."""
    by_task: dict[str, int] = {}
    for key in keys:
        by_task[key[0]] = by_task.get(key[0], 0) + run_seed_steps(key, planned)
    return by_task


class Budget(NamedTuple):
    """What the missing runs' training is measured against: ``planned``, the seed-steps left of
    each run ``make panels`` plans (``planned_runs``), and seed-steps/s by task of the kept
    groups (``panels.kept_rates``): ``rates`` at their median chunks, ``sitting_rates`` over
    their sittings."""

    planned: dict[RunKey, int]
    rates: dict[str, float]
    sitting_rates: dict[str, float]


def hours_text(task: str, steps: int, budget: Budget) -> str:
    """``about H h`` at ``task``'s rate in ``budget.rates`` (``about H–H' h`` where its
    sittings' rate gives more), or that it has none."""
    if task not in budget.rates:
        return "no kept seed group to time it yet"
    fast, slow = (f"{steps / r[task] / 3600:.1f}" for r in (budget.rates, budget.sitting_rates))
    return f"about {fast} h" if slow == fast else f"about {fast}–{slow} h"


def cost_text(keys: list[RunKey], budget: Budget) -> str:
    """The training the runs ``keys`` need: seed-steps, hours at each task's rates in
    ``budget`` and whether ``make panels`` plans them."""
    parts = [
        f"{steps_text(steps)} seed-steps, {hours_text(task, steps, budget)}"
        if steps
        else "all its seed groups are kept under units/: publish merges them"
        for task, steps in task_seed_steps(keys, budget.planned).items()
    ]
    return "; ".join([*parts, plan_text(keys, budget.planned)])


def missing_total(sections: list[Section], budget: Budget) -> str:
    """One paragraph: the training all missing items need together (each run once), by task."""
    keys = list(dict.fromkeys(k for s in sections for m in s.missing for k in m.runs))
    if not keys:
        return ""
    planned, rates = budget.planned, budget.rates
    by_task = task_seed_steps(keys, planned)
    tasks = "; ".join(
        f"{TASK_LABELS[t]} {steps_text(n)} ({hours_text(t, n, budget)})" for t, n in by_task.items()
    )

    def rated(by_task: dict[str, float]) -> str:
        return ", ".join(f"{TASK_LABELS[t]} {r:.0f}" for t, r in sorted(by_task.items()))

    basis = (
        f" The hours are at the seed-steps/s of each task's kept seed groups (their done.json "
        f"under units/): at their median chunks ({rated(rates)}), what they train at with "
        f"little else running, to their sittings' rate ({rated(budget.sitting_rates)}), "
        "pauses and work beside them included."
        if rates
        else ""
    )
    text = (
        f"In all, the missing runs need {steps_text(sum(by_task.values()))} seed-steps: "
        f"{tasks}. {sum(k in planned for k in keys)} of these {len(keys)} runs are in "
        f"make panels' plan.{basis}"
    )
    return f"<p>{esc(text)}</p>"


def missing_html(sections: list[Section], budget: Budget) -> str:
    """Every missing item, by section, with the command that would produce it and the training
    it needs (``cost_text``)."""
    blocks = []
    for s in sections:
        if s.missing:
            items = "".join(
                f"<li>{esc(m.what)}: <code>{esc(m.command)}</code>"
                + (f" ({esc(cost_text(list(m.runs), budget))})" if m.runs else "")
                + "</li>"
                for m in s.missing
            )
            blocks.append(f'<h3><a href="#{s.key}">{esc(s.title)}</a></h3><ul>{items}</ul>')
    body = "".join(blocks) or "<p>Nothing is missing.</p>"
    intro = (
        "<p>Results these items need are not under the results directory yet. Each line "
        "names the run, the command that produces and publishes it, and the training it still "
        "needs (5 seeds a run, less the seed groups of make panels already kept under "
        "units/).</p>"
    )
    total = missing_total(sections, budget)
    return f'<section id="missing"><h2>Missing</h2>{intro}{total}{body}</section>'


def rules_html() -> str:
    """The verdict rules (``RULES``) as a list."""
    items = "".join(f"<li>{esc(r)}</li>" for r in RULES)
    return f'<section id="rules"><h2>Verdict rules</h2><ul>{items}</ul></section>'


def render_page(sections: list[Section], results_label: str, budget: Budget) -> str:
    """The whole page: summary, one section per figure or claim, missing items (with the
    training they need, against ``budget``) and the rules."""
    intro = (
        f"<p>Built by <code>make report</code> (<code>python -m experiments.report</code>) "
        f"from the committed results under <code>{esc(results_label)}</code> only; every number "
        "and figure below is computed from those files. The paper's statements are paraphrased, "
        "with their section or figure. Verdicts follow the rules at the end.</p>"
    )
    return "\n".join(
        [
            '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">',
            "<title>AutoSafe: the paper's claims beside our results</title>",
            f"<style>{CSS}</style>\n</head>\n<body>",
            "<h1>AutoSafe: the paper's §6 and Appendix E beside our results</h1>",
            intro,
            summary_html(sections),
            *(section_html(s) for s in sections),
            missing_html(sections, budget),
            rules_html(),
            "</body>\n</html>\n",
        ]
    )


def build_sections(results: Path, envelopes: Path) -> list[Section]:
    """Every figure and claim of §6 and Appendix E, in the paper's order."""
    return [
        *(figure4_section(results, task) for task in TASKS),
        families_section(results),
        figure5_section(results, envelopes),
        figure6_section(results),
        s62_section(results),
        e1_section(results),
        e2_section(results),
        e3_section(results),
        e4_section(results),
        e5_section(results, envelopes),
        e6_section(results),
    ]


def build_report(results: Path, out: Path, envelopes: Path = Path("lmi/envelopes")) -> Path:
    """Write the page for ``results`` to ``out`` (atomically) and return ``out``."""
    from autosafe_jax.storage import atomic_write

    if not results.is_dir():
        raise SystemExit(f"error: no results directory {results}")
    from experiments.panels import PLAN, kept_rates

    kept = results / "units"
    budget = Budget(planned_runs(kept), kept_rates(PLAN, kept), kept_rates(PLAN, kept, False))
    page = render_page(build_sections(results, envelopes), results.as_posix(), budget).encode()
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda f: f.write(page))
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m experiments.report [--results DIR] [--out FILE]``."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--results", default="docs/results", help="committed results root")
    parser.add_argument("--out", default="docs/report.html", help="the page to write")
    parser.add_argument(
        "--envelopes", default="lmi/envelopes", help="committed envelopes (Figure 5's slices)"
    )
    args = parser.parse_args(argv)
    out = build_report(Path(args.results), Path(args.out), Path(args.envelopes))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
