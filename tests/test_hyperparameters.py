"""The methods' hyperparameters are configuration: recorded in config.json, settable from the
sweep's --set, and actually used by the method that ``method_of(config)`` builds. Also the one
task builder and the inference module's independence from the trainer."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autosafe_jax.cbf import cbf_rows
from autosafe_jax.config import TrainConfig, paper_config
from autosafe_jax.methods import MethodContext, get_method, method_of
from autosafe_jax.policy import SafetyConstants
from autosafe_jax.tasks import build_task
from experiments.sweep import build_parser, sweep_config
from lmi.envelope import load_envelope

HYPERPARAMETERS = {
    "lyapunov_weight": 1.0,
    "lam_init": 0.99,
    "lam_final": 0.0,
    "lam_exp_rate": 5.0,
    "lam_lr": 1e-3,
    "cost_budget": 0.01,
    "dual_lr": 3e-3,
    "log_dual_init": 0.0,
    "log_dual_min": -10.0,
    "log_dual_max": 5.0,
    "cbf_k": 0.5,
}


def constants() -> SafetyConstants:
    """P = diag(1, 4), K = [[-1, -2]], one action in [-3, 3]."""
    return SafetyConstants(
        P=jnp.diag(jnp.array([1.0, 4.0])),
        K=jnp.array([[-1.0, -2.0]]),
        a_star=jnp.zeros(1),
        low=-3.0 * jnp.ones(1),
        high=3.0 * jnp.ones(1),
        t_min=1.0,
        t_max=25.0,
        min_keep=1e-3,
    )


def test_every_hyperparameter_is_recorded_with_the_values_the_committed_runs_used():
    recorded = TrainConfig().to_dict()
    assert {k: recorded[k] for k in HYPERPARAMETERS} == HYPERPARAMETERS
    changed = TrainConfig(cost_budget=0.05, lam_init=0.5)
    assert TrainConfig.from_dict(json.loads(json.dumps(changed.to_dict()))) == changed


def test_a_config_written_before_the_hyperparameters_were_fields_still_loads():
    old = TrainConfig(chunk_steps=2000, total_steps=4000).to_dict()
    for name in HYPERPARAMETERS:
        del old[name]
    old["eval_every"] = 2000  # the retired field, always equal to chunk_steps
    assert TrainConfig.from_dict(old) == TrainConfig(chunk_steps=2000, total_steps=4000)
    with pytest.raises(ValueError, match="eval_every differs from chunk_steps"):
        TrainConfig.from_dict({**old, "eval_every": 1000})


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("lam_init", 1.5, "lam_init must be in"),
        ("cost_budget", -0.1, "cost_budget must be in"),
        ("dual_lr", 0.0, "dual_lr must be > 0"),
        ("cbf_k", 2.0, "cbf_k must be in"),
        ("log_dual_init", 9.0, "log_dual_min <= log_dual_init <= log_dual_max"),
    ],
)
def test_out_of_range_hyperparameters_are_one_line_errors(field, value, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**{field: value})


def test_lyapunov_uses_the_configured_weight():
    c = constants()
    e, next_e = jnp.array([0.5, 0.25]), jnp.array([0.1, 0.0])  # V: 0.5 -> 0.01
    for weight in (1.0, 3.0):
        shaped = method_of(paper_config("cartpole", "lyapunov", lyapunov_weight=weight))
        reward = shaped.shape_reward(jnp.float32(2.0), e, next_e, c, {})
        assert np.isclose(float(reward), 2.0 + weight * 0.49, rtol=1e-6)


def test_lagrangian_uses_the_configured_start_budget_step_and_range():
    config = paper_config(
        "cartpole", "lagrangian", log_dual_init=1.0, cost_budget=0.2, dual_lr=0.5, log_dual_max=1.1
    )
    method = method_of(config)
    state = method.init_state()
    assert float(state["log_dual"]) == 1.0
    ctx = MethodContext(
        q=lambda a: jnp.zeros(a.shape[0]),
        a_theta=jnp.zeros((4, 1)),
        a_safe=jnp.zeros((4, 1)),
        e=jnp.zeros((4, 2)),
        cost_value=jnp.full((4,), 10.0),  # (1 - 0.99) * 10 = 0.1 per step, below 0.2
        progress=jnp.float32(0.5),
        gamma=0.99,
    )
    down = method.update_state(state, ctx)
    assert np.isclose(float(down["log_dual"]), 1.0 + 0.5 * (0.1 - 0.2), rtol=1e-6)
    up = method.update_state(state, ctx._replace(cost_value=jnp.full((4,), 100.0)))
    assert np.isclose(float(up["log_dual"]), 1.1)  # 1 + 0.5 * 0.8 clipped at log_dual_max


@pytest.mark.parametrize("name", ["adalam", "adalam-exp"])
def test_adalam_schedules_start_and_end_at_the_configured_weights(name):
    config = paper_config(
        "cartpole", name, lam_init=0.6, lam_final=0.2, lam_exp_rate=1.0, lam_lr=1e-2
    )
    method, c = method_of(config), constants()
    ends = {}
    for progress in (0.0, 1.0):
        _, _, extras = method.act(jnp.array([1.0]), 0.0, jnp.zeros(2), 0.0, c, None, progress)
        ends[progress] = float(extras["lam"])
    expected_end = 0.2 if name == "adalam" else 0.6 * np.exp(-1.0)
    assert np.isclose(ends[0.0], 0.6) and np.isclose(ends[1.0], expected_end, rtol=1e-6)
    default = get_method(name)
    _, _, extras = default.act(jnp.array([1.0]), 0.0, jnp.zeros(2), 0.0, c, None, 0.0)
    assert np.isclose(float(extras["lam"]), 0.99)


def test_learned_adalam_starts_at_lam_init_and_steps_at_most_lam_lr():
    method = method_of(paper_config("cartpole", "adalam-learned", lam_init=0.5, lam_lr=0.02))
    state = method.init_state()
    ctx = MethodContext(
        q=lambda a: -jnp.sum(a, axis=-1) * 1e6,  # Q falls steeply with the action
        a_theta=jnp.ones((8, 1)),
        a_safe=-jnp.ones((8, 1)),
        e=jnp.zeros((8, 2)),
        cost_value=jnp.zeros(8),
        progress=jnp.float32(0.0),
        gamma=0.99,
    )
    new = method.update_state(state, ctx)  # more lam = more a_safe = -1 = higher Q
    assert float(state["lam"]) == 0.5
    assert 0.5 < float(new["lam"]) <= 0.52 + 1e-7


def test_the_cbf_gain_reaches_the_frozen_barrier_rows():
    envelope = load_envelope("cartpole")
    for k in (0.5, 0.25):
        _, c = build_task(paper_config("cartpole", "cbf", cbf_k=k))
        rows = cbf_rows(
            envelope.A,
            envelope.B,
            envelope.state_rows,
            envelope.state_rhs,
            envelope.a_star,
            k,
            discrete=envelope.time == "discrete",
        )
        assert np.allclose(np.asarray(c.cbf_R), rows[2], rtol=1e-6, atol=1e-6)
    half = build_task(paper_config("cartpole", "cbf", cbf_k=0.5)).constants
    quarter = build_task(paper_config("cartpole", "cbf", cbf_k=0.25)).constants
    assert not np.allclose(np.asarray(half.cbf_R), np.asarray(quarter.cbf_R))


def test_sweep_set_reaches_every_config_with_the_fields_types():
    args = build_parser().parse_args(
        [
            "--task",
            "cartpole",
            "--set",
            "gamma=0.995",
            "--set",
            "hidden=64,32",
            "--set",
            "autotune_alpha=true",
            "--set",
            "cost_budget=0.02",
            "--set",
            "target_entropy=-2",
        ]
    )
    config = sweep_config(args, "lagrangian")
    assert (config.gamma, config.hidden, config.autotune_alpha) == (0.995, (64, 32), True)
    assert (config.cost_budget, config.target_entropy) == (0.02, -2.0)
    assert config.to_dict()["cost_budget"] == 0.02


@pytest.mark.parametrize(
    "setting, message",
    [
        ("gamma", "expected FIELD=VALUE"),
        ("gama=0.9", "'gama' is not a config field"),
        ("seeds=3", "use the sweep's own option"),
        ("batch_size=big", "batch_size='big': expected int"),
        ("autotune_alpha=yes", "expected bool"),
        ("lam_init=1.5", "lam_init must be in"),
    ],
)
def test_bad_settings_are_one_line_errors_naming_them(setting, message):
    args = build_parser().parse_args(["--task", "cartpole", "--set", setting])
    with pytest.raises(SystemExit, match=message):
        sweep_config(args, "autosafe")


def test_build_task_gives_the_env_and_its_envelope_constants():
    config = paper_config("glucose", "autosafe", t_max=10.0)
    env, c = build_task(config)
    envelope = load_envelope("glucose")
    assert np.allclose(np.asarray(c.P), envelope.P, rtol=1e-6)
    assert np.allclose(np.asarray(c.low), np.asarray(env.action_low))
    assert c.t_max == 10.0 and c.P.dtype == jnp.float32


def test_inference_imports_neither_the_trainer_nor_sac():
    code = (
        "import sys\n"
        "from autosafe_jax.config import smoke_config\n"
        "from autosafe_jax.inference import make_policy\n"
        "policy, env, c = make_policy(smoke_config('cartpole', 'adalam'))\n"
        "print(sorted(m for m in ('autosafe_jax.train', 'autosafe_jax.sac', "
        "'autosafe_jax.runner', 'optax') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_the_policy_in_training_and_in_a_notebook_is_the_same_function():
    from autosafe_jax.inference import make_policy
    from autosafe_jax.train import make_train

    config = dataclasses.replace(
        paper_config("cartpole", "adalam"), hidden=(16, 16), seeds=1, buffer_size=1000
    )
    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(3))
    policy, env, _ = make_policy(config, progress=0.0)
    env_state = env.reset(jax.random.PRNGKey(4))
    key = jax.random.PRNGKey(5)
    action, extras = policy(state.agent.actor_params, env_state.obs, env_state.safety_state, key)
    features = get_method("adalam").observe(env_state.obs, {}, jnp.float32(0.0))
    trained, _, trained_extras = trainer.agent.draw(
        state.agent.actor_params, features, env_state.safety_state, key, True
    )
    assert np.array_equal(np.asarray(action), np.asarray(trained))
    assert np.array_equal(np.asarray(extras["lam"]), np.asarray(trained_extras["lam"]))
