"""Command line: ``python -m lmi {list,solve,verify,show} ...`` (see ``--help``)."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from lmi.envelope import EnvelopeError, load_envelope, load_report, save_envelope
from lmi.models import load_model, model_names
from lmi.verify import VerificationError, check_matches, verify

EXIT_UNKNOWN_TASK = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m lmi",
        description="Solve, verify and inspect the LMI safety envelopes in lmi/envelopes/.",
        epilog="Example: python -m lmi solve cartpole && python -m lmi verify cartpole",
    )
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    sub.add_parser("list", help="print the task names, one per line")
    s = sub.add_parser("solve", help="solve the LMI for a task, verify it and save the artifact")
    s.add_argument("task")
    s.add_argument("--solver", default="CLARABEL", choices=["CLARABEL", "SCS"])
    s.add_argument("--out", default=None, help="output directory (default: lmi/envelopes/)")
    s.add_argument(
        "--robust",
        action="store_true",
        help="one envelope for every model of the task's declared parameter range (UNCERTAIN "
        "in lmi/models/<task>.py), saved as <task>-robust beside the nominal one",
    )
    v = sub.add_parser(
        "verify", help="re-check a saved artifact against the current model (exit 1 on failure)"
    )
    v.add_argument("task")
    v.add_argument("--dir", default=None, help="artifact directory (default: lmi/envelopes/)")
    v.add_argument(
        "--robust",
        action="store_true",
        help="check <task>-robust at the nominal model, every vertex and 200 random draws",
    )
    sh = sub.add_parser("show", help="pretty-print a task's JSON solve report")
    sh.add_argument("task")
    sh.add_argument("--dir", default=None, help="artifact directory (default: lmi/envelopes/)")
    return p


def _fmt(x) -> str:
    return np.array2string(np.asarray(x), precision=5, suppress_small=True, max_line_width=100)


def _print_margins(margins: dict) -> None:
    for key in ("p_min_eig", "lyapunov_max_eig", "lyapunov_rate"):
        print(f"  {key:18s} {margins[key]: .6g}")
    print(f"  {'state_rows_max':18s} {margins['state_rows_max']: .9f}  (<= 1 + {margins['tol']:g})")
    print(
        f"  {'action_rows_max':18s} {margins['action_rows_max']: .9f}  (<= 1 + {margins['tol']:g})"
    )


def _solve(task: str, solver: str, out: str | None, robust: bool = False) -> int:
    from lmi.robust import solve_robust
    from lmi.solve import solve

    env, report = solve_robust(task, solver) if robust else solve(load_model(task), solver=solver)
    path = save_envelope(env, report, out)
    print(f"{task}: {report['status']} ({report['solver']}, {report['solve_time_s'] * 1e3:.1f} ms)")
    print("verification:")
    _print_margins(report["verification"])
    print(f"semi-axes: {_fmt(report['semi_axes'])}")
    print(f"half-extent: {report['half_extent']}")
    print(f"K = {_fmt(env.K)}")
    print(f"saved {path} and {path.with_suffix('.json')}")
    return 0


def _verify(task: str, directory: str | None, robust: bool = False) -> int:
    if robust:
        from lmi.robust import ROBUST_SUFFIX, verify_robust

        env = load_envelope(task + ROBUST_SUFFIX, directory, check_digest=False)
        summary = verify_robust(env, task)
        drift = summary.get("least_offset_margin")
        print(
            f"{task}{ROBUST_SUFFIX}: verified at {summary['models']} models of the range "
            f"(worst Lyapunov rate {summary['worst_lyapunov_rate']:.6g}"
            + ("" if drift is None else f", least drift-invariance margin {drift:.3g}")
            + ")"
        )
        return 0
    env = load_envelope(task, directory, check_digest=False)
    model = load_model(task)
    check_matches(env, model)
    margins = verify(env, model)
    print(f"{task}: verified")
    _print_margins(margins)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (2 for an unknown task, 1 for any other failure)."""
    args = _parser().parse_args(argv)
    if args.cmd == "list":
        print("\n".join(model_names()))
        return 0
    if args.task not in model_names():
        print(
            f"error: unknown task {args.task!r}; known tasks: {', '.join(model_names())}",
            file=sys.stderr,
        )
        return EXIT_UNKNOWN_TASK
    from lmi.solve import SolveError

    try:
        if args.cmd == "solve":
            return _solve(args.task, args.solver, args.out, args.robust)
        if args.cmd == "verify":
            return _verify(args.task, args.dir, args.robust)
        print(json.dumps(load_report(args.task, args.dir), indent=2))
        return 0
    except (EnvelopeError, VerificationError, SolveError, ValueError) as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
