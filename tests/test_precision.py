"""The networks' bfloat16 products (``matmul_dtype``): the product and its gradients against
float32, the parameter layout both precisions share, the config's check, a training run, and
the published tables of its speed and of its learning check."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax.config import TrainConfig, smoke_config
from autosafe_jax.networks import Actor, TwinCritic, bf16_dot


def relative_error(a: jax.Array, b: jax.Array) -> float:
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def test_bf16_dot_is_the_product_of_bfloat16_operands_accumulated_in_float32():
    kx, kw = jax.random.split(jax.random.PRNGKey(0))
    x = jax.random.normal(kx, (3, 64, 48))
    w = jax.random.normal(kw, (48, 32))
    out = bf16_dot(x, w)
    assert out.dtype == jnp.float32 and out.shape == (3, 64, 32)
    rounded = x.astype(jnp.bfloat16).astype(jnp.float32) @ w.astype(jnp.bfloat16).astype(
        jnp.float32
    )
    np.testing.assert_allclose(out, rounded, rtol=1e-5, atol=1e-5)
    # Not the float32 product: bfloat16 keeps 8 bits of mantissa.
    assert 1e-4 < relative_error(out, x @ w) < 1e-2


def test_bf16_dot_gradients_follow_the_float32_ones_in_float32():
    kx, kw, kg = jax.random.split(jax.random.PRNGKey(1), 3)
    x = jax.random.normal(kx, (2, 64, 48))
    w = jax.random.normal(kw, (48, 32))
    g = jax.random.normal(kg, (2, 64, 32))

    def loss(dot, x, w, g):
        return jnp.sum(dot(x, w) * g)

    dx, dw = jax.grad(lambda x, w: loss(bf16_dot, x, w, g), argnums=(0, 1))(x, w)
    ref_dx, ref_dw = jax.grad(lambda x, w: loss(jnp.matmul, x, w, g), argnums=(0, 1))(x, w)
    assert dx.dtype == dw.dtype == jnp.float32
    assert relative_error(dx, ref_dx) < 1e-2 and relative_error(dw, ref_dw) < 1e-2
    # Under vmap (the seeds' and the twins' axes) each instance gets its own weight gradient.
    per_net = jax.vmap(jax.grad(lambda w, x, g: loss(bf16_dot, x, w, g)), in_axes=(None, 0, 0))
    np.testing.assert_allclose(per_net(w, x, g).sum(0), dw, rtol=1e-4, atol=1e-3)


def test_both_precisions_share_the_parameter_layout_and_nearly_the_outputs():
    obs, action = jnp.ones((5, 7)) * 0.3, jnp.ones((5, 2)) * -0.2
    for make in (
        lambda dtype: Actor(hidden=(64, 64), action_size=2, matmul_dtype=dtype),
        lambda dtype: TwinCritic(hidden=(64, 64), matmul_dtype=dtype),
    ):
        plain, bf16 = make("float32"), make("bfloat16")
        args = (obs,) if isinstance(plain, Actor) else (obs, action)
        params = plain.init(jax.random.PRNGKey(2), *args)
        shapes = jax.tree.map(jnp.shape, bf16.init(jax.random.PRNGKey(2), *args))
        assert shapes == jax.tree.map(jnp.shape, params)  # checkpoints load either way
        for a, b in zip(
            jax.tree.leaves(plain.apply(params, *args)),
            jax.tree.leaves(bf16.apply(params, *args)),
            strict=True,
        ):
            assert b.dtype == jnp.float32
            np.testing.assert_allclose(a, b, rtol=0.05, atol=0.05)
            assert not np.array_equal(a, b)


def test_an_unknown_matmul_dtype_is_named():
    with pytest.raises(ValueError, match="matmul_dtype must be one of .*got 'float16'"):
        TrainConfig(matmul_dtype="float16")
    with pytest.raises(ValueError, match="matmul_dtype must be one of .*got 'int8'"):
        Actor(hidden=(4,), action_size=1, matmul_dtype="int8").init(
            jax.random.PRNGKey(0), jnp.zeros(3)
        )


def test_the_sweep_option_is_recorded_and_the_run_keeps_its_name():
    from experiments.sweep import build_parser, run_name, sweep_config

    args = build_parser().parse_args(["--task", "cartpole", "--set", "matmul_dtype=bfloat16"])
    config = sweep_config(args, "autosafe")
    assert config.matmul_dtype == "bfloat16" and config.to_dict()["matmul_dtype"] == "bfloat16"
    assert run_name(config) == "autosafe"  # the same experiment, not a variant


def test_a_bfloat16_run_trains_finite_repeats_and_differs_from_float32(tmp_path):
    from autosafe_jax.runner import run

    config = smoke_config("cartpole", "autosafe", total_steps=200, matmul_dtype="bfloat16")
    first = run(config, tmp_path / "a", log=lambda _: None)
    assert run(config, tmp_path / "b", log=lambda _: None) == first
    plain = run(smoke_config("cartpole", "autosafe", total_steps=200), tmp_path / "c", log=print)
    losses = [row["critic_loss"] for row in first]
    assert np.all(np.isfinite(losses))
    assert losses != [row["critic_loss"] for row in plain]


RESULTS = Path(__file__).parent.parent / "docs" / "results"


def bfloat16_twin(results: Path, returns_shift: float, **config: object) -> None:
    """``results`` with the committed cart-pole AutoSafe run as float32 and a copy of it as its
    bfloat16 twin, every evaluation return shifted by ``returns_shift``, ``config`` set."""
    shutil.copytree(RESULTS / "cartpole" / "autosafe", results / "cartpole" / "autosafe")
    twin = results / "precision" / "cartpole" / "autosafe"
    shutil.copytree(RESULTS / "cartpole" / "autosafe", twin)
    rows = [json.loads(line) for line in (twin / "metrics.jsonl").read_text().splitlines()]
    for row in rows:
        row["eval_return"] += returns_shift
    (twin / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    saved = json.loads((twin / "config.json").read_text())
    (twin / "config.json").write_text(json.dumps({**saved, "matmul_dtype": "bfloat16", **config}))


def test_the_learning_check_table_says_whether_bfloat16_lies_in_float32s_spread(tmp_path):
    from experiments.publish import render

    bfloat16_twin(tmp_path / "same", 1.0)
    text = render(tmp_path / "same", "precision", "precision-check")
    assert "| cartpole/AutoSafe | bfloat16 | 5 x 2e5 | 465 ± 2 | 458 – 472 | 0 |" in text
    assert "| cartpole/AutoSafe | float32 | 5 x 2e5 | 464 ± 2 | 457 – 471 | 0 |" in text
    assert "| bfloat16 within float32's seeds |  | yes |  | yes |" in text
    bfloat16_twin(tmp_path / "worse", -20.0, gamma=0.98)
    text = render(tmp_path / "worse", "precision", "precision-check")
    assert "| bfloat16 within float32's seeds |  | no |  | yes; the configurations also " in text
    assert "differ in gamma |" in text
    # The Figure 4 tables mark a run trained with bfloat16 products.
    assert "| AutoSafe (bfloat16) | 444 ± 2 | 0 |" in render(
        tmp_path / "worse", "precision/cartpole", "summary"
    )


def test_the_speed_table_shows_both_dtypes_and_their_ratios(tmp_path):
    from experiments.publish import render

    def point(rate: float) -> dict:
        return {"seeds": 2, "seed_steps_per_s": rate, "loop_gflops": rate * 0.28}

    numbers = {"float32": point(300.0), "bfloat16": point(390.0), "speedup": 1.3}
    section = {"tasks": {"quadrotor": numbers}, "chain_gflops": {"float32": 150, "bfloat16": 240}}
    (tmp_path / "precision.json").write_text(json.dumps({"precision": section}))
    text = render(tmp_path.parent, tmp_path.name, "precision")
    # 7 methods x 5 seeds x 10^6 steps at 390 seed-steps/s: 24.9 h.
    assert "| quadrotor | bfloat16 | 2 | 390 | 109 | 240 | 24.9 |" in text
    assert "| quadrotor | bfloat16 / float32 |  | 1.30x |  | 1.60x |  |" in text
    # a bench file of another name, named as the source itself
    (tmp_path / "precision-other.json").write_text(json.dumps({"precision": section}))
    assert render(tmp_path.parent, f"{tmp_path.name}/precision-other.json", "precision") == text


def test_the_layout_table_compares_runs_per_program_within_each_dtype(tmp_path):
    """``layout``: rows in float32-then-bfloat16 order, each rate against the fewest runs of
    its own dtype, and the quadrotor panel's hours at that rate."""
    from experiments.publish import render

    def point(seeds: int, rate: float, dtype: str | None = None) -> dict:
        extra = {"matmul_dtype": dtype} if dtype else {}
        return {
            "task": "quadrotor",
            "seeds": seeds,
            "devices": 2,
            "seed_steps_per_s": rate,
            **extra,
        }

    scaling = [point(2, 400.0, "bfloat16"), point(6, 300.0, "bfloat16"), point(2, 350.0)]
    (tmp_path / "layout-quadrotor.json").write_text(json.dumps({"scaling": scaling}))
    lines = render(tmp_path, "layout-quadrotor.json", "layout").splitlines()[2:]
    # 7 methods x 5 seeds x 10^6 steps: 27.8 h at 350 seed-steps/s, 24.3 h at 400.
    assert lines == [
        "| quadrotor | float32 | 2 | 2 | 350 | 1.00x | 27.8 |",
        "| quadrotor | bfloat16 | 2 | 2 | 400 | 1.00x | 24.3 |",
        "| quadrotor | bfloat16 | 6 | 2 | 300 | 0.75x | 32.4 |",
    ]


