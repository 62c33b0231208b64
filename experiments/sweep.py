"""Run the paper's experiments for one task: every requested method, all seeds, then plot.

    python -m experiments.sweep --task cartpole --seeds 5
    make sweep TASK=glucose SEEDS=5 METHODS=sac,autosafe STEPS=20000

Re-running the same command skips finished runs and resumes interrupted ones from their last
checkpoint, so a long sweep can be completed after any interruption. Results live under
``<out>/<task>/<method>/`` (see ``autosafe_jax.runner`` for the files). With ``--cluster`` each
program is a Ray task instead (``experiments.cluster``); without it Ray is never imported.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from autosafe_jax.stop import hold_stop_signals  # the standard library only

if __name__ == "__main__":
    # Before JAX imports (the first seconds): a Ctrl-C then ends the sweep with its one-line
    # message when training would begin, not with a traceback, nor lost in JAX's GC callback.
    hold_stop_signals()

from autosafe_jax.config import WARMUP_ACTIONS, TrainConfig, paper_config  # noqa: E402
from autosafe_jax.host import pin_to_cpus  # noqa: E402
from autosafe_jax.methods import method_names  # noqa: E402
from autosafe_jax.tasks import task_names  # noqa: E402

# The methods of the paper's Figure 4, AutoSafe, SAC and Simplex first (the comparison that
# matters most is complete soonest); the CBF filter (App. E.5), the AdaLam variants (E.3) and
# the temperature ablations (E.2) run when named in --methods.
PAPER_METHODS = ("autosafe", "sac", "simplex", "adalam", "residual", "lyapunov", "lagrangian")
DEFAULT_DEVICES = 2
# A compile cache for every sweep that names none (one for all of a user's results, or a test
# session's); ``--compile-cache`` wins over it.
CACHE_VARIABLE = "AUTOSAFE_COMPILE_CACHE"


def use_cpu_devices(count: int) -> None:
    """Split the host CPU into ``count`` JAX devices; call before JAX runs its first operation."""
    if count < 1:
        raise SystemExit(f"error: --devices must be a positive device count, got {count}")
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError as error:
        raise SystemExit(f"error: cannot set {count} CPU devices: {error}") from error


def parse_methods(text: str | None) -> list[str]:
    """Comma-separated method names (default: the paper's set); unknown, empty or repeated
    names are an error."""
    if not text:
        return list(PAPER_METHODS)
    names = [m.strip() for m in text.split(",")]
    if "" in names:
        raise SystemExit(
            f"error: --methods {text!r} has an empty entry (number {names.index('') + 1}); "
            "expected comma-separated method names"
        )
    twice = sorted({m for m in names if names.count(m) > 1})
    if twice:
        raise SystemExit(f"error: --methods {text!r} names {', '.join(twice)} more than once")
    valid = method_names()
    unknown = [m for m in names if m not in valid]
    if unknown:
        raise SystemExit(f"error: unknown method(s) {unknown}; valid methods: {', '.join(valid)}")
    return names


def build_parser() -> argparse.ArgumentParser:
    """The CLI (``--help`` explains every option)."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_options(parser)
    add_output_options(parser)
    add_cluster_options(parser)
    return parser


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """The options that choose the runs and their configuration."""
    parser.add_argument("--task", required=True, help=f"one of: {', '.join(task_names())}")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per method (default 5)")
    parser.add_argument(
        "--methods",
        default=None,
        help=f"comma-separated subset of: {', '.join(method_names())} "
        f"(default: {','.join(PAPER_METHODS)})",
    )
    parser.add_argument(
        "--steps", type=int, default=None, help="env steps per seed (default: the paper's)"
    )
    parser.add_argument(
        "--chunk-steps",
        type=int,
        default=None,
        help="steps per jitted chunk = evaluation period (default 10000, Table 1)",
    )
    parser.add_argument(
        "--warmup-steps",
        type=int,
        default=None,
        help="env steps before the first update (default the paper's 1000); lower it for "
        "short smoke sweeps, which otherwise never update",
    )
    parser.add_argument(
        "--warmup-actions",
        choices=WARMUP_ACTIONS,
        default=None,
        help="what a_theta is during the warm-up, still composed by the method: 'uniform' in "
        "the action box, or 'policy', the fresh actor's samples (default the task's: policy on "
        "quadrotor, uniform elsewhere)",
    )
    parser.add_argument("--seed", type=int, default=0, help="base seed (seed i = base + i)")
    add_variant_options(parser)


def add_variant_options(parser: argparse.ArgumentParser) -> None:
    """The options that make a variant of the runs (environment, plant, any config field)."""
    parser.add_argument(
        "--env",
        dest="env_settings",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set a parameter of the task's environment, e.g. --env x_goal=0.2 (repeatable; a "
        "tuple is comma-separated: --env goal=1,1,2). Recorded in config.json, and part of the "
        "run directory's name (<out>/<task>/<method>@x_goal=0.2), so variants never collide",
    )
    parser.add_argument(
        "--randomise",
        action="store_true",
        help="draw each episode's plant (training and evaluation) uniformly from the uncertain "
        "range the task's model declares (UNCERTAIN in lmi/models/<task>.py): domain "
        "randomisation. Recorded in config.json (randomise_plant) and in the run directory's "
        "name (<out>/<task>/<method>@randomised)",
    )
    parser.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="set any TrainConfig field for every method of the sweep, e.g. --set gamma=0.995 "
        "--set cost_budget=0.02 --set hidden=64,64 (repeatable; recorded in each run's "
        "config.json; docs/getting-started.md lists the fields)",
    )


