"""Quadruped body under the low-level controller, as a double integrator with desired
accelerations as inputs (paper App. D.2.4; controller in ``envs_mjx.quadruped_control``).

The action is a desired body acceleration that the controller adds to a PD tracking of the
nominal motion (height ``Z_STAR``, forward speed ``VX_STAR``, level body), so ``a* = 0``.
Envelope state ``e`` (9,), deviations from ``s*`` in the heading frame (world rotated by yaw):

    0     z - Z_STAR          trunk height (world z), m
    1-2   roll, pitch         ZYX Euler angles, rad
    3-5   vx - VX_STAR, vy, vz  heading-frame velocity, m/s
    6-8   wx, wy, wz          body angular rates, rad/s

Horizontal position and yaw are not envelope coordinates: the task walks several metres and
turns, and no safety constraint depends on them.

Model: ``dz = vz``, ``d(roll, pitch) = (wx, wy)``, ``dv = u_lin + pd_lin(e)``,
``dw = u_ang + pd_ang(e)`` with the controller's PD gains folded into ``A`` (a double
integrator closed by the controller's reference tracking), zero-order-hold discretised at the
policy period ``DT``: the policy acts at 50 Hz and its action is held for ``ACTION_REPEAT``
steps of the 200 Hz low-level controller (``CONTROL_DT``), whose PD tracking the model folds in.

Safety rows (the first ``SAFETY_ROWS``): ``Z_MIN <= z <= Z_MAX`` (the paper's 0.16 and 0.8 m;
this robot's nominal height equals the paper's 0.24 m, so no scaling) and the forward-velocity
bounds ``X_DOT_MIN <= vx <= X_DOT_MAX``: walking backwards a little is allowed, the upper bound
is well inside what the 0.4 s trot can track (0.15 m foothold limit). Loose rows bound the
attitude, the other velocities and the rates so that the ellipsoid is bounded.
"""

from __future__ import annotations

import numpy as np

from lmi.model import LinearModel, box_rows
from lmi.models.quadrotor import discretise

Z_STAR = 0.24  # m
VX_STAR = 0.26  # m/s
Z_MIN = 0.16  # m
Z_MAX = 0.8  # m
X_DOT_MIN = -0.1  # m/s
X_DOT_MAX = 0.6  # m/s
CONTROL_DT = 0.005  # s, the low-level controller's period (the paper's 200 Hz loop)
ACTION_REPEAT = 4  # controller steps per policy action (ours: see docs/tasks/quadruped.md)
DT = CONTROL_DT * ACTION_REPEAT  # s, the policy period (50 Hz) the model is discretised at

# The controller's reference-tracking gains (kept equal to envs_mjx.quadruped_control).
KV_X = 10.0
KV_Y = 4.0
KP_Z = 100.0
KD_Z = 20.0
KP_RP = 100.0
KD_RP = 20.0
KD_YAW = 10.0

# Loose conditioning bounds (not safety constraints).
ATTITUDE_BOUND = 0.3  # rad on roll, pitch
VY_BOUND = 0.3  # m/s
VZ_BOUND = 0.5  # m/s
RATE_BOUND = (1.5, 1.5, 1.0)  # rad/s
# Action limits: desired linear (m/s^2) and angular (rad/s^2) accelerations.
ACC_LIMIT = (2.0, 2.0, 3.0, 10.0, 10.0, 10.0)

SHRINK = 0.9
DECAY_RATE = 0.004  # per 20-ms policy step: V decays by about 18 %/s
SAFETY_ROWS = 4
STATE_NAMES = ("z", "roll", "pitch", "vx", "vy", "vz", "wx", "wy", "wz")
ACTION_NAMES = ("ax", "ay", "az", "alpha_x", "alpha_y", "alpha_z")


def continuous() -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time ``(A (9, 9), B (9, 6))`` of the controller-closed double integrator."""
    A = np.zeros((9, 9))
    A[0, 5] = 1.0
    A[1, 6] = 1.0
    A[2, 7] = 1.0
    A[3, 3] = -KV_X
    A[4, 4] = -KV_Y
    A[5, 0], A[5, 5] = -KP_Z, -KD_Z
    A[6, 1], A[6, 6] = -KP_RP, -KD_RP
    A[7, 2], A[7, 7] = -KP_RP, -KD_RP
    A[8, 8] = -KD_YAW
    B = np.zeros((9, 6))
    B[3:9, :] = np.eye(6)
    return A, B


def state_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(9,), (9,) lower and upper bounds on ``e`` (safety rows on z and vx, loose elsewhere)."""
    upper = np.array(
        [
            Z_MAX - Z_STAR,
            ATTITUDE_BOUND,
            ATTITUDE_BOUND,
            X_DOT_MAX - VX_STAR,
            VY_BOUND,
            VZ_BOUND,
            *RATE_BOUND,
        ]
    )
    lower = -upper.copy()
    lower[0] = Z_MIN - Z_STAR
    lower[3] = X_DOT_MIN - VX_STAR
    return lower, upper


def model() -> LinearModel:
    """The quadruped's linear model about walking at ``(Z_STAR, VX_STAR)``."""
    A, B = discretise(*continuous(), dt=DT)
    lower, upper = state_bounds()
    safety = [0, 3]
    loose = [1, 2, 4, 5, 6, 7, 8]
    s_rows, s_rhs = box_rows(lower[safety], upper[safety])
    l_rows, l_rhs = box_rows(lower[loose], upper[loose])
    state_rows = np.zeros((s_rows.shape[0] + l_rows.shape[0], 9))
    state_rows[: s_rows.shape[0], safety] = s_rows
    state_rows[s_rows.shape[0] :, loose] = l_rows
    state_rhs = np.concatenate([s_rhs, l_rhs])
    limit = np.asarray(ACC_LIMIT)
    action_rows, action_rhs = box_rows(-limit, limit)
    s_star = np.zeros(9)
    s_star[0] = Z_STAR
    s_star[3] = VX_STAR
    return LinearModel(
        name="quadruped",
        A=A,
        B=B,
        s_star=s_star,
        a_star=np.zeros(6),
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
        action_scale=limit,
        safety_rows_count=SAFETY_ROWS,
        notes=(
            f"quadruped body (12.6 kg A1-class) under the trot controller; safety rows "
            f"{Z_MIN} <= z <= {Z_MAX} m, {X_DOT_MIN} <= vx <= {X_DOT_MAX} m/s; s* = (z "
            f"{Z_STAR}, vx {VX_STAR}); a* = 0; |a| <= {ACC_LIMIT}."
        ),
    )
