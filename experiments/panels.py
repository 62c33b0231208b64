"""The paper-budget runs still to train, as seed groups that each finish within one sitting of a
2-core machine, and the command that trains them in turn and keeps every finished group.

    python -m experiments.panels --list --out runs/panels      # the plan, and how far it is
    python -m experiments.panels --out runs/panels             # train what is left, in order
    python -m experiments.panels --out runs/panels --keep-only # keep the started groups now
    python -m experiments.panels --out runs/panels --within 1  # only what ends within an hour

A group is one ``experiments.sweep`` (``--seeds N --seed FIRST``, its own output root
``<out>/seed<FIRST>``), so it resumes from its checkpoints when started again, and the same
command on the same device count and the same kind of CPU repeats its numbers. Each finished
group's small files are copied at once to ``--kept`` (default ``docs/results/units``:
``seed<FIRST>/<task>/<run>/``), which is committed and so outlives the machine; a group
found finished there is not trained again even when ``--out`` is new. ``--keep-only`` copies
every started group (an unfinished one with the curve it has reached) without training. When
every group of a run is kept, the line of ``--list`` names the ``experiments.publish`` command
that merges them into ``docs/results/<task>/`` (getting-started.md, "A sweep in seed groups").

``PLAN`` holds the quadrotor's and the quadruped's Figure 4 methods (issue 14, in its order) in
groups of at most two runs, one per core, each followed by one of issue 18's shorter runs
(E.6's goals, E.2's and E.3's variants, CBF; 5 seeds each) while those last, so that the two
fill a sitting; the last short group is the quadruped's AutoSafe without the warm-up (issue 14),
a variant kept in a root of its own (``seed0-no-warmup``) and not merged into ``docs/results``.
After all of them come the quadrotor's T schedules (issue 18's E.2 there), so that they hold back
none of the others.

A method without a partner leaves its seed 4 as a group of one run. Such a group trains on one
device (``--devices 1``), and ``train`` runs it beside the plan's next one-device group, each
sweep in its own process pinned to its own share of the cores (``--cpus``): one run alone in a
two-device program would leave a core computing a padding copy. The pair's numbers are each
run's own; its command run alone repeats them.

The quadrotor's and the quadruped's Figure 4 methods that had not started when the learning
check of bfloat16 products passed (docs/performance.md, "bfloat16 products") may train with them
(``BFLOAT16`` in ``PLAN``), so may the quadrotor's CBF runs and the quadruped's no-warm-up runs;
the quadrotor's AutoSafe and SAC had started and keep float32 for all five seeds
(``FLOAT32_STARTED``), and the cart-pole and glucose ablations keep float32, the precision of the
Figure 4 runs they are compared with. bfloat16 is faster only on a CPU that multiplies it
natively (AVX512-BF16 or AMX), and slower than float32 elsewhere, so ``for_this_machine``
settles each such group when the command starts: a method whose runs have started keeps their
precision (its five seeds are merged, and a run resumes only in its own precision); one that
has not trains in bfloat16 on such a CPU and in float32 on another.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

DEFAULT_KEPT = Path("docs/results/units")
BFLOAT16 = ("--set", "matmul_dtype=bfloat16")
FLOAT32_STARTED = {("quadrotor", "autosafe"), ("quadrotor", "sac")}


@dataclass(frozen=True)
class Group:
    """One sweep of ``methods`` x seeds ``first`` .. ``first + seeds - 1`` on ``task``, with
    ``env`` (``key=value`` overrides, the sweep's ``--env``). A ``variant`` (a name, with its
    extra sweep ``options``) trains outside the paper's configuration in a root of its own, so
    its runs, named like the Figure 4 ones, never meet them."""

    task: str
    methods: tuple[str, ...]
    seeds: int
    first: int
    env: tuple[str, ...] = ()
    variant: str = ""
    options: tuple[str, ...] = ()
    devices: int | None = None  # the sweep's --devices; None: the sweep's default

    def label(self) -> str:
        """``task methods seeds first-last env [variant] bfloat16 1-device``, e.g. ``cartpole
        simplex seeds 0-4 x_goal=0.0``; ``bfloat16`` when the group trains with bfloat16
        products, ``1-device`` when it trains on one device (beside another such group)."""
        seeds = f"seeds {self.first}-{self.first + self.seeds - 1}"
        variant = [f"[{self.variant}]"] if self.variant else []
        products = ["bfloat16"] if BFLOAT16[1] in self.options else []
        devices = [f"{self.devices}-device"] if self.devices else []
        words = [self.task, ",".join(self.methods), seeds, *self.env, *variant, *products]
        return " ".join([*words, *devices])

    def argv(self, out: Path) -> list[str]:
        """The ``experiments.sweep`` arguments of this group, writing under ``out``."""
        argv = ["--task", self.task, "--methods", ",".join(self.methods)]
        argv += ["--seeds", str(self.seeds), "--seed", str(self.first)]
        argv += [arg for pair in self.env for arg in ("--env", pair)]
        argv += ["--devices", str(self.devices)] if self.devices else []
        return [*argv, *self.options, "--out", str(group_root(out, self)), "--no-plot"]

    @property
    def runs(self) -> int:
        """How many runs (method x seed) the group's sweep trains."""
        return len(self.methods) * self.seeds


