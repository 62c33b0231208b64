"""A numpy port of ``envs_mjx.cartpole`` for the peer benchmarks (Stable-Baselines3, SBX).

Same equations, constants, reward, violation, truncation, observation and initial-state
distribution as the JAX task with its default params; float64 physics, float32 observations.
Imports numpy and ``lmi`` only (no jax), so it runs in the torch-only ``.venv-peer``.
``tests/test_bench.py`` checks one step against the JAX env.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lmi.envelope import load_envelope
from lmi.models import cartpole as model

OBS_SIZE = 9


@dataclasses.dataclass(frozen=True)
class NumpyCartPoleParams:
    """The defaults of ``envs_mjx.cartpole.CartPoleParams`` (viscous friction off)."""

    cart_mass: float = model.CART_MASS
    pole_mass: float = model.POLE_MASS
    half_length: float = model.HALF_LENGTH
    gravity: float = model.GRAVITY
    force_limit: float = model.FORCE_LIMIT
    x_goal: float = 0.1
    reward_delta: float = 5.0
    action_penalty: float = 1e-4
    init_scale: float = 0.5
    control_period: float = 0.02
    episode_length: int = 500
    substeps: int = 4
    x_limit: float = model.X_LIMIT
    theta_limit: float = model.THETA_LIMIT
    cart_friction: float = 0.0  # N s/m
    pole_friction: float = 0.0  # N m s


def dynamics(p: NumpyCartPoleParams, s: np.ndarray, force: float) -> np.ndarray:
    """ds/dt (4,) for s = (x, x_dot, theta, theta_dot) and a force in N."""
    _, x_dot, theta, theta_dot = s
    mc, mp, l = p.cart_mass, p.pole_mass, p.half_length
    total = mc + mp
    sin, cos = np.sin(theta), np.cos(theta)
    tmp = (force + mp * l * theta_dot**2 * sin - p.cart_friction * x_dot) / total
    theta_acc = (p.gravity * sin - cos * tmp - p.pole_friction * theta_dot / (mp * l)) / (
        l * (4.0 / 3.0 - mp * cos**2 / total)
    )
    x_acc = tmp - mp * l * theta_acc * cos / total
    return np.array([x_dot, x_acc, theta_dot, theta_acc])


def rk4_hold(p: NumpyCartPoleParams, s: np.ndarray, force: float) -> np.ndarray:
    """One control period with the force held, ``substeps`` RK4 steps."""
    h = p.control_period / p.substeps
    for _ in range(p.substeps):
        k1 = dynamics(p, s, force)
        k2 = dynamics(p, s + 0.5 * h * k1, force)
        k3 = dynamics(p, s + 0.5 * h * k2, force)
        k4 = dynamics(p, s + h * k3, force)
        s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return s


def reward(p: NumpyCartPoleParams, s: np.ndarray, force: float) -> float:
    """``exp(-delta ||s - s_hat||) - beta F^2`` with ``s_hat = (x_goal, 0, 0, 0)``."""
    target = np.array([p.x_goal, 0.0, 0.0, 0.0])
    return float(np.exp(-p.reward_delta * np.linalg.norm(s - target)) - p.action_penalty * force**2)


def violated(p: NumpyCartPoleParams, s: np.ndarray) -> bool:
    """A safety constraint is broken strictly (``|x| > 0.5`` or ``|theta| > 0.785``)."""
    return bool(abs(s[0]) > p.x_limit or abs(s[2]) > p.theta_limit)


def observation(s: np.ndarray) -> np.ndarray:
    """(9,) float32 ``(x, x_dot, sin theta, cos theta, theta_dot, e)`` with ``e = s`` (s* = 0)."""
    x, x_dot, theta, theta_dot = s
    return np.array(
        [x, x_dot, np.sin(theta), np.cos(theta), theta_dot, *s], dtype=np.float32
    ).reshape(OBS_SIZE)


class NumpyCartPole:
    """The cart-pole task with a gymnasium-like ``reset`` / ``step`` (no gymnasium import).

    ``step`` returns ``(obs, reward, terminated, truncated, info)``: ``terminated`` on a
    violation, ``truncated`` at ``episode_length`` steps.
    """

    def __init__(self, params: NumpyCartPoleParams | None = None, seed: int = 0) -> None:
        self.params = params or NumpyCartPoleParams()
        self.chol_q = np.linalg.cholesky(load_envelope("cartpole").Q)
        self.rng = np.random.default_rng(seed)
        self.state = np.zeros(4)
        self.steps = 0

    def sample_start(self) -> np.ndarray:
        """Uniform in ``{e : e' P e <= init_scale}`` (the JAX task's start distribution)."""
        v = self.rng.standard_normal(4)
        v /= np.linalg.norm(v)
        radius = self.rng.uniform() ** 0.25
        return np.sqrt(self.params.init_scale) * radius * (self.chol_q @ v)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.state = self.sample_start()
        self.steps = 0
        return observation(self.state), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        p = self.params
        force = float(
            np.clip(np.asarray(action, np.float64).reshape(-1)[0], -p.force_limit, p.force_limit)
        )
        self.state = rk4_hold(p, self.state, force)
        self.steps += 1
        terminated = violated(p, self.state)
        truncated = (not terminated) and self.steps >= p.episode_length
        return observation(self.state), reward(p, self.state, force), terminated, truncated, {}
