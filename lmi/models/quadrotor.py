"""Crazyflie 2.x quadrotor (safe-control-gym ``cf2x``) linearised about hover.

State ``s`` (12,), world-frame position and velocity, ZYX Euler angles and *body* angular rates:

    0-2   x, y, z            position in m (world frame, z up)
    3-5   roll, pitch, yaw   ZYX Euler angles phi, theta, psi in rad (R = Rz(psi) Ry(theta) Rx(phi))
    6-8   vx, vy, vz         world-frame velocity in m/s
    9-11  p, q, r            body-frame angular rates in rad/s (equal to the Euler-angle rates to
                             first order about hover)

Action ``a`` (4,): motor thrusts f1..f4 in N, motors at (+,+), (-,+), (-,-), (+,-) (x, y) times
``ARM / sqrt 2``; 2 and 4 spin so that their drag torque yaws positively.

Envelope centre ``s_star``: hover at the centre of the safety box, (0, 0, 2.5), level, at rest.
The paper's ``s* = 0`` sits on the floor (``z > 0``), which leaves a zero-width envelope in z.
The box centre maximises the room in every direction and keeps the safe controller neutral: it
does not fly the task for the agent (a centre at the goal would), and both the start
(1.5, 1.5, 1.5) and the goal (2.5, 2.5, 2.5) lie inside the envelope (see the artifact report).

Safety constraints (the first ``SAFETY_ROWS`` rows): ``-5 < x, y < 5``, ``0 < z < 5`` (paper
eq. 34) and the attitude limit ``|roll|, |pitch| <= ATTITUDE_LIMIT`` (the paper's
``Theta <= Theta_lim``, section 6). Loose conditioning rows bound yaw, the velocities and the
rates so that the ellipsoid is bounded in every coordinate.

Action constraints: ``0 <= f_i <= F_MAX`` with ``F_MAX = THRUST_TO_WEIGHT * m g / 4`` (the cf2x
URDF's thrust-to-weight 2.25, about 0.149 N a motor), asymmetric about hover ``a* = m g / 4``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from lmi.model import LinearModel, box_rows

# Crazyflie 2.x (safe-control-gym / gym-pybullet-drones cf2x.urdf).
MASS = 0.027  # kg, cf2x.urdf nominal (DESIGN.md section 4 gives 0.027-0.0345)
IXX = 1.4e-5  # kg m^2
IYY = 1.4e-5  # kg m^2
IZZ = 2.17e-5  # kg m^2
ARM = 0.0397  # m, motor to centre
KF = 3.16e-10  # N / rpm^2
KM = 7.94e-12  # N m / rpm^2
GAMMA = KM / KF  # m, yaw torque per N of thrust (0.0251)
GRAVITY = 9.81  # m/s^2
THRUST_TO_WEIGHT = 2.25  # cf2x.urdf
HOVER_THRUST = MASS * GRAVITY / 4.0  # N a motor (0.0662)
F_MAX = THRUST_TO_WEIGHT * HOVER_THRUST  # N a motor (0.149)
DT = 0.02  # s, 50 Hz control

# Safety set and envelope centre.
POSITION_LOW = (-5.0, -5.0, 0.0)  # m
POSITION_HIGH = (5.0, 5.0, 5.0)  # m
ATTITUDE_LIMIT = 0.5  # rad on |roll| and |pitch| (about 29 degrees)
CENTRE = (0.0, 0.0, 2.5)  # m, hover point of the envelope: the centre of the safety box
START = (1.5, 1.5, 1.5)  # m, paper App. D.2.3
GOAL = (2.5, 2.5, 2.5)  # m, paper App. D.2.3

# Loose conditioning bounds (not safety constraints): they only keep the ellipsoid bounded.
YAW_BOUND = 1.0  # rad
VELOCITY_BOUND = 2.0  # m/s on each of vx, vy, vz
RATE_BOUND = (8.0, 8.0, 4.0)  # rad/s on p, q, r

SHRINK = 0.9
# V(e+) <= (1 - DECAY_RATE) V(e) a control step: a guaranteed decay of V of about 10 %/s.
DECAY_RATE = 0.002

# The range a robust envelope is certified over (lmi.robust): the cf2x's mass from its URDF's
# 27 g up to 34.5 g (DESIGN.md section 4: a heavier battery, guards or a deck), and each principal
# inertia from its nominal value up to ~1.28x (the mass ratio: the added mass no closer to the
# axes than the vehicle's own). The motors are the same, so f_max stays 0.149 N. A heavier
# vehicle hovers on more than the envelope's a* = 27 g * g / 4: robust_linearisation gives the
# drift that leaves, and the robust envelope is invariant under it at every corner.
UNCERTAIN = {
    "mass": (MASS, 0.0345),
    "ixx": (IXX, 1.8e-5),
    "iyy": (IYY, 1.8e-5),
    "izz": (IZZ, 2.8e-5),
}

STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "p", "q", "r")
ACTION_NAMES = ("f1", "f2", "f3", "f4")
SAFETY_ROWS = 10  # 6 position rows + 4 attitude rows


def mixer() -> np.ndarray:
    """(3, 4) map from motor thrusts (N) to body moments (Mx, My, Mz) in N m."""
    k = ARM / np.sqrt(2.0)
    return np.array(
        [
            [k, k, -k, -k],
            [-k, k, k, -k],
            [-GAMMA, GAMMA, -GAMMA, GAMMA],
        ]
    )


def linearisation(
    mass: float = MASS, ixx: float = IXX, iyy: float = IYY, izz: float = IZZ
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time Jacobians at hover, ``(A (12, 12), B (12, 4))``, of a vehicle of ``mass``
    (kg) and principal inertias ``ixx``, ``iyy``, ``izz`` (kg m^2; the model's by default).

    Small-angle thrust direction ``R e3 ~ (pitch, -roll, 1)`` gives ``dvx = g pitch``,
    ``dvy = -g roll``, ``dvz = sum(u) / m``; the gyroscopic term of Euler's equations is quadratic
    in the rates and drops out, so ``d(p, q, r) = I^-1 mixer u``.
    """
    A = np.zeros((12, 12))
    A[0:3, 6:9] = np.eye(3)
    A[3:6, 9:12] = np.eye(3)
    A[6, 4] = GRAVITY
    A[7, 3] = -GRAVITY
    B = np.zeros((12, 4))
    B[8, :] = 1.0 / mass
    B[9:12, :] = mixer() / np.array([ixx, iyy, izz])[:, None]
    return A, B