def add_output_options(parser: argparse.ArgumentParser) -> None:
    """Where results go, the devices, the program layout and what is printed."""
    parser.add_argument("--out", default="runs", help="results root (default: runs/)")
    parser.add_argument(
        "--devices",
        type=int,
        default=DEFAULT_DEVICES,
        help=f"CPU devices to shard the seeds over (default {DEFAULT_DEVICES}, one per core of "
        "the machine the committed results come from). The same seed gives the same numbers "
        "only with the same device count, because XLA picks kernels by the per-device batch; "
        "on a GPU or TPU this is ignored",
    )
    parser.add_argument(
        "--cpus",
        default=None,
        metavar="CORES",
        help="run this sweep on these CPU cores only (e.g. 0, or 0,1, or 0-3; default: all it "
        "may use). Numbers do not change; two sweeps side by side on one core each do not "
        "interrupt each other's threads (make panels pins its one-device groups so)",
    )
    parser.add_argument(
        "--one-method-at-a-time",
        action="store_true",
        help="train each method in its own program, one after another (the default trains "
        "methods that can share one together: autosafe_jax.grid)",
    )
    parser.add_argument(
        "--runs-per-device",
        type=int,
        default=None,
        help="most runs (seeds of all methods) one grid program puts on each device (default "
        "5 on CPU, where more were slower; no limit on a GPU or TPU, which wants width)",
    )
    parser.add_argument("--no-plot", action="store_true", help="skip the Figure 4 plot")
    parser.add_argument(
        "--verbose",
        action="store_true",
        help="also show the known-harmless third-party notices the sweep filters out (mujoco's "
        "missing optional 'warp' backend, XLA's compile-cache notes on tuning-only CPU flags); the "
        "same as AUTOSAFE_VERBOSE=1",
    )
    parser.add_argument(
        "--compile-cache",
        default=None,
        help="persistent XLA cache directory (default $AUTOSAFE_COMPILE_CACHE if set, else "
        "<out>/.jax_cache): a resumed or repeated run loads its compiled chunk from it instead "
        "of compiling again; 'none' disables it",
    )


def compile_cache_dir(given: str | None, out: Path) -> Path | None:
    """Where a sweep keeps compiled programs: ``--compile-cache`` (``given``), else
    ``$AUTOSAFE_COMPILE_CACHE``, else ``<out>/.jax_cache``; None when the one that applies is
    'none' (no cache)."""
    chosen = given or os.environ.get(CACHE_VARIABLE) or str(out / ".jax_cache")
    return None if chosen == "none" else Path(chosen)


def add_cluster_options(parser: argparse.ArgumentParser) -> None:
    """Where the programs train: here, one after another (default), or on a Ray cluster."""
    parser.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS|local-ray",
        help="train each program as a Ray task on the cluster at ADDRESS (e.g. 10.0.0.1:6379; "
        "'local-ray' starts Ray on this machine); --out must be storage every node sees. Needs "
        "the extra .[cluster] (experiments/cluster.py, docs/getting-started.md)",
    )
    parser.add_argument(
        "--cluster-cpus",
        type=float,
        default=2,
        help="CPUs each program's Ray task asks for (default 2, as --devices)",
    )
    parser.add_argument(
        "--cluster-gpus",
        type=float,
        default=0,
        help="GPUs each program's Ray task asks for (default 0; 1 on a cluster with GPUs)",
    )