def group_root(root: Path, group: Group) -> Path:
    """The output root of ``group`` under ``root``: ``<root>/seed<first>``, with
    ``-<variant>`` for a variant."""
    return root / (f"seed{group.first}-{group.variant}" if group.variant else f"seed{group.first}")


def method_groups(task: str, method: str, partner: str | None = None) -> list[Group]:
    """``method``'s five seeds on ``task``: two groups of two, then seed 4, beside
    ``partner``'s seed 4 in one program where given (a pair the grid trains together), else
    alone on one device (``train`` runs it beside the next such group)."""
    if partner is None:
        last = Group(task, (method,), 1, 4, devices=1)
    else:
        last = Group(task, (method, partner), 1, 4)
    return [Group(task, (method,), 2, 0), Group(task, (method,), 2, 2), last]


def figure4_groups() -> list[Group]:
    """Issue 14's order: AutoSafe, SAC and Simplex on the quadrotor, then on the quadruped,
    then the other methods on each (Residual pairs with Simplex, SAC with AutoSafe, so their
    seed 4 shares a program), then the quadrotor's CBF runs (issue 18's E.5)."""

    def first_three(task: str) -> list[Group]:
        return [
            *method_groups(task, "autosafe", "sac"),
            *method_groups(task, "sac")[:2],
            *method_groups(task, "simplex", "residual"),
        ]

    def the_rest(task: str) -> list[Group]:
        groups = method_groups(task, "residual")[:2]
        for method in ("adalam", "lyapunov", "lagrangian"):
            groups += method_groups(task, method)
        return groups

    tasks = ("quadrotor", "quadruped")
    groups = [g for t in tasks for g in first_three(t)] + [g for t in tasks for g in the_rest(t)]
    return [with_products(g) for g in groups + method_groups("quadrotor", "cbf")]


def with_products(group: Group) -> Group:
    """``group`` with ``BFLOAT16`` among its options unless one of its methods began in float32
    (``FLOAT32_STARTED``): a method's seed groups all share one precision."""
    if any((group.task, m) in FLOAT32_STARTED for m in group.methods):
        return group
    return dataclasses.replace(group, options=(*group.options, *BFLOAT16))


def ablation_groups() -> list[Group]:
    """Issue 18's shorter runs in its order, 5 seeds each: E.6 (cart-pole's goal moved; its
    own goal 0.1 is the Figure 4 runs), E.2 (T scheduled), E.3 (AdaLam's variants), E.5 (CBF),
    then issue 14's quadruped AutoSafe without the warm-up (``NO_WARMUP``)."""
    goals = [
        Group("cartpole", (m,), 5, 0, (f"x_goal={goal}",))
        for goal in ("0.0", "0.2", "0.3")
        for m in ("autosafe", "simplex")
    ]
    variants = [
        Group(task, (m,), 5, 0)
        for pair in (("autosafe-linear", "autosafe-exp"), ("adalam-exp", "adalam-learned"))
        for task in ("cartpole", "glucose")
        for m in pair
    ]
    return [*goals, *variants, Group("cartpole", ("cbf",), 5, 0), NO_WARMUP]