def test_the_profile_table_sets_both_dtypes_side_by_side(tmp_path):
    """``profile-dtypes``: one row per kind of op with each dtype's ms and share, then the
    sums and the wall time; a missing dtype's file is an error naming it."""
    from experiments.profile_update import CATEGORIES
    from experiments.publish import render

    for dtype, ms in (("float32", 1.0), ("bfloat16", 0.5)):
        point = {"task": "quadrotor", "method": "autosafe", "wall_ms_per_update": 3 * ms}
        point["ms_per_update"] = {name: ms for name in CATEGORIES}
        point["share"] = {name: 1 / len(CATEGORIES) for name in CATEGORIES}
        point["op_ms_per_update"] = ms * len(CATEGORIES)
        (tmp_path / f"profile-quadrotor-{dtype}.json").write_text(json.dumps(point))
    lines = render(tmp_path.parent, tmp_path.name, "profile-dtypes").splitlines()
    assert lines[0].startswith("| quadrotor/autosafe, one device: what the ops do |")
    assert lines[2] == f"| {CATEGORIES[0]} | 1.000 (12%) | 0.500 (12%) |"
    assert lines[-2:] == [
        "| all operations | 8.000 | 4.000 |",
        "| wall time of an update | 3.000 | 1.500 |",
    ]
    (tmp_path / "profile-quadrotor-bfloat16.json").unlink()
    with pytest.raises(FileNotFoundError, match="profile-quadrotor-bfloat16.json"):
        render(tmp_path.parent, tmp_path.name, "profile-dtypes")