def check_cluster_options(args: argparse.Namespace) -> None:
    """One-line errors for a non-positive --cluster-cpus, a negative --cluster-gpus, either
    given without --cluster, or --cpus with it."""
    if args.cluster_cpus <= 0:
        raise SystemExit(
            f"error: --cluster-cpus must be a positive CPU count, got {args.cluster_cpus:g}"
        )
    if args.cluster_gpus < 0:
        raise SystemExit(f"error: --cluster-gpus must be >= 0, got {args.cluster_gpus:g}")
    if not args.cluster and (args.cluster_cpus, args.cluster_gpus) != (2, 0):
        raise SystemExit("error: --cluster-cpus and --cluster-gpus need --cluster ADDRESS")
    if args.cluster and args.cpus:
        raise SystemExit(
            "error: --cpus pins a sweep on this machine; with --cluster use --cluster-cpus"
        )


def sweep_config(args: argparse.Namespace, method: str) -> TrainConfig:
    """The paper's configuration of ``args.task`` for ``method`` with the CLI's overrides."""
    overrides: dict = {"seeds": args.seeds, "seed": args.seed}
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    if args.chunk_steps is not None:
        overrides["chunk_steps"] = args.chunk_steps
    elif args.steps is not None and args.steps < 10_000:
        overrides["chunk_steps"] = args.steps
    if args.warmup_steps is not None:
        overrides["warmup_steps"] = args.warmup_steps
    if args.warmup_actions is not None:
        overrides["warmup_actions"] = args.warmup_actions
    overrides.update(parse_settings(args.settings))
    if args.env_settings:
        overrides["env_overrides"] = parse_env_settings(args.task, args.env_settings)
    if getattr(args, "randomise", False):
        overrides["randomise_plant"] = True
    try:
        config = paper_config(args.task, method, **overrides)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from error
    if config.randomise_plant:
        check_randomise(config)
    return config


def check_randomise(config: TrainConfig) -> None:
    """One-line error unless plants of ``config.task`` can be drawn per episode: the task's
    model declares an uncertain range and no ``--env`` fixes a parameter it draws."""
    from autosafe_jax.tasks import make_env, randomised_env

    try:
        randomised_env(make_env(config), config)
    except ValueError as error:
        raise SystemExit(f"error: --randomise: {error}") from None


# Fields the sweep sets itself (--task, --methods, --seeds, --seed) or that hold a structure.
NOT_SETTABLE = ("task", "method", "seeds", "seed", "env_overrides")


def parse_settings(settings: list[str]) -> dict:
    """``["gamma=0.995", "hidden=64,64"]`` -> ``{"gamma": 0.995, "hidden": (64, 64)}``, each
    value parsed as its TrainConfig field's type; a one-line error names a bad entry."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    values: dict = {}
    for text in settings:
        name, sep, raw = text.partition("=")
        name = name.strip()
        if not sep or not raw.strip():
            raise SystemExit(f"error: --set {text!r}: expected FIELD=VALUE")
        if name in NOT_SETTABLE:
            raise SystemExit(f"error: --set {name}: use the sweep's own option for it")
        if name not in fields:
            valid = ", ".join(sorted(set(fields) - set(NOT_SETTABLE)))
            raise SystemExit(f"error: --set {name!r} is not a config field; valid: {valid}")
        if name in values:
            raise SystemExit(f"error: --set {name} given twice")
        values[name] = parse_field_value(name, raw.strip(), fields[name].default)
    return values


def parse_field_value(name: str, raw: str, default: object, option: str = "--set"):
    """``raw`` as the type of the field's ``default``: bool (true/false), int, float, a tuple of
    ints (comma-separated), a str, or ``none`` for a field whose default is None."""
    try:
        if default is None:
            return None if raw.lower() == "none" else float(raw)
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false"):
                raise ValueError
            return raw.lower() == "true"
        if isinstance(default, tuple):
            return tuple(int(part) for part in raw.split(","))
        return type(default)(raw)
    except ValueError:
        kind = "a tuple of ints" if isinstance(default, tuple) else type(default).__name__
        kind = "none or a float" if default is None else kind
        raise SystemExit(f"error: {option} {name}={raw!r}: expected {kind}") from None


def parse_env_settings(task: str, settings: list[str]) -> tuple[tuple[str, object], ...]:
    """``["x_goal=0.2"]`` -> ``(("x_goal", 0.2),)``, sorted by name, each value parsed as the
    type of the task's params field; a one-line error names a bad entry and the valid names."""
    from envs_mjx.registry import env_class

    try:
        fields = {f.name: f for f in dataclasses.fields(env_class(task).params_type)}
    except ValueError as error:
        raise SystemExit(f"error: {error}") from None
    values: dict = {}
    for text in settings:
        name, sep, raw = (part.strip() for part in text.partition("="))
        if not sep or not raw:
            raise SystemExit(f"error: --env {text!r}: expected KEY=VALUE")
        if name == "episode_length":
            raise SystemExit("error: --env episode_length: use --set episode_length=N")
        settable = {n: f.default for n, f in fields.items() if env_settable(n, f.default)}
        if name not in settable:
            valid = ", ".join(settable)
            raise SystemExit(f"error: --env {name!r} is not a {task} parameter; valid: {valid}")
        if name in values:
            raise SystemExit(f"error: --env {name} given twice")
        values[name] = parse_env_value(name, raw, settable[name])
    return tuple(sorted(values.items()))


