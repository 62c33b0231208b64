"""A trained policy without JAX: export its deterministic path as ``policy.npz`` (run by numpy
alone, ``NumpyPolicy``) and ``policy.onnx`` (the JAX policy itself, converted by jax2onnx and run
by onnxruntime, ``OnnxPolicy``): the paper's deployment, §6.3 (P and K are plain matrices, the
policy one small network).

    python -m autosafe_jax.deploy export runs/cartpole/autosafe --out deployed/
    from autosafe_jax.deploy import NumpyPolicy        # imports numpy only
    policy = NumpyPolicy("deployed/policy.npz")
    action, extras = policy(obs, safety_state)          # extras: lam, T, risk, a_theta, a_safe

The ``.npz`` holds the actor's layers, the envelope (P, K, a*), the action box, the ERA range and
what the method composes with; the ``.onnx`` graph takes ``obs (B, d)`` and ``safety_state
(B, n)`` and returns ``action, lam, T, risk, a_theta, a_safe``. A method's schedule is taken at
the end of training (progress 1, as ``load_policy``), AdaLam's learned lam from the checkpoint.
"""

from __future__ import annotations

import argparse
import io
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
    "cbf": "cbf-filter",
}


class NumpyPolicy:
    """The exported deterministic policy: ``policy(obs (..., d), safety_state (..., n))`` ->
    ``(action (..., m), extras)`` with ``lam``, ``T``, ``risk``, ``a_theta``, ``a_safe``; ``obs``
    is the env's observation (AdaLam's lam is appended inside, as in training)."""

    def __init__(self, path: str | Path | bytes) -> None:
        """``path``: a ``policy.npz`` file, or its bytes (a weight message's payload)."""
        source = io.BytesIO(path) if isinstance(path, bytes) else path
        with np.load(source, allow_pickle=False) as data:
            self.meta = json.loads(str(data["meta"]))
            # float64 arithmetic: the exported float32 weights, evaluated without rounding error
            # of their own (it agrees with JAX's float32 path to that path's own rounding).
            self.arrays = {k: np.asarray(data[k], np.float64) for k in data.files if k != "meta"}
        self.rule = COMPOSE[self.meta["method"]]
        self.layers = [
            (self.arrays[f"trunk_{i}_kernel"], self.arrays[f"trunk_{i}_bias"])
            for i in range(int(self.meta["trunk_layers"]))
        ]

    def __call__(
        self, obs: np.ndarray, safety_state: np.ndarray, noise: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict]:
        """The deterministic action; with ``noise`` (..., m) standard normal, the exploring
        one instead (``u = mean + std * noise`` before the squash, as in training; needs a
        file exported with the log-std head)."""
        a = self.arrays
        features = np.asarray(obs, np.float64)
        if self.rule == "blend-fixed-lam":
            lam_feature = np.broadcast_to(a["lam"], features.shape[:-1] + (1,))
            features = np.concatenate([features, lam_feature], axis=-1)
        x = features
        for kernel, bias in self.layers:
            x = np.maximum(x @ kernel + bias, 0.0)
        mean = x @ a["mean_kernel"] + a["mean_bias"]
        if noise is not None:
            mean = mean + np.exp(self.log_std(x)) * np.asarray(noise, np.float64)
        head = (x @ a["temperature_kernel"] + a["temperature_bias"])[..., 0]
        low, high = a["low"], a["high"]
        a_theta = low + (np.tanh(mean) + 1.0) * 0.5 * (high - low)
        e = np.asarray(safety_state, np.float64)
        risk = np.einsum("...i,ij,...j->...", e, a["P"], e)
        a_safe = np.clip(np.einsum("ij,...j->...i", a["K"], e) + a["a_star"], low, high)
        action, lam, T = self.compose(a_theta, a_safe, risk, head, e)
        extras = {"lam": lam, "T": T, "risk": risk, "a_theta": a_theta, "a_safe": a_safe}
        return action, extras

    def filtered(self, a_theta: np.ndarray, e: np.ndarray) -> np.ndarray:
        """The CBF filter's action (``cbf_numpy``; only the box without CBF rows)."""
        from autosafe_jax.cbf_numpy import cbf_filter_numpy

        a = self.arrays
        rows = [a.get(k) for k in ("cbf_G", "cbf_r0", "cbf_R")]
        return cbf_filter_numpy(a_theta, e, *rows, a["low"], a["high"])[0]

    def log_std(self, x: np.ndarray) -> np.ndarray:
        """The Gaussian's log-std (..., m) from the trunk's output ``x`` (the actor's squash)."""
        if "log_std_kernel" not in self.arrays:
            raise ValueError("this policy file has no log-std head (exported before it was kept)")
        raw = x @ self.arrays["log_std_kernel"] + self.arrays["log_std_bias"]
        low, high = float(self.meta["log_std_min"]), float(self.meta["log_std_max"])
        return low + 0.5 * (high - low) * (np.tanh(raw) + 1.0)

    def compose(self, a_theta, a_safe, risk, head, e) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The method's executed action, its lam and T (zeros where the method has none)."""
        zeros = np.zeros_like(risk)
        t_min, t_max = float(self.meta["t_min"]), float(self.meta["t_max"])
        if self.rule == "learned":
            return a_theta, zeros, zeros
        if self.rule == "switch":
            return np.where((risk >= 1.0)[..., None], a_safe, a_theta), zeros, zeros
        if self.rule == "cbf-filter":
            return self.filtered(a_theta, e), zeros, zeros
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
    from autosafe_jax.networks import Actor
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
    for head in ("mean", "log_std", "temperature"):
        arrays.update({f"{head}_{part}": layers[head][part] for part in ("kernel", "bias")})
    arrays.update(P=c.P, K=c.K, a_star=c.a_star, low=c.low, high=c.high)
    if COMPOSE[config.method] == "blend-fixed-T":
        rule = config.method.split("-")[1]
        arrays["T"] = temperature_schedule(jnp.float32(1.0), c.t_min, c.t_max, rule)
    if COMPOSE[config.method] == "cbf-filter" and c.cbf_G is not None:
        arrays.update(cbf_G=c.cbf_G, cbf_r0=c.cbf_r0, cbf_R=c.cbf_R)
    if COMPOSE[config.method] == "blend-fixed-lam":
        features = method.observe(jnp.zeros((1,)), state, jnp.float32(1.0))
        arrays["lam"] = features[-1]
    meta = {"method": config.method, "task": config.task, "trunk_layers": len(trunk)}
    actor = Actor(
        hidden=config.hidden, matmul_dtype=config.matmul_dtype, action_size=int(c.low.shape[0])
    )
    meta.update(t_min=c.t_min, t_max=c.t_max, config=config.to_dict())
    meta.update(log_std_min=actor.log_std_min, log_std_max=actor.log_std_max)
    out = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
    out["meta"] = np.array(json.dumps(meta))
    return out


