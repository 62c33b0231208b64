"""rejax's pure-JAX SAC on our cart-pole (a gymnax adapter around ``envs_mjx.cartpole``).

Runs only in ``.venv-jaxpeers`` (our package + rejax 0.1.3); prints one JSON line::

    .venv-jaxpeers/bin/python -m experiments.peer_rejax --steps 5000 --seeds 1

Same sizes as ours: MLP [256, 256], batch 128, lr 3e-4, gamma 0.99, polyak 0.995 (tau 0.005),
buffer 2e5, one update per env step, updates after 1000 steps. Differences rejax imposes: its
entropy coefficient is always learned (from alpha = 1; there is no fixed-alpha option), its
buffer treats a time-limit truncation as a termination, and its periodic evaluation is replaced
by a no-op here so that only training is timed.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import jax
import numpy as np
from gymnax.environments import spaces
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from rejax import SAC
from rejax.compat.brax2gymnax import Brax2GymnaxEnv

import envs_mjx


class CartPoleGymnax(Brax2GymnaxEnv):
    """rejax's Brax adapter, with our action box (+-30 N) instead of Brax's [-1, 1], and the
    pre-1.0 gymnax ``step`` contract rejax 0.1.3 unpacks: ``(obs, state, reward, done, info)``
    with auto-reset (gymnax 1.0, which pip resolves for rejax, returns six values)."""

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any = None):
        after = self.env.step(state, action)
        fresh = self.env.reset(key)
        done = after.done > 0.5
        state = jax.tree.map(lambda a, b: jax.lax.select(done, a, b), fresh, after)
        return state.obs, state, after.reward, done, {}

    def reset(self, key: jax.Array, params: Any = None):
        state = self.env.reset(key)
        return state.obs, state

    def action_space(self, params: Any) -> spaces.Box:
        env = self.env
        return spaces.Box(low=env.action_low, high=env.action_high, shape=(env.action_size,))


def make_algo(steps: int, buffer_size: int) -> SAC:
    """rejax SAC with the paper's cart-pole sizes; ``train`` runs ``steps`` env steps."""
    env = CartPoleGymnax(envs_mjx.make("cartpole"))
    algo = SAC.create(
        env=env,
        env_params=env.default_params,
        total_timesteps=steps,
        eval_freq=steps,
        skip_initial_evaluation=True,
        num_envs=1,
        buffer_size=buffer_size,
        fill_buffer=1_000,
        batch_size=128,
        learning_rate=3e-4,
        gamma=0.99,
        polyak=0.995,
        target_update_freq=1,
        num_epochs=1,
        hidden_layer_sizes=(256, 256),
    )
    return algo.replace(eval_callback=lambda algo, ts, rng: ())


def run(steps: int, seeds: int, buffer_size: int) -> dict[str, Any]:
    """Untimed warm-up call of ``steps`` steps (compiles), then the same again, timed."""
    algo = make_algo(steps, buffer_size)
    devices = jax.devices()[: max(1, min(jax.device_count(), seeds))]
    padded = math.ceil(seeds / len(devices)) * len(devices)
    sharding = NamedSharding(Mesh(np.array(devices), ("seed",)), PartitionSpec("seed"))
    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(0), padded), sharding)
    state = jax.jit(jax.vmap(algo.init_state))(keys)
    train = jax.jit(jax.vmap(lambda ts: algo.train(train_state=ts)[0]), donate_argnums=0)
    start = time.perf_counter()
    state = jax.block_until_ready(train(state))
    warm_s = time.perf_counter() - start
    # The warm-up's output types differ (weak -> strong ints): compile for them, untimed.
    compiled = train.lower(state).compile()
    start = time.perf_counter()
    state = jax.block_until_ready(compiled(state))
    seconds = time.perf_counter() - start
    from importlib.metadata import version

    return {
        "lib": "rejax",
        "version": version("rejax"),
        "seeds": seeds,
        "padded_seeds": padded,
        "devices": len(devices),
        "steps": steps,
        "warm_s": warm_s,
        "seconds": seconds,
        "steps_per_s_per_seed": steps / seconds,
        "seed_steps_per_s": seeds * steps / seconds,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=5_000)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--buffer-size", type=int, default=200_000)
    args = parser.parse_args(argv)
    print(json.dumps(run(args.steps, args.seeds, args.buffer_size)), flush=True)


if __name__ == "__main__":
    main()