def env_settable(name: str, default: object) -> bool:
    """A params field ``--env`` can set: a number, a bool or a tuple of numbers (not the episode
    length, which is the run's, nor nested parameter groups)."""
    return name != "episode_length" and isinstance(default, (int, float, tuple))


def parse_env_value(name: str, raw: str, default: object) -> object:
    """``raw`` as the type of ``default``; a tuple is comma-separated, of the same length."""
    if not isinstance(default, tuple):
        return parse_field_value(name, raw, default, option="--env")
    parts = raw.split(",")
    if len(parts) != len(default):
        raise SystemExit(
            f"error: --env {name}={raw!r}: expected {len(default)} comma-separated numbers"
        )
    return tuple(parse_field_value(name, part, 0.0, option="--env") for part in parts)


def run_name(config: TrainConfig) -> str:
    """The run directory's name: the method, ``@robust`` for the robust envelope,
    ``@randomised`` for plants drawn per episode, then ``@key=value`` per environment override
    (so a variant never shares a directory with another). How it is computed
    (``matmul_dtype``) is not a variant: the same experiment, recorded in ``config.json``."""
    flags = (("robust", config.robust_envelope), ("randomised", config.randomise_plant))
    parts = [config.method, *(name for name, on in flags if on)]
    for name, value in config.env_overrides:
        text = "_".join(map(str, value)) if isinstance(value, tuple) else str(value)
        parts.append(f"{name}={text}")
    return "@".join(parts)


