"""Cart-pole balancing at a target position (App. D.2.1, E.6).

Nonlinear cart-pole of Florian (2007) / gym, with the viscous friction terms of the same authors'
Phy-DRL code (off by default; their values are cart 18 and pole 0.0031, a model-mismatch knob)::

    tmp    = (F + mp l th_dot^2 sin th - fc x_dot) / (mc + mp)
    th_acc = (g sin th - cos th tmp - fp th_dot / (mp l)) / (l (4/3 - mp cos^2 th / (mc + mp)))
    x_acc  = tmp - mp l th_acc cos th / (mc + mp)

State ``s = (x, x_dot, theta, theta_dot)`` (m, m/s, rad, rad/s; theta = 0 upright, not wrapped),
the force ``F`` in N clipped to ``+-force_limit`` and held for one 0.02 s control step (50 Hz),
integrated with ``substeps`` RK4 steps. ``lmi/models/cartpole.py`` is the linearisation of
exactly these equations (without friction) at the upright equilibrium ``s* = 0``.

Observation (9,): ``(x, x_dot, sin theta, cos theta, theta_dot)`` with ``e = s - s*`` appended.
Reward (Cao et al. 2022): ``exp(-reward_delta ||s - s_hat||) - action_penalty F^2`` with
``s_hat = (x_goal, 0, 0, 0)``; ``action_penalty = 1e-4`` per N^2 costs at most 0.09 at 30 N
against a distance term in (0, 1], so it shapes but does not dominate.
Violation: ``|x| > 0.5`` or ``|theta| > 0.785`` (the model's safety rows). Truncation at
``episode_length`` (500) steps.

Initial state: ``e0`` uniform in the ellipsoid ``{e : e' P e <= init_scale}`` of the task's
envelope (``e0 = sqrt(init_scale) L v``, ``Q = P^-1 = L L'``, ``v`` uniform in the unit ball),
so every start lies inside the safety envelope.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.common import sample_ellipsoid
from envs_mjx.ode_task import OdeTask
from lmi.models import cartpole as cartpole_model


@struct.dataclass
class CartPoleParams:
    """Physical constants, reward and reset of the cart-pole task (all vmappable except the static
    ``episode_length`` and ``substeps``).

    Attributes:
      cart_mass, pole_mass: kg.
      half_length: m, half the pole length (pivot to centre of mass).
      gravity: m/s^2.
      force_limit: N, the force is clipped to ``[-force_limit, force_limit]``.
      cart_friction: N s/m, viscous cart friction (Phy-DRL uses 18; 0 matches the linear model).
      pole_friction: N m s, viscous pole friction (Phy-DRL uses 0.0031).
      x_goal: m, target cart position of the reward (App. E.6 sweeps 0 to 0.3).
      reward_delta: sharpness of ``exp(-delta ||s - s_hat||)``.
      action_penalty: beta of ``- beta F^2`` (1/N^2).
      init_scale: initial states are uniform in ``{e' P e <= init_scale}``.
      control_period: s per control step (50 Hz).
      episode_length: steps per episode (Table 2).
      substeps: RK4 steps per control step.
    """

    cart_mass: float = cartpole_model.CART_MASS
    pole_mass: float = cartpole_model.POLE_MASS
    half_length: float = cartpole_model.HALF_LENGTH
    gravity: float = cartpole_model.GRAVITY
    force_limit: float = cartpole_model.FORCE_LIMIT
    cart_friction: float = 0.0
    pole_friction: float = 0.0
    x_goal: float = 0.1
    reward_delta: float = 5.0
    action_penalty: float = 1e-4
    init_scale: float = 0.5
    control_period: float = 0.02
    episode_length: int = struct.field(pytree_node=False, default=500)
    substeps: int = struct.field(pytree_node=False, default=4)


def dynamics(params: CartPoleParams, s: jax.Array, a: jax.Array) -> jax.Array:
    """ds/dt (4,) of the cart-pole. s: (4,) (x, x_dot, theta, theta_dot); a: (1,) force in N."""
    _, x_dot, theta, theta_dot = s[0], s[1], s[2], s[3]
    mc, mp, l = params.cart_mass, params.pole_mass, params.half_length
    total = mc + mp
    sin, cos = jnp.sin(theta), jnp.cos(theta)
    tmp = (a[0] + mp * l * theta_dot**2 * sin - params.cart_friction * x_dot) / total
    theta_acc = (params.gravity * sin - cos * tmp - params.pole_friction * theta_dot / (mp * l)) / (
        l * (4.0 / 3.0 - mp * cos**2 / total)
    )
    x_acc = tmp - mp * l * theta_acc * cos / total
    return jnp.stack([x_dot, x_acc, theta_dot, theta_acc])


def reward(params: CartPoleParams, s: jax.Array, a: jax.Array) -> jax.Array:
    """() reward ``exp(-delta ||s - s_hat||) - beta a^2``. s: (4,); a: (1,) applied force."""
    target = jnp.stack([jnp.asarray(params.x_goal), 0.0, 0.0, 0.0])
    distance = jnp.linalg.norm(s - target)
    return jnp.exp(-params.reward_delta * distance) - params.action_penalty * jnp.sum(a**2)


class CartPole(OdeTask):
    """Cart-pole balancing (App. D.2.1). obs (9,), action (1,) force in N, e (4,)."""

    name: ClassVar[str] = "cartpole"
    params_type: ClassVar[type] = CartPoleParams
    model_name: ClassVar[str] = "cartpole"
    time_unit: ClassVar[str] = "s"
    state_units: ClassVar[tuple[str, ...]] = ("m", "m/s", "rad", "rad/s")
    action_units: ClassVar[tuple[str, ...]] = ("N",)

    def __init__(self, params: CartPoleParams | None = None) -> None:
        from lmi.envelope import load_envelope  # numpy only

        super().__init__(CartPoleParams() if params is None else params)
        self.envelope = load_envelope(self.name)
        self._chol_q = np.linalg.cholesky(self.envelope.Q).astype(np.float32)

    @property
    def action_low(self) -> np.ndarray:
        return np.full((1,), -self.params.force_limit, np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.full((1,), self.params.force_limit, np.float32)

    def initial_state(self, params: CartPoleParams, rng: jax.Array) -> jax.Array:
        """A start uniform in the envelope scaled by ``init_scale``."""
        return sample_ellipsoid(rng, self._chol_q, params.init_scale) + self.s_star

    def dynamics(self, params: CartPoleParams, s: jax.Array, a: jax.Array) -> jax.Array:
        return dynamics(params, s, a)

    def observe(
        self, params: CartPoleParams, s: jax.Array, previous: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """``(x, x_dot, sin theta, cos theta, theta_dot, e)`` (9,) and e (4,)."""
        e = s - self.s_star
        return jnp.concatenate([s[:2], jnp.sin(s[2:3]), jnp.cos(s[2:3]), s[3:4], e]), e

    def reward(
        self, params: CartPoleParams, s: jax.Array, a: jax.Array, violated: jax.Array
    ) -> jax.Array:
        return reward(params, s, a)

    def clip_action(self, params: CartPoleParams, action: jax.Array) -> jax.Array:
        """The force clipped to ``+-force_limit`` of ``params`` (vmappable)."""
        return jnp.clip(action, -params.force_limit, params.force_limit)