def test_the_exports_of_a_bfloat16_run_compute_in_float32():
    """A bfloat16 run's parameters exported: the graph both exports reproduce is its float32
    twin's, and the training-time policy differs from it only at bfloat16's precision."""
    from autosafe_jax.deploy import deterministic_outputs
    from autosafe_jax.inference import make_policy

    bf16 = smoke_config("cartpole", "autosafe", hidden=(64, 64), matmul_dtype="bfloat16")
    plain = smoke_config("cartpole", "autosafe", hidden=(64, 64))
    params = Actor(hidden=(64, 64), action_size=1).init(jax.random.PRNGKey(4), jnp.zeros(4))
    obs = jax.random.normal(jax.random.PRNGKey(5), (16, 4))
    e = 0.1 * jax.random.normal(jax.random.PRNGKey(6), (16, 4))
    exported = deterministic_outputs(bf16, params)(obs, e)
    for a, b in zip(exported, deterministic_outputs(plain, params)(obs, e), strict=True):
        np.testing.assert_array_equal(a, b)
    trained, _ = make_policy(bf16)[0](params, obs, e, jax.random.PRNGKey(0), True)
    np.testing.assert_allclose(trained, exported[0], rtol=0.02, atol=0.05)
    assert not np.array_equal(trained, exported[0])
