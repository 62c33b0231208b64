"""3D quadrotor goal reaching (paper App. D.2.3): a Crazyflie 2.x flying from (1.5, 1.5, 1.5)
to (2.5, 2.5, 2.5) inside the box ``-5 < x, y < 5``, ``0 < z < 5`` with ``|roll|, |pitch|``
limited.

State ``s`` (12,): position (x, y, z), ZYX Euler angles (roll, pitch, yaw), world-frame velocity,
body angular rates (p, q, r); conventions and constants in ``lmi.models.quadrotor``.
Action (4,): motor thrusts in N, clipped to ``[0, f_max]``.

Dynamics: full nonlinear rigid body, thrust along the body z axis, Euler's equations with the
diagonal inertia (gyroscopic term included), the ZYX Euler-angle kinematics of the body rates,
an optional constant world-frame disturbance force ``wind``; RK4 with ``substeps`` steps inside
each 20 ms zero-order-hold control period. No ground contact: ``z <= 0`` is a violation.

Observation (24,): ``s / OBS_SCALE`` then ``e / OBS_SCALE`` with ``e = s - s_star`` the envelope
coordinates; ``OBS_SCALE`` is the model's state scale (the safety half-ranges for position and
attitude, the loose bounds for yaw, velocities and rates), so every entry is O(1) in normal
flight.

Reward: ``exp(-alpha ||p - p_goal||^2 - beta ||(a - a*) / a*||^2)``. The paper penalises
``||a||^2`` on the raw thrusts; for a 27 g Crazyflie that is ~1e-6 at ``beta = 1e-4`` and, worse,
it penalises hovering, which the task needs. Penalising the relative deviation from the hover
thrust is dimensionless, zero at a hover over the goal, and keeps the paper's weights.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.common import safety_rows
from envs_mjx.integrate import zero_order_hold
from envs_mjx.ode_task import OdeTask
from lmi.models import quadrotor as qm

OBS_SCALE = np.asarray(qm.model().state_scale, dtype=np.float32)
"""(12,) divisor of the state and of ``e`` in the observation."""

_ROWS, _RHS = safety_rows(qm.model())  # 6 position rows, then 4 attitude rows
_S_STAR = np.asarray(qm.model().s_star, dtype=np.float32)
_POSITION_ROWS = 6


@struct.dataclass
class QuadrotorParams:
    """Physical and task constants (replace or vmap them for mismatch / robustness tests).

    Attributes:
      mass: kg. ixx, iyy, izz: kg m^2. arm: m, motor to centre. gamma: m, yaw torque per N.
      gravity: m/s^2. f_max: N, the largest thrust of one motor.
      start, goal: (3,) positions in m. alpha, beta: reward weights (see the module docstring).
      init_pos_noise: m, half-width of the uniform noise on the start position.
      init_att_noise: rad, half-width on each Euler angle.
      init_vel_noise: m/s and rad/s, half-width on the velocities and the body rates.
      wind: (3,) constant world-frame disturbance force in N (0.01 N is 4 % of the weight).
      dt: s, control period (50 Hz).
      substeps: RK4 steps per control period (static).
      episode_length: steps before truncation (static).
    """

    mass: float = qm.MASS
    ixx: float = qm.IXX
    iyy: float = qm.IYY
    izz: float = qm.IZZ
    arm: float = qm.ARM
    gamma: float = qm.GAMMA
    gravity: float = qm.GRAVITY
    f_max: float = qm.F_MAX
    start: tuple[float, float, float] = qm.START
    goal: tuple[float, float, float] = qm.GOAL
    alpha: float = 1.0
    beta: float = 1e-4
    init_pos_noise: float = 0.05
    init_att_noise: float = 0.02
    init_vel_noise: float = 0.02
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dt: float = qm.DT
    substeps: int = struct.field(pytree_node=False, default=4)
    episode_length: int = struct.field(pytree_node=False, default=1000)


def rotation(euler: jax.Array) -> jax.Array:
    """(3, 3) body-to-world rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` of ZYX angles euler (3,)."""
    cr, cp, cy = jnp.cos(euler)
    sr, sp, sy = jnp.sin(euler)
    return jnp.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def euler_rates(euler: jax.Array, omega: jax.Array) -> jax.Array:
    """(3,) ZYX Euler-angle rates of body rates omega (3,) at angles euler (3,).

    Singular at pitch = +-pi/2, far outside the attitude limit.
    """
    roll, pitch = euler[0], euler[1]
    p, q, r = omega
    sr, cr = jnp.sin(roll), jnp.cos(roll)
    tp, cp = jnp.tan(pitch), jnp.cos(pitch)
    return jnp.stack(
        [
            p + sr * tp * q + cr * tp * r,
            cr * q - sr * r,
            (sr * q + cr * r) / cp,
        ]
    )


def moments(params: QuadrotorParams, a: jax.Array) -> jax.Array:
    """(3,) body moments (Mx, My, Mz) in N m of motor thrusts a (4,) in N."""
    k = params.arm / jnp.sqrt(2.0)
    f1, f2, f3, f4 = a
    return jnp.stack(
        [
            k * (f1 + f2 - f3 - f4),
            k * (-f1 + f2 + f3 - f4),
            params.gamma * (-f1 + f2 - f3 + f4),
        ]
    )


def dynamics(params: QuadrotorParams, s: jax.Array, a: jax.Array) -> jax.Array:
    """(12,) time derivative ``ds/dt`` of state s (12,) under motor thrusts a (4,) in N."""
    euler, vel, omega = s[3:6], s[6:9], s[9:12]
    inertia = jnp.stack([params.ixx, params.iyy, params.izz])
    thrust_dir = rotation(euler)[:, 2]
    gravity = jnp.stack([0.0, 0.0, -params.gravity])
    acc = thrust_dir * jnp.sum(a) / params.mass + gravity + jnp.asarray(params.wind) / params.mass
    domega = (moments(params, a) - jnp.cross(omega, inertia * omega)) / inertia
    return jnp.concatenate([vel, euler_rates(euler, omega), acc, domega]).astype(s.dtype)


def violation(s: jax.Array) -> jax.Array:
    """() float32, 1.0 when s (12,) breaks one of the model's safety rows (or is not finite).

    Safe: ``-5 < x, y < 5``, ``0 < z < 5``, ``|roll| <= ATTITUDE_LIMIT``, ``|pitch| <= ...``: the
    rows of ``lmi.models.quadrotor``, with the position box open (touching the ground at z = 0
    is a crash), so its six rows break on equality and the attitude rows only past it.
    """
    over = jnp.asarray(_ROWS) @ (s - jnp.asarray(_S_STAR)) - jnp.asarray(_RHS)
    outside = jnp.any(over[:_POSITION_ROWS] >= 0.0) | jnp.any(over[_POSITION_ROWS:] > 0.0)
    broken = ~jnp.all(jnp.isfinite(s))
    return (outside | broken).astype(jnp.float32)


def wrap_yaw(s: jax.Array) -> jax.Array:
    """State s (12,) with yaw wrapped to [-pi, pi)."""
    yaw = jnp.mod(s[5] + jnp.pi, 2.0 * jnp.pi) - jnp.pi
    return s.at[5].set(yaw)


class Quadrotor(OdeTask):
    """The 3D quadrotor goal-reaching task (see the module docstring)."""

    name: ClassVar[str] = "quadrotor"
    params_type: ClassVar[type] = QuadrotorParams
    model_name: ClassVar[str] = "quadrotor"

    def __init__(self, params: QuadrotorParams | None = None) -> None:
        super().__init__(params if params is not None else QuadrotorParams())

    @property
    def action_low(self) -> np.ndarray:
        return np.zeros(4, dtype=np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.full(4, self.params.f_max, dtype=np.float32)

    def initial_state(self, params: QuadrotorParams, rng: jax.Array) -> jax.Array:
        """Hover-still start at ``params.start`` plus uniform noise."""
        half = jnp.concatenate(
            [
                jnp.full(3, params.init_pos_noise),
                jnp.full(3, params.init_att_noise),
                jnp.full(6, params.init_vel_noise),
            ]
        )
        noise = jax.random.uniform(rng, (12,), minval=-1.0, maxval=1.0) * half
        s = jnp.zeros(12).at[0:3].set(jnp.asarray(params.start)) + noise
        return s.astype(jnp.float32)

    def dynamics(self, params: QuadrotorParams, s: jax.Array, a: jax.Array) -> jax.Array:
        return dynamics(params, s, a)

    def advance(self, params: QuadrotorParams, s: jax.Array, a: jax.Array) -> jax.Array:
        """One 20 ms step (``params.dt``, RK4 substeps), yaw wrapped to [-pi, pi)."""
        return wrap_yaw(
            zero_order_hold(lambda x, u: dynamics(params, x, u), s, a, params.dt, params.substeps)
        )

    def observe(
        self, params: QuadrotorParams, s: jax.Array, previous: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Observation (24,) and envelope coordinates e (12,) of state s (12,)."""
        e = s - jnp.asarray(self.s_star)
        scale = jnp.asarray(OBS_SCALE)
        return jnp.concatenate([s / scale, e / scale]), e

    def reward(
        self, params: QuadrotorParams, s: jax.Array, a: jax.Array, violated: jax.Array
    ) -> jax.Array:
        """() reward of arriving in s (12,) under thrusts a (4,) (see the module docstring)."""
        dist2 = jnp.sum((s[0:3] - jnp.asarray(params.goal, dtype=jnp.float32)) ** 2)
        a_star = jnp.asarray(self.a_star)
        effort = jnp.sum(((a - a_star) / a_star) ** 2)
        return jnp.exp(-params.alpha * dist2 - params.beta * effort)

    def violation(self, params: QuadrotorParams, s: jax.Array, e: jax.Array) -> jax.Array:
        return violation(s)

    def clip_action(self, params: QuadrotorParams, action: jax.Array) -> jax.Array:
        """Thrusts clipped to ``[0, f_max]`` of ``params`` (vmappable)."""
        return jnp.clip(action.astype(jnp.float32), 0.0, params.f_max)


__all__ = [
    "OBS_SCALE",
    "Quadrotor",
    "QuadrotorParams",
    "dynamics",
    "euler_rates",
    "moments",
    "rotation",
    "violation",
    "wrap_yaw",
]
