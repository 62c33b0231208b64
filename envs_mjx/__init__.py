"""Pure-JAX safe-RL tasks in the Brax Env API, each paired with a verified safety envelope.

import envs_mjx
env = envs_mjx.make("cartpole", x_goal=0.2)
state = env.reset(jax.random.key(0))
"""

from envs_mjx.base import AutoResetWrapper, EnvState, SafeEnv
from envs_mjx.registry import make, names, register

__all__ = ["AutoResetWrapper", "EnvState", "SafeEnv", "make", "names", "register"]