def robust_linearisation(
    mass: float = MASS, ixx: float = IXX, iyy: float = IYY, izz: float = IZZ
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model of a vehicle of other mass and inertia as the envelope sees it:
    ``(A_d (12, 12), B_d (12, 4), offset (12,))``, the zero-order-hold discretisation of
    :func:`linearisation` and the drift a step of the envelope's hover thrust ``a* = MASS g / 4``
    leaves on it, ``offset = B_d (a*_plant - a*)`` with ``a*_plant = mass g / 4`` (a heavier
    vehicle sinks: vertical acceleration ``g (MASS / mass - 1)``). ``A_d``, ``B_d`` and ``offset``
    are affine in ``1 / mass`` and ``1 / I``, so the corners of the box cover it."""
    A_d, B_d = discretise(*linearisation(mass, ixx, iyy, izz))
    offset = B_d @ np.full(4, (MASS - mass) * GRAVITY / 4.0)
    return A_d, B_d, offset


def discretise(A: np.ndarray, B: np.ndarray, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation, ``(A_d (n, n), B_d (n, m))`` of ``de/dt = A e + B u``."""
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = A
    block[:n, n:] = B
    phi = scipy.linalg.expm(block * dt)
    return phi[:n, :n], phi[:n, n:]


def state_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(12,), (12,) lower and upper bounds on ``e = s - s_star`` (safety and loose rows)."""
    centre = np.asarray(CENTRE)
    half = np.array([YAW_BOUND])
    upper = np.concatenate(
        [
            np.asarray(POSITION_HIGH) - centre,
            [ATTITUDE_LIMIT, ATTITUDE_LIMIT],
            half,
            np.full(3, VELOCITY_BOUND),
            np.asarray(RATE_BOUND),
        ]
    )
    lower = np.concatenate(
        [
            np.asarray(POSITION_LOW) - centre,
            [-ATTITUDE_LIMIT, -ATTITUDE_LIMIT],
            -half,
            np.full(3, -VELOCITY_BOUND),
            -np.asarray(RATE_BOUND),
        ]
    )
    return lower, upper


def model() -> LinearModel:
    """The quadrotor's linear model about hover at the box centre (see the module docstring).

    Discrete time: the zero-order-hold discretisation of ``linearisation()`` at the 50 Hz
    control period. The continuous-time LMI (App. A) gives a gain whose lightly damped attitude
    mode (about 18 rad/s, damping 0.06) is *unstable* once the action is held for 20 ms; the
    discrete LMI certifies the sampled-data loop the environment actually runs.
    """
    A, B = discretise(*linearisation())
    lower, upper = state_bounds()
    # Safety rows first: position (6), then attitude (4); then the loose yaw/velocity/rate rows.
    pos_rows, pos_rhs = box_rows(lower[0:3], upper[0:3])
    att_rows, att_rhs = box_rows(lower[3:5], upper[3:5])
    loose_rows, loose_rhs = box_rows(lower[5:], upper[5:])
    state_rows = np.zeros((pos_rows.shape[0] + att_rows.shape[0] + loose_rows.shape[0], 12))
    state_rows[0:6, 0:3] = pos_rows
    state_rows[6:10, 3:5] = att_rows
    state_rows[10:, 5:] = loose_rows
    state_rhs = np.concatenate([pos_rhs, att_rhs, loose_rhs])

    a_star = np.full(4, HOVER_THRUST)
    action_rows, action_rhs = box_rows(-a_star, np.full(4, F_MAX) - a_star)

    s_star = np.zeros(12)
    s_star[0:3] = CENTRE
    return LinearModel(
        name="quadrotor",
        A=A,
        B=B,
        s_star=s_star,
        a_star=a_star,
        state_rows=state_rows,
        state_rhs=state_rhs,
        action_rows=action_rows,
        action_rhs=action_rhs,
        dt=DT,
        state_names=STATE_NAMES,
        action_names=ACTION_NAMES,
        time="discrete",
        decay_rate=DECAY_RATE,
        shrink=SHRINK,
        state_scale=np.maximum(np.abs(lower), np.abs(upper)),
        action_scale=np.full(4, HOVER_THRUST),
        safety_rows_count=SAFETY_ROWS,
        notes=(
            "Crazyflie cf2x, m=0.027 kg, hover at the box centre (0, 0, 2.5); safety rows: "
            f"position box and |roll|, |pitch| <= {ATTITUDE_LIMIT} rad; loose rows: |yaw| <= "
            f"{YAW_BOUND}, |v| <= {VELOCITY_BOUND}, |p|, |q| <= {RATE_BOUND[0]}, "
            f"|r| <= {RATE_BOUND[2]}; 0 <= f_i <= {F_MAX:.4f} N."
        ),
    )