# Issue 14's quadruped remark: AutoSafe's early violations without the warm-up (the Figure 4
# runs have the default 1000 steps). AutoSafe's learned T ignores training progress, so these
# 10^5 steps are the Figure 4 runs' first 10^5 but for the warm-up.
NO_WARMUP = Group(
    "quadruped",
    ("autosafe",),
    5,
    0,
    variant="no-warmup",
    options=("--warmup-steps", "0", "--steps", "100000", *BFLOAT16),
)


def quadrotor_schedule_groups() -> list[Group]:
    """Issue 18's E.2 on the quadrotor: AutoSafe with T on the linear and on the exponential
    schedule, 5 seeds x 10^6 steps each, their seed 4 in one program. They stay in float32, the
    precision of the quadrotor AutoSafe runs they are compared with."""
    linear, exp = "autosafe-linear", "autosafe-exp"
    return [*method_groups("quadrotor", linear, exp), *method_groups("quadrotor", exp)[:2]]


def build_plan() -> list[Group]:
    """The order of training: each Figure 4 group (about 1.7 h on the quadrotor, 2 h on the
    quadruped on a Zen 3) followed by one shorter ablation group (25-50 min) while those last,
    then the quadrotor's E.2 groups (``quadrotor_schedule_groups``), last so that they never
    hold back a Figure 4 group."""
    quad, short = figure4_groups(), ablation_groups()
    plan: list[Group] = []
    for i in range(max(len(quad), len(short))):
        plan += quad[i : i + 1] + short[i : i + 1]
    return plan + quadrotor_schedule_groups()


PLAN = build_plan()


def recorded_products(run_dir: Path) -> str:
    """The ``matmul_dtype`` in ``run_dir/config.json`` (float32 where it has none: older runs)."""
    import json

    return json.loads((run_dir / "config.json").read_text()).get("matmul_dtype", "float32")


def linked_methods(plan: list[Group], group: Group) -> set[str]:
    """``group``'s methods and every method that shares a group of ``plan`` (same task, ``env``
    and variant) with one of them, and so on: the methods that must share one precision."""
    same = [g for g in plan if (g.task, g.env, g.variant) == (group.task, group.env, group.variant)]
    methods, grown = set(group.methods), True
    while grown:
        grown = False
        for other in same:
            if methods & set(other.methods) and not set(other.methods) <= methods:
                methods, grown = methods | set(other.methods), True
    return methods


def started_products(plan: list[Group], group: Group, out: Path, kept: Path) -> set[str]:
    """The precisions already fixed for ``group``: those of the runs of its ``linked_methods``
    (same task, ``env`` and variant), in any group of ``plan``, that are finished under
    ``kept`` or started under ``out`` (a kept unfinished run trains again from the start, so it
    fixes nothing)."""
    linked, found = linked_methods(plan, group), set()
    for other in plan:
        if (other.task, other.env, other.variant) != (group.task, group.env, group.variant):
            continue
        for method, name in zip(other.methods, run_names(other), strict=True):
            if method not in linked:
                continue
            for root, states in ((kept, ("finished",)), (out, ("started", "finished"))):
                run_dir = group_root(root, other) / other.task / name
                if run_state(run_dir) in states:
                    found.add(recorded_products(run_dir))
    return found


def for_this_machine(plan: list[Group], out: Path, kept: Path, fast: bool) -> list[Group]:
    """``plan`` with the precision of each group that may train with bfloat16 products
    (``BFLOAT16`` among its options) settled: that of its methods' started runs
    (``started_products``), else bfloat16 where ``fast`` (the CPU multiplies bfloat16 natively:
    ``host.fast_bfloat16``) and float32 where not. Two started precisions in one group raise a
    ``ValueError`` naming them."""
    settled = []
    for group in plan:
        if BFLOAT16[1] not in group.options:
            settled.append(group)
            continue
        found = started_products(plan, group, out, kept)
        if len(found) > 1:
            raise ValueError(
                f"{group.label()}: its methods' runs started with different products "
                f"{sorted(found)}; expected one precision per method"
            )
        dtype = found.pop() if found else ("bfloat16" if fast else "float32")
        settled.append(group if dtype == "bfloat16" else in_float32(group))
    return settled


