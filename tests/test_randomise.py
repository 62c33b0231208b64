"""Plants drawn per episode from the task's declared range (domain randomisation): the draws,
their reproducibility, the trainer and the sweep's option."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from autosafe_jax.config import smoke_config
from envs_mjx.base import AutoResetWrapper
from envs_mjx.randomise import RandomisedPlant, declared_ranges, plant_params


def cartpole(episode_length: int = 5) -> RandomisedPlant:
    env = envs_mjx.make("cartpole", episode_length=episode_length)
    return RandomisedPlant(env, declared_ranges(env))


def auto_reset_plants(env: RandomisedPlant, key: jax.Array, steps: int) -> np.ndarray:
    """(steps, k) the plant each step of an auto-resetting rollout ran on (zero force)."""
    train_env = AutoResetWrapper(env)

    def body(state, _):
        after = train_env.step(state, jnp.zeros(1))
        return after, state.info["plant"]

    _, plants = jax.lax.scan(body, train_env.reset(key), None, length=steps)
    return np.asarray(plants)


def test_each_episode_draws_its_own_plant_inside_the_declared_range():
    env = cartpole(episode_length=5)
    plants = auto_reset_plants(env, jax.random.PRNGKey(0), 50)
    episodes = np.unique(plants, axis=0)
    assert len(episodes) == 10  # 50 steps of 5-step episodes: 10 plants, each held 5 steps
    assert all(len(np.unique(plants[i : i + 5], axis=0)) == 1 for i in range(0, 50, 5))
    low, high = np.array(list(env.ranges.values()), np.float32).T
    assert np.all(plants >= low) and np.all(plants <= high)
    assert env.ranges == {
        "cart_mass": (0.7, 1.2),
        "pole_mass": (0.17, 0.29),
        "cart_friction": (0.0, 18.0),
        "pole_friction": (0.0, 0.0031),
    }


def test_the_step_runs_on_the_episodes_plant():
    env = cartpole()
    state = env.reset(jax.random.PRNGKey(1))
    plant = plant_params(env.params, env.ranges, state.info["plant"])
    assert float(plant.cart_friction) > 0.0  # not the model's frictionless plant
    action = jnp.array([5.0])
    drawn = env.step(state, action)
    by_hand = env.env.step(state, action, plant)
    nominal = env.env.step(state, action)
    np.testing.assert_array_equal(drawn.pipeline_state, by_hand.pipeline_state)
    assert not np.allclose(drawn.pipeline_state, nominal.pipeline_state)


def test_draws_are_the_seeds_and_vmap_over_seeds():
    env = cartpole()
    same = [auto_reset_plants(env, jax.random.PRNGKey(7), 20) for _ in range(2)]
    np.testing.assert_array_equal(*same)
    other = auto_reset_plants(env, jax.random.PRNGKey(8), 20)
    assert not np.allclose(same[0], other)
    batch = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    assert batch.info["plant"].shape == (4, 4)
    assert len(np.unique(np.asarray(batch.info["plant"]), axis=0)) == 4


def test_every_declared_range_maps_onto_the_tasks_params():
    glucose = declared_ranges(envs_mjx.make("glucose"))
    assert set(glucose) == {"p2", "p3", "n"}  # the model's n_decay is the env's n
    quadrotor = declared_ranges(envs_mjx.make("quadrotor"))
    assert quadrotor["mass"] == (0.027, 0.0345) and set(quadrotor) == {"mass", "ixx", "iyy", "izz"}
    for name in ("glucose", "quadrotor"):
        env = envs_mjx.make(name)
        state = RandomisedPlant(env, declared_ranges(env)).reset(jax.random.PRNGKey(0))
        assert np.all(np.isfinite(np.asarray(state.obs)))


def test_a_task_without_a_range_or_a_bad_range_is_a_one_line_error():
    from autosafe_jax.tasks import build_task

    with pytest.raises(ValueError, match="task 'quadruped' declares no uncertain parameters"):
        build_task(smoke_config("quadruped", "sac", randomise_plant=True))
    fixed = smoke_config(
        "cartpole", "sac", randomise_plant=True, env_overrides=(("cart_mass", 1.0),)
    )
    with pytest.raises(ValueError, match="draws cart_mass per episode; drop the env override"):
        build_task(fixed)
    env = envs_mjx.make("cartpole")
    with pytest.raises(ValueError, match="'length' is not a float field of CartPoleParams"):
        RandomisedPlant(env, {"length": (0.1, 0.2)})
    with pytest.raises(ValueError, match="range of 'pole_mass' is \\(0.3, 0.1\\)"):
        RandomisedPlant(env, {"pole_mass": (0.3, 0.1)})


def test_the_sweep_option_is_checked_recorded_and_names_the_run():
    from experiments.sweep import build_parser, run_name, sweep_config

    parse = build_parser().parse_args
    config = sweep_config(
        parse(["--task", "cartpole", "--randomise", "--env", "x_goal=0.2"]), "sac"
    )
    assert config.randomise_plant and config.to_dict()["randomise_plant"] is True
    assert run_name(config) == "sac@randomised@x_goal=0.2"
    assert run_name(sweep_config(parse(["--task", "cartpole"]), "sac")) == "sac"
    robust = parse(["--task", "cartpole", "--randomise", "--set", "robust_envelope=true"])
    assert run_name(sweep_config(robust, "sac")) == "sac@robust@randomised"
    with pytest.raises(SystemExit, match="--randomise: .*declares no uncertain parameters"):
        sweep_config(parse(["--task", "quadruped", "--randomise"]), "sac")
    with pytest.raises(SystemExit, match="--randomise: randomise_plant draws pole_mass"):
        sweep_config(parse(["--task", "cartpole", "--randomise", "--env", "pole_mass=0.2"]), "sac")


def test_a_randomised_run_trains_finite_and_resumes_bit_identically(tmp_path):
    from autosafe_jax.runner import run
    from autosafe_jax.train import make_train

    config = smoke_config("cartpole", "autosafe", total_steps=400, randomise_plant=True)
    whole = run(config, tmp_path / "whole", log=lambda _: None)
    split = tmp_path / "split"
    assert len(run(config, split, log=lambda _: None, max_chunks=1)) == 1
    assert run(config, split, log=lambda _: None) == whole
    for row in whole:
        values = [v for v in row.values() if isinstance(v, float)]
        assert np.all(np.isfinite(values))
    # The evaluation draws its plants from the same range: other numbers than the model's.
    trainer = make_train(config)
    nominal = make_train(smoke_config("cartpole", "autosafe", total_steps=400))
    params = trainer.init(jax.random.PRNGKey(0)).agent.actor_params
    drawn = trainer.evaluate(params, jax.random.PRNGKey(3))["eval_return"]
    fixed = nominal.evaluate(params, jax.random.PRNGKey(3))["eval_return"]
    assert float(drawn) != float(fixed)