OUTPUTS = ("action", "lam", "T", "risk", "a_theta", "a_safe")  # the ONNX graph's outputs


def deterministic_outputs(config: Any, params: Any, method_state: Any = None) -> Any:
    """The JAX policy's deterministic path as ``f(obs (B, d), safety_state (B, n))`` returning
    the ``OUTPUTS`` tuple (action (B, m), lam (B,), T (B,), risk (B,), a_theta (B, m),
    a_safe (B, m)): what both exports reproduce. Float32 products whatever
    ``config.matmul_dtype`` trained with: the exports are float32 graphs. Needs JAX."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from autosafe_jax.inference import make_policy

    fn, _, _ = make_policy(dataclasses.replace(config, matmul_dtype="float32"), method_state)

    def outputs(obs: Any, safety_state: Any) -> tuple:
        action, extras = fn(params, obs, safety_state, jax.random.PRNGKey(0), True)
        batch = action.shape[:-1]
        scalars = tuple(jnp.broadcast_to(extras[k], batch) for k in ("lam", "T", "risk"))
        return (action, *scalars, extras["a_theta"], extras["a_safe"])

    return outputs


def export_onnx(config: Any, params: Any, method_state: Any = None) -> bytes:
    """The serialized ONNX model of ``config``'s deterministic policy (jax2onnx, opset 23):
    inputs ``obs (B, d)``, ``safety_state (B, n)`` float32 with a free batch ``B``; outputs
    ``OUTPUTS``. Needs JAX and jax2onnx."""
    from jax2onnx import to_onnx

    from autosafe_jax.methods import method_of
    from autosafe_jax.tasks import build_task

    env, constants = build_task(config, method_of(config).needs_envelope)
    n = int(np.asarray(constants.P).shape[0])
    model = to_onnx(
        deterministic_outputs(config, params, method_state),
        [("B", int(env.observation_size)), ("B", n)],
        model_name=f"{config.task}_{config.method}",
    )
    return onnx_with_names(model, ("obs", "safety_state"), OUTPUTS).SerializeToString()


def onnx_with_names(model: Any, inputs: tuple[str, ...], outputs: tuple[str, ...]) -> Any:
    """``model`` with its graph inputs and outputs renamed, each output a tensor of its own (an
    ``Identity`` where the converter let two outputs share one) and every output's first
    dimension the free batch ``B`` (the converter can record a constant there)."""
    import onnx

    graph = model.graph
    for value, name in zip(graph.input, inputs, strict=True):
        for node in graph.node:
            node.input[:] = [name if x == value.name else x for x in node.input]
        value.name = name
    for value, name in zip(graph.output, outputs, strict=True):
        graph.node.append(onnx.helper.make_node("Identity", [value.name], [name]))
        value.name = name
        value.type.tensor_type.shape.dim[0].Clear()
        value.type.tensor_type.shape.dim[0].dim_param = "B"
    onnx.checker.check_model(model)
    return model


class OnnxPolicy:
    """The exported ONNX policy run by onnxruntime on one thread, called like ``NumpyPolicy``:
    ``policy(obs (..., d), safety_state (..., n))`` -> ``(action (..., m), extras)``."""

    def __init__(self, path: str | Path) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only: the converter leaves unused initializers
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def __call__(self, obs: np.ndarray, safety_state: np.ndarray) -> tuple[np.ndarray, dict]:
        obs = np.asarray(obs, np.float32)
        e = np.asarray(safety_state, np.float32)
        batch = obs.shape[:-1]
        feeds = {"obs": obs.reshape(-1, obs.shape[-1]), "safety_state": e.reshape(-1, e.shape[-1])}
        values = self.session.run(list(OUTPUTS), feeds)
        named = {k: v.reshape(batch + v.shape[1:]) for k, v in zip(OUTPUTS, values, strict=True)}
        return named.pop("action"), named


FORMATS = ("npz", "onnx")


def export_run(
    run_dir: str | Path, out_dir: str | Path, seed_index: int = 0, formats: tuple = FORMATS
) -> list[Path]:
    """Export seed ``seed_index`` of the run in ``run_dir`` as ``out_dir/policy.npz`` and/or
    ``out_dir/policy.onnx`` (``formats``); returns the paths written."""
    from autosafe_jax.inference import load_policy
    from autosafe_jax.storage import atomic_write

    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise ValueError(f"unknown export format {unknown[0]!r}; expected one of {FORMATS}")
    loaded = load_policy(run_dir, seed_index)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if "npz" in formats:
        arrays = export_arrays(loaded.config, loaded.params, loaded.method_state)
        atomic_write(out / "policy.npz", lambda f: np.savez(f, **arrays))
        written.append(out / "policy.npz")
    if "onnx" in formats:
        model = export_onnx(loaded.config, loaded.params, loaded.method_state)
        atomic_write(out / "policy.onnx", lambda f: f.write(model))
        written.append(out / "policy.onnx")
    return written


def main(argv: list[str] | None = None) -> int:
    """``python -m autosafe_jax.deploy export RUN_DIR [--seed-index I] --out DIR``."""
    parser = argparse.ArgumentParser(
        prog="python -m autosafe_jax.deploy",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="write a run's deterministic policy (npz and onnx)")
    export.add_argument("run_dir")
    export.add_argument("--seed-index", type=int, default=0)
    export.add_argument("--out", required=True, help="directory for policy.npz / policy.onnx")
    export.add_argument(
        "--format", default="npz,onnx", help="comma-separated: npz, onnx (default both)"
    )
    args = parser.parse_args(argv)
    try:
        paths = export_run(args.run_dir, args.out, args.seed_index, tuple(args.format.split(",")))
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for path in paths:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