def in_float32(group: Group) -> Group:
    """``group`` without its ``BFLOAT16`` option pair (itself if it has none)."""
    options = group.options
    at = [i for i in range(len(options)) if options[i : i + 2] == BFLOAT16]
    if not at:
        return group
    return dataclasses.replace(group, options=options[: at[0]] + options[at[0] + 2 :])


def group_configs(group: Group) -> list:
    """The ``TrainConfig`` of each run of the group's sweep, as the sweep builds them."""
    from experiments.sweep import build_parser, parse_methods, sweep_config

    args = build_parser().parse_args(group.argv(Path("unused")))
    return [sweep_config(args, m) for m in parse_methods(args.methods)]


def run_names(group: Group) -> list[str]:
    """The run directory names the group's sweep writes (``experiments.sweep.run_name``)."""
    from experiments.sweep import run_name

    return [run_name(c) for c in group_configs(group)]


def group_left(group: Group, out: Path, kept: Path) -> int:
    """Seed-steps the group still has to train (none once kept; ``sweep.seed_steps_left``)."""
    from experiments.sweep import run_name, seed_steps_left

    if group_state(group, out, kept) == "kept":
        return 0
    root = group_root(out, group) / group.task
    return sum(seed_steps_left(c, root / run_name(c)) for c in group_configs(group))


def kept_rates(plan: list[Group], kept: Path, median: bool = True) -> dict[str, float]:
    """Per task, the mean seed-steps/s of the programs of its kept groups of more than one run
    (their ``done.json``); tasks without one are absent. ``median``: each program's rate at
    its median chunk, what it trains at with little else running; else over its sittings (all
    its seed-steps over all its time in chunks: slow chunks beside other work and pauses
    included). Each falls back to the other where a ``done.json`` lacks it."""
    import json

    fields = ["median_seed_steps_per_s", "seed_steps_per_s"]
    if not median:
        fields.reverse()

    rates: dict[str, list[float]] = {}
    for group in plan:
        if group.runs == 1:  # one core's rate, beside another group: not the machine's
            continue
        for name in run_names(group):
            done = group_root(kept, group) / group.task / name / "done.json"
            if not done.exists():
                continue
            record = json.loads(done.read_text())
            rate = record.get(fields[0]) or record.get(fields[1])
            if rate:
                rates.setdefault(group.task, []).append(float(rate))
    return {task: sum(r) / len(r) for task, r in rates.items()}


def projection(plan: list[Group], out: Path, kept: Path) -> list[str]:
    """Per task, the seed-steps left and the hours they take at the kept groups' rate."""
    left: dict[str, int] = {}
    for group in plan:
        left[group.task] = left.get(group.task, 0) + group_left(group, out, kept)
    rates, sittings = kept_rates(plan, kept), kept_rates(plan, kept, median=False)
    lines = []
    for task, steps in left.items():
        if not steps:
            lines.append(f"{task}: nothing left")
        elif task in rates:
            hours = steps / rates[task] / 3600
            slower = steps / sittings[task] / 3600
            lines.append(
                f"{task}: {steps:.3g} seed-steps left, about {hours:.1f} h at "
                f"{rates[task]:.0f} seed-steps/s (the mean of its kept groups' median chunks; "
                f"{slower:.1f} h at {sittings[task]:.0f}, their sittings' rate)"
            )
        else:
            lines.append(f"{task}: {steps:.3g} seed-steps left (no kept group gives a rate yet)")
    return lines


def run_state(run_dir: Path) -> str:
    """``finished``, ``started`` (it has metric rows) or ``new``."""
    if (run_dir / "done.json").exists():
        return "finished"
    return "started" if (run_dir / "metrics.jsonl").exists() else "new"


def group_state(group: Group, out: Path, kept: Path) -> str:
    """``kept`` (finished, and its files are under ``kept``), ``finished`` (under ``out``
    only), ``started`` or ``new``."""
    names = run_names(group)
    if all(run_state(group_root(kept, group) / group.task / n) == "finished" for n in names):
        return "kept"
    states = {run_state(group_root(out, group) / group.task / n) for n in names}
    if states == {"finished"}:
        return "finished"
    return "started" if states - {"new"} else "new"


