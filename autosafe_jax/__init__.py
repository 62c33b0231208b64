"""AutoSafe in JAX: the safe policy (SEM, ERA, SCM), SAC, and the jitted training loop.

Public entry points: ``load_policy`` / ``make_policy`` (inference, no trainer needed),
``make_train`` (pure training functions), ``runner.run`` (host loop with checkpoints).
"""

from autosafe_jax.config import TrainConfig, paper_config
from autosafe_jax.inference import LoadedPolicy, load_policy, make_policy

__all__ = ["LoadedPolicy", "TrainConfig", "load_policy", "make_policy", "paper_config"]
