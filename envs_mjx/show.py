"""Plot one episode of a task under its envelope's safe controller.

    python -m envs_mjx.show cartpole --out docs/images/cartpole.png --seed 0

Runs ``a = clip(K e + a*, low, high)`` from ``env.reset`` for one episode (jitted ``lax.scan``)
and saves a PNG with one panel per envelope coordinate (trajectory, the envelope's half-extent
``sqrt(Q_ii)`` around ``s*`` shaded, single-coordinate safety limits dashed), the risk
``e' P e`` with the envelope boundary at 1, and the trajectory on the projection of the
ellipsoid onto the first two constrained coordinates. Works for every registered task.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import jax
import numpy as np

import envs_mjx
from autosafe_jax.storage import atomic_write
from envs_mjx.common import safe_rollout


def single_coordinate_limits(
    rows: np.ndarray, rhs: np.ndarray, s_star: np.ndarray
) -> dict[int, list[float]]:
    """Limits in state units of rows that touch one coordinate: ``{i: [bounds]}``.

    rows: (k, n) in ``e`` coordinates; rhs: (k,); s_star: (n,).
    """
    limits: dict[int, list[float]] = {}
    for row, b in zip(rows, rhs, strict=True):
        nz = np.flatnonzero(np.abs(row) > 1e-12)
        if nz.size == 1:
            i = int(nz[0])
            limits.setdefault(i, []).append(float(s_star[i] + b / row[i]))
    return limits


def ellipse_points(q2: np.ndarray, num: int = 200) -> np.ndarray:
    """(num, 2) boundary of ``{y : y' q2^-1 y <= 1}`` (the projection of the envelope)."""
    angle = np.linspace(0.0, 2.0 * np.pi, num)
    circle = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return circle @ np.linalg.cholesky(q2).T


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line: the task, the PNG path and the reset seed."""
    parser = argparse.ArgumentParser(
        prog="python -m envs_mjx.show",
        description=(
            "Run one episode of TASK under the safe controller a = clip(K e + a*, low, high) "
            "of its envelope (lmi/envelopes/TASK.npz) and plot every envelope coordinate, "
            "the risk e'Pe and a 2-D projection of the envelope."
        ),
    )
    parser.add_argument("task", choices=envs_mjx.names(), help="registered task name")
    parser.add_argument("--out", type=Path, default=None, help="PNG path (docs/images/TASK.png)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of env.reset")
    return parser.parse_args(argv)


def safe_episode(env, envelope, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """One safe-controller episode: e (steps + 1, n) float64 up to its end, the per-step
    violation flags (episode_length,) and the number of steps taken."""
    first, states = jax.jit(lambda k: safe_rollout(env, envelope.K, k))(jax.random.key(seed))
    e = np.concatenate([np.asarray(first.safety_state)[None], np.asarray(states.safety_state)])
    violation = np.asarray(states.violation)
    stop = int(np.argmax(violation > 0.5)) + 1 if violation.max() > 0.5 else len(violation)
    return e[: stop + 1].astype(np.float64), violation, stop


def plot_coordinates(axes, env, envelope, e: np.ndarray, limits: dict) -> None:
    """One panel per envelope coordinate: the trajectory, the envelope's extent, the limits."""
    time = np.arange(e.shape[0]) * float(envelope.dt)
    unit = getattr(env, "time_unit", "s")
    units = getattr(env, "state_units", ("",) * envelope.n)
    s = e + envelope.s_star
    half = np.sqrt(np.diag(envelope.Q))
    for i in range(envelope.n):
        ax = axes[i]
        name = envelope.state_names[i]
        label = f"{name} [{units[i]}]" if units[i] else name
        ax.fill_between(
            time, envelope.s_star[i] - half[i], envelope.s_star[i] + half[i],
            color="tab:green", alpha=0.15, label="envelope extent",
        )  # fmt: skip
        ax.plot(time, s[:, i], color="tab:blue", label="trajectory")
        for j, bound in enumerate(limits.get(i, [])):
            ax.axhline(bound, color="tab:red", ls="--", label="safety limit" if j == 0 else None)
        ax.set_title(label)
        ax.set_xlabel(f"time [{unit}]")
        if i == 0:
            ax.legend(fontsize=7, loc="best")


def plot_risk(ax, env, envelope, e: np.ndarray) -> np.ndarray:
    """The risk e'Pe along the episode against the boundary 1; returns the risk (steps + 1,)."""
    risk = envelope.risk(e)
    ax.plot(np.arange(e.shape[0]) * float(envelope.dt), risk, color="tab:purple")
    ax.axhline(1.0, color="k", ls="--", label="envelope boundary")
    ax.set_title("risk e' P e")
    ax.set_xlabel(f"time [{getattr(env, 'time_unit', 's')}]")
    ax.legend(fontsize=7)
    return risk


def plot_projection(ax, env, envelope, e: np.ndarray, limits: dict) -> None:
    """The trajectory in the plane of two coordinates (constrained ones first) with the
    envelope's projection and the safety limits."""
    names = envelope.state_names
    units = getattr(env, "state_units", ("",) * envelope.n)
    s = e + envelope.s_star
    constrained = sorted(limits) or [0, 1]
    i, j = (constrained + [c for c in range(envelope.n) if c not in constrained])[:2]
    ring = ellipse_points(envelope.Q[np.ix_([i, j], [i, j])]) + envelope.s_star[[i, j]]
    ax.fill(ring[:, 0], ring[:, 1], color="tab:green", alpha=0.15, label="envelope projection")
    ax.plot(s[:, i], s[:, j], color="tab:blue", lw=1, label="trajectory")
    ax.plot(s[0, i], s[0, j], "o", color="tab:blue", ms=4, label="start")
    for bound in limits.get(i, []):
        ax.axvline(bound, color="tab:red", ls="--")
    for bound in limits.get(j, []):
        ax.axhline(bound, color="tab:red", ls="--")
    ax.set_xlabel(f"{names[i]} [{units[i]}]" if units[i] else names[i])
    ax.set_ylabel(f"{names[j]} [{units[j]}]" if units[j] else names[j])
    ax.set_title(f"{names[i]} vs {names[j]}")
    ax.legend(fontsize=7)


def main(argv: list[str] | None = None) -> Path:
    """Parse the command line, run the episode, save the figure; returns the PNG path."""
    args = parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lmi.envelope import load_envelope

    env = envs_mjx.make(args.task)
    envelope = load_envelope(args.task)
    e, violation, stop = safe_episode(env, envelope, args.seed)
    k = envelope.safety_rows_count
    limits = single_coordinate_limits(
        envelope.state_rows[:k], envelope.state_rhs[:k], envelope.s_star
    )
    n_panels = envelope.n + 2
    cols = min(4, n_panels)
    rows = math.ceil(n_panels / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    axes = axes.ravel()
    plot_coordinates(axes, env, envelope, e, limits)
    risk = plot_risk(axes[envelope.n], env, envelope, e)
    plot_projection(axes[envelope.n + 1], env, envelope, e, limits)
    for ax in axes[n_panels:]:
        ax.axis("off")
    status = "violation" if violation.max() > 0.5 else "no violation"
    fig.suptitle(
        f"{args.task}: safe controller a = clip(K e + a*), seed {args.seed}, "
        f"{stop} steps, {status}, max risk {risk.max():.2f}"
    )
    fig.tight_layout()
    out = args.out or Path("docs/images") / f"{args.task}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(Path(out), lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
