"""Training configuration: the paper's SAC defaults (Table 1) and per-task settings (Table 2)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

WARMUP_ACTIONS = ("uniform", "policy")
MATMUL_DTYPES = ("float32", "bfloat16")  # networks.hidden_dot_general


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (a run directory stores it as JSON).

    Shapes and sizes (hidden, batch_size, buffer_size, chunk_steps, ...) are static: changing
    them recompiles. Every field is documented here; defaults are the paper's (Tables 1-2).
    """

    task: str = "cartpole"  # a registered task (autosafe_jax.tasks: the shipped four or yours)
    method: str = "autosafe"  # autosafe_jax.methods name
    seeds: int = 5  # independent seeds trained together (vmapped)
    seed: int = 0  # base seed: seed i uses PRNGKey(seed + i)
    total_steps: int = 200_000  # env steps per seed (Table 2)
    buffer_size: int = 200_000  # replay capacity per seed (Table 2)
    episode_length: int = 500  # steps per episode (Table 2; passed to the env)
    gamma: float = 0.99  # discount (Table 1)
    actor_lr: float = 3e-4  # Adam (Table 1)
    critic_lr: float = 3e-4  # Adam (Table 1)
    tau: float = 0.005  # Polyak target smoothing (Table 1)
    hidden: tuple[int, ...] = (256, 256)  # MLP widths, ReLU (Table 1)
    # The hidden layers' products: "float32", or "bfloat16" operands accumulated in float32
    # (parameters, activations and gradients stay float32; networks.bf16_dot). Ours, for speed.
    matmul_dtype: str = "float32"
    batch_size: int = 128  # (Table 1)
    alpha: float = 0.1  # entropy coefficient, fixed per task (Table 2)
    autotune_alpha: bool = False  # learn alpha towards target_entropy instead
    alpha_lr: float = 3e-4  # Adam step for log(alpha) when autotuned
    target_entropy: float | None = None  # default: -action_size
    # Updates start after this many env steps. Meanwhile a_theta is drawn per warmup_actions
    # and still composed by the method, so AutoSafe stays safe while warming up:
    # "uniform" = uniformly in the action box, "policy" = the freshly initialised actor's own
    # samples (the quadrotor default: uniform thrusts are too violent even when blended).
    warmup_steps: int = 1_000
    warmup_actions: str = "uniform"
    eval_episodes: int = 5  # episodes per evaluation, run in parallel
    # Env steps per jitted chunk. A chunk ends with one deterministic evaluation and one
    # checkpoint, so this is also the evaluation period (10^4 steps, Table 1).
    chunk_steps: int = 10_000
    # Transitions are staged and written into the replay ring in blocks of this many steps
    # (they become sampleable at the end of their block; one update per env step still holds).
    # Writing the ring once per block instead of once per step keeps XLA from copying the whole
    # buffer inside the scan (see buffer.add_block).
    insert_block: int = 50
    # The host loop runs a chunk as segments of at most this many env steps (see
    # segment_steps) and reports progress between them; the per-step metric sums are added
    # segment by segment, so it is recorded with the run.
    segment_target_steps: int = 500
    t_min: float = 1.0  # ERA temperature range (App. D.1.2)
    t_max: float = 25.0
    min_keep: float = 1e-3  # floor on 1 - lam in the blended log-density
    env_overrides: tuple[tuple[str, Any], ...] = ()  # extra envs_mjx.make overrides
    # Use the task's robust envelope (lmi/envelopes/<task>-robust: one (P, K) for every model of
    # the range the task declares, docs/envelopes.md) instead of the nominal one.
    robust_envelope: bool = False
    # Draw each episode's plant (training and evaluation alike) uniformly from the box of the
    # uncertain range the task's model declares (UNCERTAIN in lmi/models/<task>.py, the range
    # the robust envelope is certified over): domain randomisation, envs_mjx.randomise.
    randomise_plant: bool = False
    # Method hyperparameters (docs/methods.md); each is read only by the methods named.
    lyapunov_weight: float = 1.0  # lyapunov: r' = r + w (V(e) - V(e')), V(e) = e'Pe
    lam_init: float = 0.99  # adalam*: the weight on a_safe at the start of training
    lam_final: float = 0.0  # adalam: the weight at the end (linear decay)
    lam_exp_rate: float = 5.0  # adalam-exp: lam = lam_init exp(-rate progress)
    lam_lr: float = 1e-3  # adalam-learned: the largest change of lam per update
    cost_budget: float = 0.01  # lagrangian: allowed per-step rate of envelope exits
    dual_lr: float = 3e-3  # lagrangian: dual ascent step on log(multiplier)
    log_dual_init: float = 0.0  # lagrangian: log(multiplier) at the start
    log_dual_min: float = -10.0  # lagrangian: log(multiplier) is kept in [min, max]
    log_dual_max: float = 5.0
    cbf_k: float = 0.5  # cbf: class-K gain of the barrier rows (0 < k <= 1)

    def __post_init__(self) -> None:
        positive = ("seeds", "total_steps", "buffer_size", "batch_size", "chunk_steps")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.total_steps % self.chunk_steps:
            raise ValueError(
                f"total_steps ({self.total_steps}) must be a multiple of chunk_steps "
                f"({self.chunk_steps})"
            )
        if self.chunk_steps % self.insert_block or self.buffer_size % self.insert_block:
            raise ValueError(
                f"insert_block ({self.insert_block}) must divide chunk_steps ({self.chunk_steps}) "
                f"and buffer_size ({self.buffer_size})"
            )
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.warmup_actions not in WARMUP_ACTIONS:
            raise ValueError(
                f"warmup_actions must be one of {WARMUP_ACTIONS}, got {self.warmup_actions!r}"
            )
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(
                f"matmul_dtype must be one of {MATMUL_DTYPES}, got {self.matmul_dtype!r}"
            )
        if not 0.0 < self.t_min < self.t_max:
            raise ValueError(f"need 0 < t_min < t_max, got {self.t_min}, {self.t_max}")
        check_method_hyperparameters(self)

    @property
    def num_chunks(self) -> int:
        """Number of jitted chunks in the run."""
        return self.total_steps // self.chunk_steps

    @property
    def segment_steps(self) -> int:
        """Env steps per progress segment: the host loop runs a chunk as segments of this many
        steps (one compiled program, called repeatedly) so it can report progress inside the
        chunk. The largest multiple of ``insert_block`` that divides ``chunk_steps`` and is at
        most ``segment_target_steps`` (``insert_block`` itself when none is)."""
        best = self.insert_block
        for steps in range(self.insert_block, self.segment_target_steps + 1, self.insert_block):
            if self.chunk_steps % steps == 0:
                best = steps
        return best

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists)."""
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["env_overrides"] = [list(kv) for kv in self.env_overrides]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of ``to_dict``; unknown keys are an error naming them. A config written
        before the method hyperparameters were fields gets their defaults (the values those
        runs used), and one with the retired ``eval_every`` (always ``chunk_steps``) loads."""
        d = dict(d)
        if "eval_every" in d and d.pop("eval_every") != d.get("chunk_steps", cls.chunk_steps):
            raise ValueError("eval_every differs from chunk_steps: not a config this code wrote")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config field(s) {unknown}; valid: {sorted(known)}")
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        if "env_overrides" in d:
            d["env_overrides"] = tuple(
                (k, tuple(v) if isinstance(v, list) else v) for k, v in d["env_overrides"]
            )
        return cls(**d)

    def differences(self, other: TrainConfig) -> list[str]:
        """Names of the fields whose values differ between ``self`` and ``other``."""
        a, b = self.to_dict(), other.to_dict()
        return [k for k in a if a[k] != b[k]]


