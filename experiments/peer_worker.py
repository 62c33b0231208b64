"""One timed SAC run of a peer library on the numpy cart-pole; prints one JSON line.

Run by ``experiments.bench_peer`` inside the peer's own venv (never imported by our package)::

    .venv-peer/bin/python experiments/peer_worker.py --lib sb3 --steps 5000 --threads 1
    .venv-jaxpeers/bin/python experiments/peer_worker.py --lib sbx --steps 5000

Hyperparameters are the paper's cart-pole ones (Tables 1-2): MLP [256, 256], batch 128,
lr 3e-4, gamma 0.99, tau 0.005, fixed entropy coefficient 0.1, one update per env step,
buffer 2e5, updates from step 1000 on (our ``warmup_steps``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from experiments.cartpole_np import OBS_SIZE, NumpyCartPole  # noqa: E402

LEARNING_STARTS = 1_000


def make_gym_env(seed: int) -> Any:
    """The numpy cart-pole as a ``gymnasium.Env`` (imported here: only the peer venvs have it)."""
    import gymnasium as gym
    import numpy as np

    class GymCartPole(gym.Env):
        """gymnasium view of :class:`NumpyCartPole`."""

        metadata: dict = {"render_modes": []}

        def __init__(self) -> None:
            self.core = NumpyCartPole(seed=seed)
            limit = self.core.params.force_limit
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_SIZE,), np.float32)
            self.action_space = gym.spaces.Box(-limit, limit, (1,), np.float32)

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            super().reset(seed=seed)
            return self.core.reset(seed)

        def step(self, action):
            return self.core.step(action)

    return GymCartPole()


def build_model(lib: str, env: Any, buffer_size: int, seed: int) -> Any:
    """The peer's SAC with the paper's cart-pole hyperparameters."""
    if lib == "sb3":
        from stable_baselines3 import SAC
    elif lib == "sbx":
        from sbx import SAC
    else:
        raise SystemExit(f"unknown --lib {lib!r} (sb3 or sbx)")
    kwargs: dict[str, Any] = dict(
        learning_rate=3e-4,
        buffer_size=buffer_size,
        learning_starts=LEARNING_STARTS,
        batch_size=128,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef=0.1,
        policy_kwargs=dict(net_arch=[256, 256]),
        seed=seed,
        verbose=0,
    )
    if lib == "sb3":
        kwargs["device"] = "cpu"
    return SAC("MlpPolicy", env, **kwargs)


def library_version(lib: str) -> str:
    """Installed version of the peer library."""
    from importlib.metadata import version

    return version("stable-baselines3" if lib == "sb3" else "sbx-rl")


def run(lib: str, steps: int, warmup: int, threads: int, buffer_size: int, seed: int) -> dict:
    """Warm up (no timing), then time ``steps`` env steps with one update each."""
    if lib == "sb3":
        import torch

        torch.set_num_threads(threads)
    model = build_model(lib, make_gym_env(seed), buffer_size, seed)
    start = time.perf_counter()
    model.learn(total_timesteps=warmup)
    warm_s = time.perf_counter() - start
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    seconds = time.perf_counter() - start
    return {
        "lib": lib,
        "version": library_version(lib),
        "threads": threads if lib == "sb3" else None,
        "steps": steps,
        "warmup_steps": warmup,
        "warmup_s": warm_s,
        "seconds": seconds,
        "steps_per_s": steps / seconds,
        "pid": os.getpid(),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lib", choices=("sb3", "sbx"), required=True)
    parser.add_argument("--steps", type=int, default=5_000, help="timed env steps")
    parser.add_argument(
        "--warmup", type=int, default=1_500, help=f"untimed steps first (> {LEARNING_STARTS})"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (sb3)")
    parser.add_argument("--buffer-size", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    result = run(args.lib, args.steps, args.warmup, args.threads, args.buffer_size, args.seed)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
