"""A trained policy without JAX: export its deterministic path to one ``.npz`` file and run it
with numpy alone (the paper's deployment, §6.3: P and K are plain matrices, the policy one small
network).

    python -m autosafe_jax.deploy export runs/cartpole/autosafe --out deployed/
    from autosafe_jax.deploy import NumpyPolicy        # imports numpy only
    policy = NumpyPolicy("deployed/policy.npz")
    action, extras = policy(obs, safety_state)          # extras: lam, T, risk, a_theta, a_safe

The file holds the actor's layers, the envelope (P, K, a*), the action box, the ERA range and
what the method composes with: every method's deterministic policy exports except the CBF
filter (its QP has no numpy port yet). A method's schedule is taken at the end of training
(progress 1, as ``load_policy``), AdaLam's learned lam from the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

# How each method composes a_theta and a_safe (see autosafe_jax.methods).
COMPOSE = {
    "sac": "learned",
    "lyapunov": "learned",
    "lagrangian": "learned",
    "autosafe": "blend-learned-T",
    "autosafe-linear": "blend-fixed-T",
    "autosafe-exp": "blend-fixed-T",
    "adalam": "blend-fixed-lam",
    "adalam-exp": "blend-fixed-lam",
    "adalam-learned": "blend-fixed-lam",
    "simplex": "switch",
    "residual": "residual",
}


class NumpyPolicy:
    """The exported deterministic policy: ``policy(obs (..., d), safety_state (..., n))`` ->
    ``(action (..., m), extras)`` with ``lam``, ``T``, ``risk``, ``a_theta``, ``a_safe``; ``obs``
    is the env's observation (AdaLam's lam is appended inside, as in training)."""

    def __init__(self, path: str | Path) -> None:
        with np.load(path, allow_pickle=False) as data:
            self.meta = json.loads(str(data["meta"]))
            # float64 arithmetic: the exported float32 weights, evaluated without rounding error
            # of their own (it agrees with JAX's float32 path to that path's own rounding).
            self.arrays = {k: np.asarray(data[k], np.float64) for k in data.files if k != "meta"}
        self.rule = COMPOSE[self.meta["method"]]
        self.layers = [
            (self.arrays[f"trunk_{i}_kernel"], self.arrays[f"trunk_{i}_bias"])
            for i in range(int(self.meta["trunk_layers"]))
        ]

    def __call__(self, obs: np.ndarray, safety_state: np.ndarray) -> tuple[np.ndarray, dict]:
        a = self.arrays
        features = np.asarray(obs, np.float64)
        if self.rule == "blend-fixed-lam":
            lam_feature = np.broadcast_to(a["lam"], features.shape[:-1] + (1,))
            features = np.concatenate([features, lam_feature], axis=-1)
        x = features
        for kernel, bias in self.layers:
            x = np.maximum(x @ kernel + bias, 0.0)
        mean = x @ a["mean_kernel"] + a["mean_bias"]
        head = (x @ a["temperature_kernel"] + a["temperature_bias"])[..., 0]
        low, high = a["low"], a["high"]
        a_theta = low + (np.tanh(mean) + 1.0) * 0.5 * (high - low)
        e = np.asarray(safety_state, np.float64)
        risk = np.einsum("...i,ij,...j->...", e, a["P"], e)
        a_safe = np.clip(np.einsum("ij,...j->...i", a["K"], e) + a["a_star"], low, high)
        action, lam, T = self.compose(a_theta, a_safe, risk, head)
        extras = {"lam": lam, "T": T, "risk": risk, "a_theta": a_theta, "a_safe": a_safe}
        return action, extras

    def compose(self, a_theta, a_safe, risk, head) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The method's executed action, its lam and T (zeros where the method has none)."""
        zeros = np.zeros_like(risk)
        t_min, t_max = float(self.meta["t_min"]), float(self.meta["t_max"])
        if self.rule == "learned":
            return a_theta, zeros, zeros
        if self.rule == "switch":
            return np.where((risk >= 1.0)[..., None], a_safe, a_theta), zeros, zeros
        if self.rule == "residual":
            return np.clip(a_safe + a_theta, self.arrays["low"], self.arrays["high"]), zeros, zeros
        if self.rule == "blend-fixed-lam":
            lam = np.broadcast_to(self.arrays["lam"], risk.shape)
            return blend(a_theta, a_safe, lam), lam, zeros
        if self.rule == "blend-learned-T":
            T = t_min + 0.5 * (np.tanh(head) + 1.0) * (t_max - t_min)
        else:
            T = np.broadcast_to(self.arrays["T"], risk.shape)
        lam = np.expm1(np.clip(risk, 0.0, 1.0) * T) / np.expm1(T)
        return blend(a_theta, a_safe, lam), lam, T