def read_run_config(run_dir: Path) -> TrainConfig:
    """The ``TrainConfig`` of the run in ``run_dir`` (its ``config.json``); a one-line error
    when there is no run there or the file is damaged."""
    config_path = Path(run_dir) / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    try:
        return TrainConfig.from_dict(json.loads(config_path.read_text()))
    except (ValueError, TypeError, KeyError) as error:
        raise ValueError(f"{config_path} is damaged ({error}); cannot tell what ran") from None


def check_method_hyperparameters(config: TrainConfig) -> None:
    """One-line errors for method hyperparameters outside their meaningful range."""
    ranges = {
        "lam_init": (0.0, 1.0),
        "lam_final": (0.0, 1.0),
        "lyapunov_weight": (0.0, float("inf")),
        "lam_exp_rate": (0.0, float("inf")),
        "cost_budget": (0.0, float("inf")),
    }
    for name, (low, high) in ranges.items():
        value = getattr(config, name)
        if not low <= value <= high:
            raise ValueError(f"{name} must be in [{low}, {high}], got {value}")
    for name in ("lam_lr", "dual_lr"):
        if not getattr(config, name) > 0.0:
            raise ValueError(f"{name} must be > 0, got {getattr(config, name)}")
    if not 0.0 < config.cbf_k <= 1.0:
        raise ValueError(f"cbf_k must be in (0, 1], got {config.cbf_k}")
    if not config.log_dual_min <= config.log_dual_init <= config.log_dual_max:
        raise ValueError(
            f"need log_dual_min <= log_dual_init <= log_dual_max, got {config.log_dual_min}, "
            f"{config.log_dual_init}, {config.log_dual_max}"
        )


def paper_config(task: str, method: str = "autosafe", **overrides: Any) -> TrainConfig:
    """The paper's configuration for ``task`` and ``method`` (TrainConfig's defaults with the
    task's registered ones, Table 2 for shipped tasks), with ``overrides`` applied.

    Unknown tasks or override names raise a ``ValueError`` listing the valid ones.
    """
    from autosafe_jax.tasks import get_task  # the task registry; it imports this module

    defaults = get_task(task).defaults
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown config field(s) {unknown}; valid: {sorted(known)}")
    values: dict[str, Any] = dict(defaults, task=task, method=method)
    values.update(overrides)
    return TrainConfig(**values)


# Tiny sizes for smoke runs, tests and notebook demos: a chunk compiles in seconds.
SMOKE_SIZES: dict[str, Any] = dict(
    seeds=1,
    total_steps=200,
    chunk_steps=200,
    buffer_size=1000,
    hidden=(16, 16),
    batch_size=16,
    warmup_steps=50,
    eval_episodes=2,
    episode_length=100,
    insert_block=50,
)


def smoke_config(task: str = "cartpole", method: str = "autosafe", **overrides: Any) -> TrainConfig:
    """``paper_config(task, method)`` at ``SMOKE_SIZES`` (tiny networks, buffer and budget),
    with ``overrides`` applied on top. For tests and demos, not for results."""
    return paper_config(task, method, **{**SMOKE_SIZES, **overrides})