def keep(group: Group, out: Path, kept: Path) -> None:
    """Copy the group's runs' small files from ``out`` to ``kept`` (``publish_task``) and say
    where they went."""
    from experiments.publish import publish_task

    names = run_names(group)
    publish_task(group.task, group_root(out, group), group_root(kept, group), names)
    print(f"kept {group_root(kept, group) / group.task}: {', '.join(names)}", flush=True)


MARGIN = 1.1  # a group fits the time left if its chunks at the kept sittings' rate, plus 10 %, do


def group_rate(group: Group, plan: list[Group], kept: Path) -> float | None:
    """The seed-steps/s ``group`` is expected to train at in a sitting: its task's rate over
    the sittings of ``plan``'s kept groups (``kept_rates``, ``median=False``: a sitting has
    the same pauses and work beside it), half that for a group of one run (one of the two
    cores); None without a rate for its task."""
    rate = kept_rates(plan, kept, median=False).get(group.task)
    if rate is None:
        return None
    return rate / 2 if group.runs == 1 else rate


def fits(
    groups: list[Group], plan: list[Group], out: Path, kept: Path, seconds_left: float
) -> tuple[bool, str]:
    """Whether ``groups`` (one, or a pair side by side) finish within ``seconds_left``: each
    group's seed-steps left at its ``group_rate`` times ``MARGIN`` (compile, evaluation and the
    machine's swings), the longest of them; and a line saying why not. A task that no kept
    group gives a rate never fits."""
    what = " beside ".join(g.label() for g in groups)
    rates = [group_rate(g, plan, kept) for g in groups]
    if None in rates:
        task = groups[rates.index(None)].task
        return False, f"left for later: {what} (no kept {task} group gives a rate yet)"
    need = max(MARGIN * group_left(g, out, kept) / r for g, r in zip(groups, rates, strict=True))
    if need > seconds_left:
        shown = " and ".join(f"{r:.0f}" for r in rates)
        return False, (
            f"left for later: {what} needs about {need / 3600:.1f} h at {shown} "
            f"seed-steps/s, {max(seconds_left, 0) / 3600:.1f} h are left"
        )
    return True, ""


def partner(plan: list[Group], group: Group, out: Path, kept: Path) -> Group | None:
    """The group that trains beside the one-device ``group``: the plan's next one-device
    group after it that is neither kept nor finished (None for other groups, or none left)."""
    if group.devices != 1:
        return None
    later = plan[plan.index(group) + 1 :]
    for other in later:
        if other.devices == 1 and group_state(other, out, kept) in ("new", "started"):
            return other
    return None