def blend(a_theta: np.ndarray, a_safe: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``(1 - lam) a_theta + lam a_safe``; a_theta, a_safe (..., m), lam (...)."""
    keep = 1.0 - lam
    return keep[..., None] * a_theta + lam[..., None] * a_safe


def export_arrays(config: Any, params: Any, method_state: Any = None) -> dict[str, np.ndarray]:
    """The ``.npz`` contents of ``config``'s deterministic policy with actor ``params`` (the
    flax tree) and the method's state (default: its initial state). Needs JAX."""
    import jax.numpy as jnp

    from autosafe_jax.methods import method_of, temperature_schedule
    from autosafe_jax.tasks import build_task

    if config.method not in COMPOSE:
        raise ValueError(
            f"method {config.method!r} has no numpy export (exported: {', '.join(COMPOSE)})"
        )
    method = method_of(config)
    _, c = build_task(config, method.needs_envelope)
    state = method.init_state() if method_state is None else method_state
    layers = params["params"]
    trunk = sorted((k for k in layers if k.startswith("Dense_")), key=lambda k: int(k[6:]))
    arrays = {
        f"trunk_{i}_{part}": layers[k][part]
        for i, k in enumerate(trunk)
        for part in ("kernel", "bias")
    }
    for head in ("mean", "temperature"):
        arrays.update({f"{head}_{part}": layers[head][part] for part in ("kernel", "bias")})
    arrays.update(P=c.P, K=c.K, a_star=c.a_star, low=c.low, high=c.high)
    if COMPOSE[config.method] == "blend-fixed-T":
        rule = config.method.split("-")[1]
        arrays["T"] = temperature_schedule(jnp.float32(1.0), c.t_min, c.t_max, rule)
    if COMPOSE[config.method] == "blend-fixed-lam":
        features = method.observe(jnp.zeros((1,)), state, jnp.float32(1.0))
        arrays["lam"] = features[-1]
    meta = {"method": config.method, "task": config.task, "trunk_layers": len(trunk)}
    meta.update(t_min=c.t_min, t_max=c.t_max, config=config.to_dict())
    out = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
    out["meta"] = np.array(json.dumps(meta))
    return out


def export_run(run_dir: str | Path, out_dir: str | Path, seed_index: int = 0) -> Path:
    """Export seed ``seed_index`` of the run in ``run_dir`` to ``out_dir/policy.npz``."""
    from autosafe_jax.inference import load_policy
    from autosafe_jax.storage import atomic_write

    loaded = load_policy(run_dir, seed_index)
    arrays = export_arrays(loaded.config, loaded.params, loaded.method_state)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "policy.npz"
    atomic_write(path, lambda f: np.savez(f, **arrays))
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m autosafe_jax.deploy export RUN_DIR [--seed-index I] --out DIR``."""
    parser = argparse.ArgumentParser(
        prog="python -m autosafe_jax.deploy",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="write a run's deterministic policy as policy.npz")
    export.add_argument("run_dir")
    export.add_argument("--seed-index", type=int, default=0)
    export.add_argument("--out", required=True, help="directory for policy.npz")
    args = parser.parse_args(argv)
    try:
        path = export_run(args.run_dir, args.out, args.seed_index)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
