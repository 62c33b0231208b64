"""Where one SAC update's time goes: XLA's per-op profile, grouped by what each op does.

    python -m experiments.profile_update                     # cart-pole AutoSafe, paper sizes
    python -m experiments.profile_update --method sac --reps 400 --json out.json
    python -m experiments.bench --only profile               # the same, as a bench section

The update runs ``reps`` times in one jitted ``lax.scan`` on one fixed batch (as ``make bench``'s
``flops`` section times it), once under ``jax.profiler``. XLA's CPU runtime records one trace
event per executed operation (thunk), named after its HLO instruction; each instruction is
looked up in the compiled module's text, where its metadata (the JAX op path and the Python
stack that traced it) says what it belongs to:

- ``matmul, hidden layers``: products whose three sizes are all at least 128 (the 256x256
  layers: forward, input gradient, weight gradient);
- ``matmul, first and last layers``: the other products (the thin input and output layers);
- ``optimizer (Adam)``, ``target networks (Polyak)``: code in optax (``incremental_update`` is
  the target average);
- ``random numbers``: the threefry and normal-sampling ops;
- ``network elementwise``: bias, ReLU and layout copies traced in flax or ``networks.py``;
- ``policy and losses``: the rest of the traced code of the package (ERA, squashing, TD target);
- ``loop and bookkeeping``: ops with no Python source (the scan's copies and control).

Shares are of the summed operation time, which is what the cores execute; the wall time also
holds the runtime's scheduling gaps (reported as ``wall_ms_per_update``).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from autosafe_jax.config import MATMUL_DTYPES

TOP_OPS = 30  # enough to reach the thin products, which are many and each small

CATEGORIES = (
    "matmul, hidden layers",
    "matmul, first and last layers",
    "optimizer (Adam)",
    "target networks (Polyak)",
    "random numbers",
    "network elementwise",
    "policy and losses",
    "loop and bookkeeping",
)
HIDDEN_MIN = 128  # a product whose sizes M, N, K are all at least this is a hidden-layer one
RNG_OP = re.compile(r"threefry|_normal|_uniform|random_bits|erf_inv")
INSTRUCTION = re.compile(r"^\s+(?:ROOT )?%([\w.\-]+) = (.+?) ([a-z][\w\-]*)\((.*)$")
COMPUTATION = re.compile(r"^(?:ENTRY )?%([\w.\-]+) .*\{$")


@dataclass(frozen=True)
class Instruction:
    """One HLO instruction: its opcode, result shape text, operand names, the instructions of
    the computation it calls (a fusion's body), its JAX op path and its Python source frames
    (innermost first, as ``(file, function)``)."""

    op: str
    shape: str
    operands: tuple[str, ...]
    called: tuple[str, ...]
    op_name: str
    frames: tuple[tuple[str, str], ...]
    line: str


def _numbered(hlo: str, section: str) -> dict[int, str]:
    """A numbered table of the module's stack-frame index (``FileNames`` etc.): id -> text."""
    match = re.search(rf"^{section}\n(.*?)(?:\n\n|\n(?=[A-Z]\w+\n))", hlo, re.S | re.M)
    rows = match.group(1).splitlines() if match else []
    return {int(row.split()[0]): row.split(None, 1)[1].strip('"') for row in rows if row.strip()}


def stack_frames(hlo: str) -> dict[int, tuple[tuple[str, str], ...]]:
    """Stack-frame id -> its frames ``(file, function)``, innermost first."""
    files, functions = _numbered(hlo, "FileNames"), _numbered(hlo, "FunctionNames")
    fields = {
        name: {
            i: dict(re.findall(r"(\w+)=(\d+)", text)) for i, text in _numbered(hlo, name).items()
        }
        for name in ("FileLocations", "StackFrames")
    }
    locations = {
        i: (files[int(d["file_name_id"])], functions[int(d["function_name_id"])])
        for i, d in fields["FileLocations"].items()
    }
    frames: dict[int, tuple[tuple[str, str], ...]] = {}
    for frame in fields["StackFrames"]:
        chain, seen, current = [], set(), frame
        while current in fields["StackFrames"] and current not in seen:
            seen.add(current)
            chain.append(locations[int(fields["StackFrames"][current]["file_location_id"])])
            current = int(fields["StackFrames"][current]["parent_frame_id"])
        frames[frame] = tuple(chain)
    return frames


def parse_module(hlo: str) -> dict[str, Instruction]:
    """Every instruction of a compiled module's text (``compiled.as_text()``), by name."""
    frames = stack_frames(hlo)
    raw: dict[str, tuple] = {}
    bodies: dict[str, list[str]] = collections.defaultdict(list)
    computation = ""
    for line in hlo.splitlines():
        if (opening := COMPUTATION.match(line)) and not line.startswith(" "):
            computation = opening.group(1)
        elif match := INSTRUCTION.match(line):
            name, shape, op, rest = match.groups()
            bodies[computation].append(name)
            raw[name] = (op, shape, rest, line)
    out = {}
    for name, (op, shape, rest, line) in raw.items():
        calls = re.search(r"calls=%([\w.\-]+)", rest)
        frame = re.search(r"stack_frame_id=(\d+)", rest)
        op_name = re.search(r'op_name="([^"]*)"', rest)
        out[name] = Instruction(
            op=op,
            shape=shape,
            operands=tuple(re.findall(r"%([\w.\-]+)", rest.split("),")[0])),
            called=tuple(bodies.get(calls.group(1), ())) if calls else (),
            op_name=op_name.group(1) if op_name else "",
            frames=frames.get(int(frame.group(1)), ()) if frame else (),
            line=line,
        )
    return out


def dims(shape: str) -> list[int]:
    """``"f32[2,128,256]{2,1,0}"`` -> ``[2, 128, 256]`` (a scalar -> [])."""
    inside = re.match(r"\w+\[([\d,]*)\]", shape)
    return [int(d) for d in inside.group(1).split(",") if d] if inside else []


def product_sizes(name: str, module: dict[str, Instruction]) -> tuple[int, int, int] | None:
    """(M, N, K) of the product an instruction computes (a ``dot``, or a fusion around one):
    K the contracted size, M and N the output's non-batch sizes; None if it holds no product."""
    inst = module[name]
    dot = (
        name if inst.op == "dot" else next((n for n in inst.called if module[n].op == "dot"), None)
    )
    if dot is None:
        return None
    line, lhs = module[dot].line, module[module[dot].operands[0]]
    contracting = [
        int(d)
        for d in re.search(r"lhs_contracting_dims=\{([\d,]*)\}", line).group(1).split(",")
        if d
    ]
    batch = re.search(r"lhs_batch_dims=\{([\d,]*)\}", line)
    n_batch = len([d for d in batch.group(1).split(",") if d]) if batch else 0
    k = 1
    for d in contracting:
        k *= dims(lhs.shape)[d]
    free = dims(module[dot].shape)[n_batch:] + [1, 1]
    return free[0], free[1], k


def category(name: str, module: dict[str, Instruction]) -> str:
    """Which of ``CATEGORIES`` an executed instruction belongs to (see the module docstring)."""
    inst = module[name]
    sizes = product_sizes(name, module)
    if sizes is not None:
        return CATEGORIES[0] if min(sizes) >= HIDDEN_MIN else CATEGORIES[1]
    files = " ".join(f for f, _ in inst.frames)
    functions = {f for _, f in inst.frames}
    if "optax" in files:
        polyak = any(f.startswith("incremental_update") for f in functions)
        return CATEGORIES[3] if polyak else CATEGORIES[2]
    if RNG_OP.search(inst.op_name):
        return CATEGORIES[4]
    if "flax" in files or "networks.py" in files:
        return CATEGORIES[5]
    if "autosafe_jax" in files:
        return CATEGORIES[6]
    return CATEGORIES[7]


def thunk_times(compiled: Any, args: tuple, trace_dir: str) -> dict[str, tuple[float, int]]:
    """One call of ``compiled(*args)`` under ``jax.profiler``: HLO instruction name ->
    (summed duration in microseconds, executions). Host-side events are left out."""
    import jax

    jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
    jax.block_until_ready(compiled(*args))
    jax.profiler.stop_trace()
    paths = glob.glob(f"{trace_dir}/**/*trace.json.gz", recursive=True)
    if not paths:
        raise RuntimeError(f"jax.profiler wrote no trace under {trace_dir}")
    with gzip.open(paths[0]) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    totals: dict[str, list] = collections.defaultdict(lambda: [0.0, 0])
    for event in events:
        if event.get("ph") == "X":
            totals[event["name"]][0] += float(event.get("dur", 0.0))
            totals[event["name"]][1] += 1
    return {name: (t, n) for name, (t, n) in totals.items()}


def breakdown(
    times: dict[str, tuple[float, int]], module: dict[str, Instruction], reps: int
) -> dict[str, Any]:
    """Milliseconds per update and share of each category, and the ``TOP_OPS`` costliest
    instructions."""
    executed = {name: t for name, (t, _) in times.items() if name in module}
    by_category = dict.fromkeys(CATEGORIES, 0.0)
    for name, micros in executed.items():
        by_category[category(name, module)] += micros
    total = sum(by_category.values())
    if total <= 0.0:
        raise RuntimeError("the profile holds no executed HLO instruction")
    top = sorted(executed.items(), key=lambda kv: -kv[1])[:TOP_OPS]
    return {
        "ms_per_update": {k: v / 1e3 / reps for k, v in by_category.items()},
        "share": {k: v / total for k, v in by_category.items()},
        "op_ms_per_update": total / 1e3 / reps,
        "top_ops": [
            {
                "name": n,
                "category": category(n, module),
                "ms_per_update": t / 1e3 / reps,
                "shape": module[n].shape.split("{")[0],
                "sizes": product_sizes(n, module),
            }
            for n, t in top
        ],
    }


def profile_point(spec: dict[str, Any]) -> dict[str, Any]:
    """Bench worker: the per-op profile of ``spec['update_reps']`` updates of
    ``spec['task']``/``spec['method']`` on one device (see the module docstring)."""
    import jax

    from experiments.bench import update_scan

    reps = spec["update_reps"]
    dtype = spec.get("matmul_dtype", "float32")
    loop, args, _ = update_scan(spec["task"], spec["method"], reps, matmul_dtype=dtype)
    jax.block_until_ready(loop(*args))
    start = time.perf_counter()
    jax.block_until_ready(loop(*args))
    wall = time.perf_counter() - start
    module = parse_module(loop.as_text())
    with tempfile.TemporaryDirectory() as trace_dir:
        times = thunk_times(loop, args, trace_dir)
    return {**spec, **breakdown(times, module, reps), "wall_ms_per_update": 1e3 * wall / reps}


# --- two cuts tried against the shipped code, timed side by side (``--alternatives``) -----------


def interleaved_best(programs: dict[str, Any], arg: Any, rounds: int = 5) -> dict[str, float]:
    """Best wall seconds of each compiled one-argument program over ``rounds`` alternations."""
    import jax

    best = dict.fromkeys(programs, float("inf"))
    for program in programs.values():
        jax.block_until_ready(program(arg))
    for _ in range(rounds):
        for name, program in programs.items():
            start = time.perf_counter()
            jax.block_until_ready(program(arg))
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def fused_adam_polyak(grads, mu, nu, count, params, target, lr, tau, b1=0.9, b2=0.999, eps=1e-8):
    """Adam (optax's defaults) and the Polyak average written as one expression per leaf, so
    XLA can do both in one pass over each weight matrix: (mu, nu, params, target)."""
    import jax
    import jax.numpy as jnp

    def leaf(g, m, v, p, t):
        m = (1 - b1) * g + b1 * m
        v = (1 - b2) * (g * g) + b2 * v
        m_hat, v_hat = m / (1 - b1**count).astype(m.dtype), v / (1 - b2**count).astype(v.dtype)
        p = p + -lr * (m_hat / (jnp.sqrt(v_hat + 0.0) + eps))
        return m, v, p, p * tau + t * (1 - tau)

    out = jax.tree.map(leaf, grads, mu, nu, params, target)
    parts = jax.tree.transpose(jax.tree.structure(grads), jax.tree.structure((0,) * 4), out)
    return parts


def optimizer_alternative(critic_params: Any, reps: int) -> dict[str, Any]:
    """The critic's Adam step plus its Polyak average, optax's against ``fused_adam_polyak``:
    best microseconds per step of each, and whether their results are bit-identical."""
    import jax
    import jax.numpy as jnp
    import optax

    lr, tau = 3e-4, 0.005
    opt = optax.adam(lr)
    grads = jax.tree.map(lambda x: jnp.sin(1e3 * x), critic_params)

    def shipped(carry, _):
        params, target, state = carry
        updates, state = opt.update(grads, state, params)
        params = optax.apply_updates(params, updates)
        return (params, optax.incremental_update(params, target, tau), state), None

    def fused(carry, _):
        params, target, (adam, rest) = carry
        count = optax.safe_increment(adam.count)
        mu, nu, params, target = fused_adam_polyak(
            grads, adam.mu, adam.nu, count, params, target, lr, tau
        )
        return (params, target, (adam._replace(count=count, mu=mu, nu=nu), rest)), None

    start = (critic_params, critic_params, opt.init(critic_params))
    programs = {
        name: jax.jit(lambda c, f=f: jax.lax.scan(f, c, None, length=reps)[0])
        .lower(start)
        .compile()
        for name, f in (("optax", shipped), ("fused", fused))
    }
    same = jax.tree.map(
        lambda a, b: bool(jnp.all(a == b)), programs["optax"](start), programs["fused"](start)
    )
    best = interleaved_best(programs, start)
    return {
        "optax_us": 1e6 * best["optax"] / reps,
        "fused_us": 1e6 * best["fused"] / reps,
        "bit_identical": all(jax.tree.leaves(same)),
    }


def unrolled_twin_q(critic_params: Any, x: Any) -> Any:
    """The twin critic of ``networks.TwinCritic`` on its own parameters, each twin's layers as
    plain products (no ``vmap`` over the twin axis): x (B, d) -> q (2, B)."""
    import jax
    import jax.numpy as jnp

    layers = critic_params["params"]["VmapMLP_0"]
    names = sorted(layers, key=lambda n: int(n.split("_")[1]))
    twins = []
    for twin in range(2):
        h = x
        for depth, name in enumerate(names):
            h = h @ layers[name]["kernel"][twin] + layers[name]["bias"][twin]
            h = jax.nn.relu(h) if depth < len(names) - 1 else h
        twins.append(h[..., 0])
    return jnp.stack(twins)


class UnrolledCritic:
    """Stands in for ``TwinCritic`` in an agent's parts: the same parameters and answer, computed
    by ``unrolled_twin_q``."""

    def apply(self, params: Any, obs: Any, action: Any) -> Any:
        import jax.numpy as jnp

        return unrolled_twin_q(params, jnp.concatenate([obs, action], axis=-1))


def with_unrolled_critic(update: Any) -> Any:
    """``trainer.agent.update`` (a ``partial`` of ``sac.update_agent`` over its parts) with the
    twin critic computed by ``UnrolledCritic``."""
    import functools

    parts = update.args[0]._replace(critic=UnrolledCritic())
    return functools.partial(update.func, parts, *update.args[1:], **update.keywords)


def twin_alternative(task: str, method: str, reps: int) -> dict[str, Any]:
    """Whole updates with flax's ``nn.vmap`` twin critic against ``UnrolledCritic``, timed side
    by side: updates per second of each, and the largest critic-weight difference after
    ``reps`` updates from the same start (float rounding, then the chaos of training)."""
    import jax
    import jax.numpy as jnp

    from experiments.bench import update_scan

    shipped, args, _ = update_scan(task, method, reps)
    unrolled, _, _ = update_scan(task, method, reps, wrap=with_unrolled_critic)
    best = interleaved_best(
        {"vmap": lambda a: shipped(*a), "unrolled": lambda a: unrolled(*a)}, args
    )
    ends = [program(*args).critic_params for program in (shipped, unrolled)]
    gaps = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), *ends)
    return {
        "vmap_updates_per_s": reps / best["vmap"],
        "unrolled_updates_per_s": reps / best["unrolled"],
        "max_weight_difference": max(jax.tree.leaves(gaps)),
    }