def writable_root(out: Path) -> Path:
    """``out``, created if missing; a one-line error if it cannot be created or written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise SystemExit(
            f"error: cannot write the results root --out {str(out)!r}: "
            f"{error.strerror or error}; expected a writable directory"
        ) from None
    return out


def warmup_warning(config: TrainConfig) -> str | None:
    """A warning when the run is too short to make a single update (None otherwise)."""
    if config.warmup_steps < config.total_steps:
        return None
    return (
        f"warning: {config.total_steps} env steps per seed do not exceed the "
        f"{config.warmup_steps} warm-up steps, so {config.method} makes no update; pass "
        "--warmup-steps to train"
    )


def seed_steps_left(config: TrainConfig, run_dir: Path) -> int:
    """Seed-steps still to train for ``config`` in ``run_dir``: none when it finished, the
    whole budget when it has no metrics yet, else what follows its last recorded chunk."""
    from autosafe_jax.runner import DamagedFileError, read_metrics

    if (run_dir / "done.json").exists():
        return 0
    try:
        rows = read_metrics(run_dir)
    except DamagedFileError as error:
        # Only the ETA's count: a resumed run rewrites the file from its checkpoint's history.
        print(f"{error}; counting its whole budget as still to train", file=sys.stderr)
        rows = []
    done = int(rows[-1]["step"]) if rows else 0
    return config.seeds * (config.total_steps - done)


def run_programs(
    programs: list[list[int]],
    configs: list[TrainConfig],
    run_dirs: list[Path],
    left: list[int],
    argv: list[str],
) -> int:
    """Check every run (``check_runs``), then train each program (indices into ``configs``:
    one method alone, or a grid) in order; 0 when all ran, else the exit code of the stop
    signal (after saying how to resume). Known faults (a second writer, a damaged file, a
    changed config, a full disk) end the sweep with one line."""
    from autosafe_jax.runlock import RunLockedError
    from autosafe_jax.runner import ConfigMismatchError, DamagedFileError
    from autosafe_jax.stop import RunInterrupted, stop_on_signals
    from autosafe_jax.storage import DiskFullError

    try:
        with stop_on_signals():
            check_runs([i for p in programs for i in p], configs, run_dirs)
            for number, members in enumerate(programs):
                later = sum(left[i] for p in programs[number + 1 :] for i in p)
                train_program(members, configs, run_dirs, later)
    except (RunLockedError, DamagedFileError, ConfigMismatchError, DiskFullError) as error:
        raise SystemExit(f"error: {error}") from None
    except RunInterrupted as stop:
        # A stop outside a chunk (while a program compiles, say) names no place.
        name = signal.Signals(stop.signum).name
        where = (
            stop.where or f"sweep {configs[0].task} stopped by {name}; no finished chunk is lost"
        )
        command = shlex.join([sys.executable, "-m", "experiments.sweep", *argv])
        print(f"{where}\nresume with the same command: {command}", file=sys.stderr)
        return stop.exit_code
    return 0


def check_runs(indices: list[int], configs: list[TrainConfig], run_dirs: list[Path]) -> None:
    """Before anything compiles or trains, what would stop a run at its turn: another writer
    holding its directory, a damaged ``config.json`` or one of another configuration (the
    errors of ``runlock.writer_lock`` and ``runner.check_config``; a new run's config is
    written), so a sweep refuses at once instead of after training the programs before it."""
    from autosafe_jax.runlock import writer_lock
    from autosafe_jax.runner import check_config

    for index in indices:
        run_dirs[index].mkdir(parents=True, exist_ok=True)
        with writer_lock(run_dirs[index]):
            check_config(configs[index], run_dirs[index])


def train_program(
    members: list[int], configs: list[TrainConfig], run_dirs: list[Path], later: int
) -> None:
    """Train one program (``members``: indices into ``configs``): ``runner.run`` for one
    method, ``grid.run_grid`` for several; ``later``: seed-steps of the programs after it."""
    from autosafe_jax.grid import run_grid
    from autosafe_jax.runner import run

    if len(members) == 1:
        run(configs[members[0]], run_dirs[members[0]], later_seed_steps=later)
    else:
        chosen, dirs = [configs[i] for i in members], [run_dirs[i] for i in members]
        run_grid(chosen, dirs, later_seed_steps=later)


def announce(
    args: argparse.Namespace,
    methods: list[str],
    configs: list[TrainConfig],
    run_dirs: list[Path],
    left: list[int],
) -> None:
    """Print what the sweep will train (seed-steps left of the whole budget), the warm-up
    warnings and the runs already finished."""
    print(
        f"sweep {args.task}: {', '.join(methods)} x {args.seeds} seeds; {sum(left):.3g} "
        f"seed-steps to train ({sum(c.seeds * c.total_steps for c in configs):.3g} in all)",
        file=sys.stderr,
    )
    for config in configs:
        if (warning := warmup_warning(config)) is not None:
            print(warning, file=sys.stderr)
    for run_dir in run_dirs:
        if (run_dir / "done.json").exists():
            print(f"[{args.task}/{run_dir.name}] already finished in {run_dir}", file=sys.stderr)


def runs_per_device(requested: int | None, backend: str) -> int:
    """The grid programs' runs per device: ``requested``, else ``grid.RUNS_PER_DEVICE`` on the
    CPU and no limit on an accelerator. A requested count below 1 is a one-line error."""
    from autosafe_jax.grid import RUNS_PER_DEVICE

    if requested is not None and requested < 1:
        raise SystemExit(f"error: --runs-per-device {requested}: expected a positive count")
    if requested is not None:
        return requested
    return RUNS_PER_DEVICE if backend == "cpu" else 2**31 - 1


def plan_programs(
    args: argparse.Namespace, configs: list[TrainConfig], run_dirs: list[Path]
) -> list[list[int]]:
    """The programs to train (indices into ``configs``): each unfinished method alone with
    ``--one-method-at-a-time``, else the grid programs ``group_runs`` forms (printed)."""
    if args.one_method_at_a_time:
        return [[i] for i, d in enumerate(run_dirs) if not (d / "done.json").exists()]
    import jax

    from autosafe_jax.grid import group_runs

    per_device = runs_per_device(args.runs_per_device, jax.default_backend())
    programs = group_runs(configs, run_dirs, len(jax.local_devices()), per_device)
    print(
        "programs: " + "; ".join("+".join(configs[i].method for i in p) for p in programs),
        file=sys.stderr,
    )
    return programs


def run_in_process(argv: list[str]) -> int:
    """Run the sweep of ``argv`` in a fresh Python process (a sweep sets the device count
    before jax starts, so one process cannot run two with different layouts) and wait for it:
    its command is printed first, a one-line error if it fails. Returns its exit code."""
    return wait_in_process(start_in_process(argv))


def start_in_process(argv: list[str]) -> subprocess.Popen:
    """Start the sweep of ``argv`` in a fresh Python process without waiting for it (to train
    beside another); its command is printed first. ``wait_in_process`` ends it."""
    print("python -m experiments.sweep " + shlex.join(argv), flush=True)
    return subprocess.Popen([sys.executable, "-m", "experiments.sweep", *argv])


def wait_in_process(proc: subprocess.Popen) -> int:
    """The exit code of a sweep from ``start_in_process`` once it has ended, with a one-line
    error naming its command if it failed."""
    code = proc.wait()
    if code:
        command = shlex.join(["python", *proc.args[1:]])
        print(f"error: {command} exited with {code}; run again to resume", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    """Entry point: run (or resume, or skip) each method, then draw the task's figure."""
    args = build_parser().parse_args(argv)
    if args.task not in task_names():
        raise SystemExit(
            f"error: unknown task {args.task!r}; known tasks: {', '.join(task_names())}"
        )
    if args.verbose:
        os.environ["AUTOSAFE_VERBOSE"] = "1"  # read when envs_mjx is first imported, below
    check_cluster_options(args)
    methods = parse_methods(args.methods)
    configs = [sweep_config(args, method) for method in methods]  # all checked before any runs
    out = writable_root(Path(args.out))
    if args.cpus:
        pin_to_cpus(args.cpus)  # before JAX's runtime starts its threads
    use_cpu_devices(args.devices)
    from autosafe_jax.runner import enable_compile_cache

    argv_used = sys.argv[1:] if argv is None else argv
    cache = compile_cache_dir(args.compile_cache, out)
    if cache is not None:
        enable_compile_cache(cache)
    started = time.perf_counter()
    run_dirs = [out / args.task / run_name(c) for c in configs]
    left = [seed_steps_left(c, d) for c, d in zip(configs, run_dirs, strict=True)]
    announce(args, methods, configs, run_dirs, left)
    programs = plan_programs(args, configs, run_dirs)
    if args.cluster:
        from experiments.cluster import run_on_cluster

        code = run_on_cluster(build_parser(), args, programs, configs, run_dirs, argv_used)
    else:
        code = run_programs(programs, configs, run_dirs, left, argv_used)
    if code:
        return code
    if not args.no_plot:
        return finish_with_figure(args, methods, out, started)
    print(done_text(args, methods, started), file=sys.stderr)
    return 0


def done_text(args: argparse.Namespace, methods: list[str], started: float) -> str:
    """The sweep's last line: what it ran and how long it took."""
    seconds = time.perf_counter() - started
    return f"sweep {args.task}: {', '.join(methods)} x {args.seeds} seeds done in {seconds:.0f} s"


def finish_with_figure(
    args: argparse.Namespace, methods: list[str], out: Path, started: float
) -> int:
    """Say the sweep is done and draw the task's figure; a Ctrl-C while it draws (Python's
    own handling again, ``release_stop_signals``) loses only the figure, and says so."""
    from autosafe_jax.stop import release_stop_signals
    from experiments.plot import plot_task

    print(done_text(args, methods, started), file=sys.stderr)
    try:
        release_stop_signals()
        path = plot_task(args.task, out)
    except KeyboardInterrupt:
        command = shlex.join(["python", "-m", "experiments.plot", "--task", args.task])
        print(
            f"stopped by SIGINT while drawing the figure; every run is finished; draw it with: "
            f"{command} --out {shlex.quote(str(out))}",
            file=sys.stderr,
        )
        return 128 + signal.SIGINT
    print(f"figure: {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