def train(
    plan: list[Group],
    out: Path,
    kept: Path,
    within_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """Train every group of ``plan`` not yet finished, in order, each sweep in its own process
    (it sets the device count before jax starts), keeping each as soon as it finishes; a
    one-device group trains beside its ``partner``. With ``within_s``, a group (or pair) that
    would not finish within that many seconds of the start (``fits``) is left for a later
    sitting (a pair that does not fit is tried as its first group alone) and the next one
    that would is trained. Returns the first failing sweep's exit code (0 when all finished
    or left)."""
    deadline = None if within_s is None else clock() + within_s
    for group in plan:
        state = group_state(group, out, kept)
        if state == "kept":
            continue
        if state == "finished":
            keep(group, out, kept)
            continue
        batch = [group, *filter(None, [partner(plan, group, out, kept)])]
        if deadline is not None:
            ok, why = fits(batch, plan, out, kept, deadline - clock())
            if not ok and len(batch) == 2:
                batch = [group]
                ok, why = fits(batch, plan, out, kept, deadline - clock())
            if not ok:
                print(why, flush=True)
                continue
        if code := train_side_by_side(batch, out, kept):
            return code
    return 0


def train_side_by_side(groups: list[Group], out: Path, kept: Path) -> int:
    """Train ``groups`` at once, each sweep in its own process on its own share of the cores
    (``host.split_cpus``; unpinned where there are fewer cores than sweeps), keeping each as
    soon as its sweep ends well; the first failing sweep's exit code once all have ended,
    else 0."""
    from autosafe_jax.host import split_cpus
    from experiments.sweep import run_in_process, start_in_process, wait_in_process

    if len(groups) == 1:
        code = run_in_process(groups[0].argv(out))
        if not code:
            keep(groups[0], out, kept)
        return code
    # Unpinned, two one-device sweeps on two cores interrupt each other's thread pools; the
    # pinned pair was faster on both the quadrotor and the quadruped (docs/performance.md).
    shares = split_cpus(len(groups))
    pinned = [["--cpus", c] for c in shares] if shares else [[] for _ in groups]
    running = {start_in_process(g.argv(out) + p): g for g, p in zip(groups, pinned, strict=True)}
    first_failure = 0
    while running:
        ended = [proc for proc in running if proc.poll() is not None]
        for proc in ended:
            group = running.pop(proc)
            if code := wait_in_process(proc):
                first_failure = first_failure or code
            else:
                keep(group, out, kept)
        if running and not ended:
            time.sleep(POLL_S)
    return first_failure


POLL_S = 5.0  # how often train_side_by_side looks for an ended sweep


def keep_started(plan: list[Group], out: Path, kept: Path) -> list[Group]:
    """``--keep-only``: copy every started or finished group not yet kept; the groups copied."""
    copied = [g for g in plan if group_state(g, out, kept) in ("started", "finished")]
    for group in copied:
        keep(group, out, kept)
    return copied


def last_step(group: Group, root: Path) -> int:
    """The last env step every run of the group under ``root`` recorded (0 when none)."""
    from autosafe_jax.runner import read_metrics

    steps = []
    for name in run_names(group):
        rows = read_metrics(group_root(root, group) / group.task / name)
        steps.append(max((r["step"] for r in rows), default=0))
    return min(steps)


def publish_commands(plan: list[Group], out: Path, kept: Path) -> list[str]:
    """For each run of the plan whose groups are all kept, the command that merges them into
    ``docs/results/<task>/`` (and redraws the task's figure), that run only (``--only``): its
    roots may hold another run's groups that are not all there yet."""
    groups_of: dict[tuple[str, str], list[Group]] = {}
    for group in plan:
        if group.variant:  # kept where it is: docs/results/<task>/ holds the paper's runs
            continue
        for name in run_names(group):
            groups_of.setdefault((group.task, name), []).append(group)
    commands = []
    for (task, name), groups in groups_of.items():
        if all(group_state(g, out, kept) == "kept" for g in groups):
            roots = " ".join(f"--runs {group_root(kept, g)}" for g in groups)
            command = f"python -m experiments.publish --task {task} {roots} --only {name}"
            commands.append(f"{task}/{name}: {command}")
    return commands


def listing(plan: list[Group], out: Path, kept: Path) -> str:
    """``--list``: one line per group (its sweep, its state, how far a started one is), then
    the publish command of every run whose groups are all kept."""
    lines = []
    for i, group in enumerate(plan, 1):
        state = group_state(group, out, kept)
        if state == "started":
            state += f" at step {last_step(group, out)}"
        lines.append(f"{i:2d}. {group.label():55s} {state}")
    lines += ["", *projection(plan, out, kept)]
    ready = publish_commands(plan, out, kept)
    if ready:
        lines += ["", "all groups kept; merge them into docs/results with:", *ready]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point: list the plan, keep the started groups, or train what is left."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.panels",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, required=True, help="the groups' sweeps write here")
    parser.add_argument("--kept", type=Path, default=DEFAULT_KEPT, help="finished groups' copies")
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--list", action="store_true", help="print the plan and its state")
    action.add_argument("--keep-only", action="store_true", help="copy started groups, train none")
    parser.add_argument(
        "--within",
        type=float,
        default=None,
        metavar="HOURS",
        help="train only the groups that finish within HOURS from now at the rate their "
        "task's kept groups had over their sittings (the end of a sitting); the others wait "
        "for a later run",
    )
    args = parser.parse_args(argv)
    if args.within is not None and not args.within > 0:
        parser.error(f"--within {args.within}: expected a positive number of hours")
    from autosafe_jax.host import fast_bfloat16

    plan = for_this_machine(PLAN, args.out, args.kept, fast_bfloat16())
    if args.list:
        print(listing(plan, args.out, args.kept))
        return 0
    if args.keep_only:
        keep_started(plan, args.out, args.kept)
        return 0
    return train(plan, args.out, args.kept, None if args.within is None else args.within * 3600)


if __name__ == "__main__":
    sys.exit(main())