def alternatives_point(spec: dict[str, Any]) -> dict[str, Any]:
    """Bench worker: both cuts tried (``optimizer_alternative``, ``twin_alternative``) at the
    paper's sizes of ``spec['task']``/``spec['method']``, ``spec['update_reps']`` steps a call."""
    import jax

    from autosafe_jax.config import paper_config
    from autosafe_jax.networks import TwinCritic
    from autosafe_jax.tasks import make_env

    config = paper_config(spec["task"], spec["method"], seeds=1)
    env = make_env(config)
    x = jax.numpy.zeros((config.batch_size, int(env.observation_size) + int(env.action_size)))
    params = TwinCritic(hidden=config.hidden).init(jax.random.PRNGKey(0), x[:, :-1], x[:, -1:])
    reps = spec["update_reps"]
    return {
        **spec,
        "optimizer": optimizer_alternative(params, reps),
        "twin_critic": twin_alternative(spec["task"], spec["method"], reps),
    }


def format_profile(point: dict[str, Any]) -> str:
    """The profile as a few lines of text (the bench log and this module's CLI)."""
    lines = [
        f"one update of {point['task']}/{point['method']}: {point['op_ms_per_update']:.2f} ms of "
        f"operations, {point['wall_ms_per_update']:.2f} ms wall (one device)"
    ]
    for name in CATEGORIES:
        ms, share = point["ms_per_update"][name], point["share"][name]
        lines.append(f"  {name:32s} {ms:6.3f} ms  {100 * share:5.1f}%")
    tried = point.get("alternatives") or {}
    if "optimizer" in tried:
        o, t = tried["optimizer"], tried["twin_critic"]
        lines.append(
            f"  tried: fused Adam+Polyak {o['fused_us']:.0f} us vs optax {o['optax_us']:.0f} us"
            f" (bit-identical: {o['bit_identical']}); update with an unrolled twin critic"
            f" {t['unrolled_updates_per_s']:.0f}/s vs vmap {t['vmap_updates_per_s']:.0f}/s"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """CLI: print the profile (and write it as JSON with ``--json``)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.profile_update")
    parser.add_argument("--task", default="cartpole")
    parser.add_argument("--method", default="autosafe")
    parser.add_argument("--reps", type=int, default=200, help="updates profiled (default 200)")
    parser.add_argument(
        "--matmul-dtype",
        default="float32",
        choices=MATMUL_DTYPES,
        help="the hidden layers' products (TrainConfig.matmul_dtype; default float32)",
    )
    parser.add_argument("--json", default=None, help="also write the profile to this file")
    parser.add_argument(
        "--alternatives",
        action="store_true",
        help="also time the two cuts tried (fused Adam, "
        "unrolled twin critic) side by side with the shipped code",
    )
    args = parser.parse_args(argv)
    if args.reps < 1:
        raise SystemExit(f"error: --reps {args.reps}: expected a positive number of updates")
    spec = dict(kind="profile", task=args.task, method=args.method, update_reps=args.reps)
    point = profile_point(dict(spec, matmul_dtype=args.matmul_dtype))
    if args.alternatives:
        point["alternatives"] = alternatives_point(dict(spec, kind="alternatives"))
    print(format_profile(point))
    if args.json:
        Path(args.json).write_text(json.dumps(point, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
