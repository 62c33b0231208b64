"""The safety-envelope artifact: ``{e : e' P e <= 1}`` and the safe gain ``K`` (numpy only).

Training code loads envelopes through this module, so it must never import cvxpy.

Artifacts live in ``lmi/envelopes/<task>.npz`` (the arrays :func:`load_envelope` reads) and
``lmi/envelopes/<task>.json`` (the human-readable solve report, :func:`load_report`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np

from autosafe_jax.storage import atomic_write

ENVELOPE_DIR = Path(__file__).resolve().parent / "envelopes"
FORMAT_VERSION = 1

_ARRAY_FIELDS = (
    "P",
    "K",
    "s_star",
    "a_star",
    "state_rows",
    "state_rhs",
    "action_rows",
    "action_rhs",
)
_OPTIONAL_ARRAY_FIELDS = ("A", "B")


class EnvelopeError(ValueError):
    """An envelope artifact is corrupt, inconsistent, or its ``P`` is not a valid ellipsoid."""


class EnvelopeMissingError(EnvelopeError, FileNotFoundError):
    """No artifact for the task in the directory."""


@dataclasses.dataclass(frozen=True)
class Envelope:
    """A verified safety envelope ``{e : e' P e <= 1}``, ``e = s - s_star``, and its safe gain.

    The safe action is ``a_safe = K @ e + a_star``. Shapes: ``P`` (n, n), ``K`` (m, n),
    ``s_star`` (n,), ``a_star`` (m,), ``state_rows`` (n_s, n), ``state_rhs`` (n_s,),
    ``action_rows`` (n_a, m), ``action_rhs`` (n_a,). The rows are the model's ORIGINAL constraints
    in ``e`` / ``u = a - a_star`` coordinates; the envelope satisfies the state rows tightened to
    ``shrink * state_rhs`` and the action rows as given. ``A`` (n, n) and ``B`` (n, m) are the
    linear model the envelope was solved for (``None`` only for hand-built envelopes).
    """

    task: str
    P: np.ndarray
    K: np.ndarray
    s_star: np.ndarray
    a_star: np.ndarray
    state_rows: np.ndarray
    state_rhs: np.ndarray
    action_rows: np.ndarray
    action_rhs: np.ndarray
    dt: float
    time: Literal["continuous", "discrete"]
    shrink: float
    decay_rate: float
    safety_rows_count: int
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    A: np.ndarray | None = None
    B: np.ndarray | None = None

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.P.shape[0])

    @property
    def m(self) -> int:
        """Action dimension."""
        return int(self.K.shape[0])

    @property
    def Q(self) -> np.ndarray:
        """(n, n) shape matrix ``P^-1`` of the ellipsoid (semi-axes: sqrt of its eigenvalues)."""
        return symmetric_inverse(self.P)

    def risk(self, e: np.ndarray) -> np.ndarray:
        """``e' P e`` for ``e`` of shape (..., n), returning shape (...); 1 on the boundary."""
        e = np.asarray(e, dtype=np.float64)
        return np.einsum("...i,ij,...j->...", e, self.P, e)

    def safe_action(self, s: np.ndarray) -> np.ndarray:
        """``K (s - s_star) + a_star`` for states ``s`` of shape (..., n); returns (..., m)."""
        e = np.asarray(s, dtype=np.float64) - self.s_star
        return e @ self.K.T + self.a_star


def symmetric_inverse(P: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite (n, n) matrix, symmetrised."""
    Q = np.linalg.inv(P)
    return 0.5 * (Q + Q.T)


def row_label(row: np.ndarray, rhs: float, names: tuple[str, ...]) -> str:
    """Readable form of the constraint ``row @ x <= rhs`` (shape (k,)), e.g. ``theta <= 0.785``."""
    nz = np.flatnonzero(row)
    if nz.size == 1:
        i = int(nz[0])
        bound = rhs / row[i]
        op = "<=" if row[i] > 0 else ">="
        return f"{names[i]} {op} {bound:.6g}"
    terms = " + ".join(f"{row[i]:.4g}*{names[i]}" for i in nz)
    return f"{terms} <= {rhs:.6g}"


def validate_envelope(env: Envelope, source: str = "envelope") -> None:
    """Raise :class:`EnvelopeError` unless shapes agree, all arrays are finite and P is SPD."""
    n, m = env.P.shape[0], env.K.shape[0]
    expected = {
        "P": (n, n),
        "K": (m, n),
        "s_star": (n,),
        "a_star": (m,),
        "state_rows": (env.state_rhs.shape[0], n),
        "action_rows": (env.action_rhs.shape[0], m),
        "A": (n, n),
        "B": (n, m),
    }
    for name, shape in expected.items():
        arr = getattr(env, name)
        if arr is None:
            continue
        if arr.shape != shape:
            raise EnvelopeError(f"{source}: {name} has shape {arr.shape}, expected {shape}")
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            raise EnvelopeError(f"{source}: {name} has a non-finite entry at {tuple(bad[0])}")
    for name in ("state_rhs", "action_rhs"):
        arr = getattr(env, name)
        if arr.ndim != 1 or not np.all(np.isfinite(arr)):
            raise EnvelopeError(f"{source}: {name} must be a finite vector, got {arr!r}")
    if len(env.state_names) != n or len(env.action_names) != m:
        raise EnvelopeError(
            f"{source}: {len(env.state_names)} state names / {len(env.action_names)} action "
            f"names for n={n}, m={m}"
        )
    asym = float(np.max(np.abs(env.P - env.P.T), initial=0.0))
    if asym > 1e-9 * max(1.0, float(np.max(np.abs(env.P)))):
        raise EnvelopeError(f"{source}: P is not symmetric (max |P - P'| = {asym:.3g})")
    min_eig = float(np.linalg.eigvalsh(env.P).min())
    if not min_eig > 0.0:
        raise EnvelopeError(f"{source}: P is not positive definite (min eigenvalue {min_eig:.3g})")


def envelope_digest(env: Envelope) -> str:
    """SHA-256 (hex) of everything in ``env`` that training uses: every array (as float64
    bytes, in a fixed order) and the scalar and name fields."""
    digest = hashlib.sha256()
    for name in (*_ARRAY_FIELDS, *_OPTIONAL_ARRAY_FIELDS):
        value = getattr(env, name)
        if value is not None:
            array = np.ascontiguousarray(np.asarray(value, np.float64))
            digest.update(f"{name}{array.shape}".encode())
            digest.update(array.tobytes())
    scalars = (env.task, float(env.dt), env.time, float(env.shrink), float(env.decay_rate))
    digest.update(repr((*scalars, int(env.safety_rows_count))).encode())
    digest.update(repr((env.state_names, env.action_names)).encode())
    return digest.hexdigest()


def save_envelope(env: Envelope, report: dict, directory: str | os.PathLike | None = None) -> Path:
    """Write ``<task>.npz`` (arrays) and ``<task>.json`` (``report``) atomically.

    A report that holds the solve's ``verification`` gets the artifact's ``digest``: the
    training loader accepts only an artifact whose digest matches (``load_envelope``).
    Default directory: ``lmi/envelopes/``. Returns the npz path.
    """
    validate_envelope(env)
    if "verification" in report:
        report = {**report, "digest": envelope_digest(env)}
    directory = Path(directory) if directory is not None else ENVELOPE_DIR
    directory.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {k: np.asarray(getattr(env, k), np.float64) for k in _ARRAY_FIELDS}
    for k in _OPTIONAL_ARRAY_FIELDS:
        if getattr(env, k) is not None:
            arrays[k] = np.asarray(getattr(env, k), np.float64)
    arrays.update(
        format_version=np.array(FORMAT_VERSION),
        task=np.array(env.task),
        dt=np.array(float(env.dt)),
        time=np.array(env.time),
        shrink=np.array(float(env.shrink)),
        decay_rate=np.array(float(env.decay_rate)),
        safety_rows_count=np.array(int(env.safety_rows_count)),
        state_names=np.array(env.state_names, dtype=str),
        action_names=np.array(env.action_names, dtype=str),
    )
    npz_path = directory / f"{env.task}.npz"
    atomic_write(npz_path, lambda f: np.savez(f, **arrays))
    text = json.dumps(report, indent=2, sort_keys=False) + "\n"
    atomic_write(directory / f"{env.task}.json", lambda f: f.write(text.encode()))
    return npz_path


def _missing(task: str, path: Path) -> EnvelopeMissingError:
    command = f"{task[: -len('-robust')]} --robust" if task.endswith("-robust") else task
    return EnvelopeMissingError(
        f"no safety envelope for task {task!r} at {path}; run `python -m lmi solve {command}`"
    )


def load_envelope(
    task: str, directory: str | os.PathLike | None = None, *, check_digest: bool = True
) -> Envelope:
    """Load and validate ``<directory>/<task>.npz`` (default directory: ``lmi/envelopes/``).

    Raises :class:`EnvelopeMissingError` if there is no artifact and :class:`EnvelopeError` if it is
    corrupt, has inconsistent shapes, non-finite entries, or a P that is not symmetric positive
    definite, or (``check_digest``) if it is not the artifact its solve verified (the digest in
    ``<task>.json``). ``python -m lmi verify`` loads with ``check_digest=False`` and verifies
    the mathematics itself.
    """
    directory = Path(directory) if directory is not None else ENVELOPE_DIR
    path = directory / f"{task}.npz"
    if not path.is_file():
        raise _missing(task, path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile / pickle / truncation errors all mean the same here
        raise EnvelopeError(f"{path}: corrupt envelope artifact ({exc}); re-run solve") from exc
    required = (*_ARRAY_FIELDS, "task", "dt", "time", "shrink", "decay_rate", "safety_rows_count")
    missing = [k for k in (*required, "state_names", "action_names") if k not in data]
    if missing:
        raise EnvelopeError(f"{path}: corrupt envelope artifact, missing fields {missing}")
    try:
        env = Envelope(
            task=str(data["task"]),
            **{k: np.asarray(data[k], np.float64) for k in _ARRAY_FIELDS},
            dt=float(data["dt"]),
            time=str(data["time"]),  # type: ignore[arg-type]
            shrink=float(data["shrink"]),
            decay_rate=float(data["decay_rate"]),
            safety_rows_count=int(data["safety_rows_count"]),
            state_names=tuple(str(s) for s in data["state_names"]),
            action_names=tuple(str(s) for s in data["action_names"]),
            **{k: np.asarray(data[k], np.float64) for k in _OPTIONAL_ARRAY_FIELDS if k in data},
        )
    except (TypeError, ValueError) as exc:
        raise EnvelopeError(f"{path}: corrupt envelope artifact ({exc})") from exc
    if env.task != task:
        raise EnvelopeError(f"{path}: artifact is for task {env.task!r}, not {task!r}")
    validate_envelope(env, source=str(path))
    if check_digest:
        check_verified(env, path)
    return env


def check_verified(env: Envelope, path: Path) -> None:
    """Raise ``EnvelopeError`` unless ``path``'s report records the digest of exactly ``env``
    (written when ``python -m lmi solve`` verified it)."""
    report_path = path.with_suffix(".json")
    try:
        recorded = json.loads(report_path.read_text()).get("digest")
    except (OSError, ValueError) as exc:
        raise EnvelopeError(
            f"{report_path}: missing or damaged solve report ({exc}); without it {path} cannot "
            f"be shown verified: re-run `python -m lmi solve {env.task}`"
        ) from None
    if recorded != envelope_digest(env):
        what = "records no digest" if recorded is None else "records another artifact's digest"
        raise EnvelopeError(
            f"{path} is not the envelope that was verified: {report_path.name} {what} (an "
            f"edited, damaged or hand-made artifact); re-run `python -m lmi solve {env.task}`, "
            "or `python -m lmi verify` to check this one against its model"
        )


def load_report(task: str, directory: str | os.PathLike | None = None) -> dict:
    """The JSON solve report ``<directory>/<task>.json`` as a dict."""
    directory = Path(directory) if directory is not None else ENVELOPE_DIR
    path = directory / f"{task}.json"
    if not path.is_file():
        raise _missing(task, path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise EnvelopeError(f"{path}: corrupt report ({exc}); re-run solve") from exc
