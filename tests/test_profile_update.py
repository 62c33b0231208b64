"""The per-op profile of the update (``experiments.profile_update``): HLO parsing, the categories
of real compiled ops, and the bench section end to end (slow: ``make test-slow``)."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import optax
import pytest

from experiments import profile_update as prof


def compiled_step():
    """A tiny network step with each kind of op: a hidden 256x256 product, a thin output
    product, a random draw, an Adam step and a Polyak average."""
    opt = optax.adam(1e-3)

    def step(params, target, opt_state, x, key):
        def loss(p):
            noise = jax.random.normal(key, x.shape)
            h = jax.nn.relu((x + noise) @ p["hidden"])
            return jnp.mean((h @ p["out"]) ** 2)

        grads = jax.grad(loss)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return params, optax.incremental_update(params, target, 0.005), opt_state

    params = {"hidden": jnp.ones((256, 256)), "out": jnp.ones((256, 1))}
    args = (params, params, opt.init(params), jnp.ones((128, 256)), jax.random.PRNGKey(0))
    return jax.jit(step).lower(*args).compile(), args


def test_categories_of_a_compiled_step():
    compiled, args = compiled_step()
    module = prof.parse_module(compiled.as_text())
    found = {prof.category(name, module) for name in module}
    assert {prof.CATEGORIES[0], prof.CATEGORIES[1]} <= found  # hidden and thin products
    assert {"optimizer (Adam)", "target networks (Polyak)", "random numbers"} <= found
    sizes = {prof.product_sizes(n, module) for n in module} - {None}
    assert (128, 256, 256) in sizes and any(min(s) < prof.HIDDEN_MIN for s in sizes)


def test_dims_and_product_sizes():
    assert prof.dims("f32[2,128,256]{2,1,0}") == [2, 128, 256] and prof.dims("u32[]") == []
    compiled, _ = compiled_step()
    module = prof.parse_module(compiled.as_text())
    plain = [n for n, i in module.items() if i.op == "parameter"]
    assert plain and all(prof.product_sizes(n, module) is None for n in plain)


def test_breakdown_shares_sum_to_one_and_reject_an_empty_profile():
    compiled, args = compiled_step()
    module = prof.parse_module(compiled.as_text())
    executed = {name: (10.0, 1) for name in module}
    out = prof.breakdown({**executed, "host event": (1e6, 1)}, module, reps=2)
    assert abs(sum(out["share"].values()) - 1.0) < 1e-9
    assert abs(out["op_ms_per_update"] - 10.0 * len(module) / 1e3 / 2) < 1e-9
    try:
        prof.breakdown({"host event": (1.0, 1)}, module, reps=1)
    except RuntimeError as error:
        assert "no executed HLO instruction" in str(error)
    else:
        raise AssertionError("an empty profile was accepted")


@pytest.mark.slow  # paper-size updates compiled, profiled, timed (a minute): make test-slow
def test_bench_profile_and_chain_sections(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "experiments.bench", "--quick", "--only", "peak,profile"]
    subprocess.run([*cmd, "--out", str(out)], check=True, timeout=600)
    result = json.loads(out.read_text())
    profile = result["profile"]
    assert set(profile["share"]) == set(prof.CATEGORIES)
    assert abs(sum(profile["share"].values()) - 1.0) < 1e-6
    assert profile["share"]["matmul, hidden layers"] > 0.2 and profile["op_ms_per_update"] > 0
    tried = profile["alternatives"]
    assert tried["optimizer"]["bit_identical"]
    assert tried["twin_critic"]["unrolled_updates_per_s"] > 0
    for by_devices in result["peak"]["by_devices"].values():
        assert set(by_devices["chain_gflops"]) == {"1", "2"}
        assert all(rate > 0 for rate in by_devices["chain_gflops"].values())


def test_the_two_cuts_tried_compute_what_the_shipped_code_does():
    from autosafe_jax.networks import TwinCritic

    critic = TwinCritic(hidden=(32, 32))
    obs, action = jnp.linspace(-1, 1, 5 * 9).reshape(5, 9), jnp.linspace(0, 1, 5)[:, None]
    params = critic.init(jax.random.PRNGKey(0), obs, action)
    unrolled = prof.UnrolledCritic().apply(params, obs, action)
    assert unrolled.shape == (2, 5)
    assert jnp.allclose(unrolled, critic.apply(params, obs, action), rtol=1e-6, atol=1e-6)
    tried = prof.optimizer_alternative(params, reps=3)
    assert tried["bit_identical"] and tried["fused_us"] > 0 and tried["optax_us"] > 0


def test_the_profile_takes_the_products_dtype_and_refuses_an_unknown_one(monkeypatch, capsys):
    """``--matmul-dtype bfloat16`` reaches the profiled program's config (the bench worker's
    spec); a dtype that is not ``TrainConfig``'s is refused by argparse, naming the choices."""
    seen = []
    monkeypatch.setattr(prof, "profile_point", lambda spec: seen.append(spec) or {})
    monkeypatch.setattr(prof, "format_profile", lambda point: "")
    assert prof.main(["--task", "quadrotor", "--matmul-dtype", "bfloat16"]) == 0
    assert seen[0]["matmul_dtype"] == "bfloat16" and seen[0]["task"] == "quadrotor"
    with pytest.raises(SystemExit):
        prof.main(["--matmul-dtype", "bf16"])
    assert "invalid choice: 'bf16'" in capsys.readouterr().err
