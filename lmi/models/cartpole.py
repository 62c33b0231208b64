"""Cart-pole linearised about upright (Florian 2007 / gym equations; shared DESIGN.md section 4).

State ``(x, x_dot, theta, theta_dot)``, input the horizontal force on the cart in newtons,
equilibrium ``s* = 0``, ``a* = 0``. With ``M = mc + mp`` and ``D = 4/3 M - mp`` the gym equations
linearise to ``x_ddot = -mp g / D theta + 4 / (3 D) u`` and
``theta_ddot = g M / (l D) theta - 1 / (l D) u``. Friction (cart 18, pole 0.0031 in the same
authors' code) is left out of the linear model: it is model mismatch the shrink absorbs.
"""

from __future__ import annotations

import numpy as np

from lmi.model import LinearModel, box_rows

CART_MASS = 0.94  # kg
POLE_MASS = 0.23  # kg
HALF_LENGTH = 0.32  # m, pole half-length l
GRAVITY = 9.8  # m/s^2
# Within the +-30 to +-50 N range of the same authors' code; the tightest, so the envelope's
# safe action never needs more than the actuator gives.
FORCE_LIMIT = 30.0  # N
DT = 0.02  # s, control period

X_LIMIT = 0.5  # m, safety constraint |x| <= 0.5
THETA_LIMIT = 0.785  # rad, safety constraint |theta| <= 0.785 (~45 deg)
# Loose conditioning bounds: the task does not constrain the velocities, but every coordinate
# must be bounded for the LMI to be well posed. At these values both rows are inactive (the
# envelope reaches 3.5 m/s and 7.6 rad/s, inside the shrunk 5.4 and 14.4): P and K agree to 1e-4
# with bounds 5x larger. At 3 m/s the x_dot row would be active and cut log det Q by 0.3.
X_DOT_LIMIT = 6.0  # m/s
THETA_DOT_LIMIT = 16.0  # rad/s
# Envelope tightened to 50% of the safety limits (|x| <= 0.25 m, |theta| <= 0.39 rad on the
# envelope). The margin is for sampling, not only mismatch: at 50 Hz one step of a +-30 N force
# moves the state far in envelope terms, so a blend that hands over fully only at e'Pe = 1 needs
# room beyond that boundary. Measured with uniformly random a_theta blended by ERA (64 episodes
# of 500 steps, T = 13 and T = 24): shrink 0.9 -> 64/64 episodes violate, 0.7 -> 14 and 29,
# 0.6 -> 0 and 9, 0.5 -> 0 and 0. The goal x_goal = 0.1 stays well inside.
SHRINK = 0.5


# The range a robust envelope is certified over (lmi.robust): masses +-25 % about the model's,
# and the viscous frictions from none to the values in the same authors' hardware code
# (cart 18 N s/m, pole 0.0031 N m s), which the envs_mjx task exposes as parameters.
UNCERTAIN = {
    "cart_mass": (0.7, 1.2),
    "pole_mass": (0.17, 0.29),
    "cart_friction": (0.0, 18.0),
    "pole_friction": (0.0, 0.0031),
}


def linearisation(
    cart_mass: float = CART_MASS,
    pole_mass: float = POLE_MASS,
    half_length: float = HALF_LENGTH,
    gravity: float = GRAVITY,
    cart_friction: float = 0.0,
    pole_friction: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``(A (4, 4), B (4, 1))`` of the cart-pole about upright, with the viscous frictions of
    ``envs_mjx.cartpole.dynamics`` (cart ``fc``, N s/m; pole ``fp``, N m s; 0 in the nominal
    model). With ``d = 4/3 M - mp``: ``x_ddot`` gains ``-4 fc / (3 d) x_dot + fp / (l d)
    theta_dot`` and ``theta_ddot`` gains ``fc / (l d) x_dot - M fp / (mp l^2 d) theta_dot``."""
    total = cart_mass + pole_mass
    d = 4.0 / 3.0 * total - pole_mass
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, 2] = -pole_mass * gravity / d
    A[3, 2] = gravity * total / (half_length * d)
    A[1, 1] = -4.0 * cart_friction / (3.0 * d)
    A[1, 3] = pole_friction / (half_length * d)
    A[3, 1] = cart_friction / (half_length * d)
    A[3, 3] = -total * pole_friction / (pole_mass * half_length**2 * d)
    B = np.array([[0.0], [4.0 / (3.0 * d)], [0.0], [-1.0 / (half_length * d)]])
    return A, B


def model() -> LinearModel:
    """The cart-pole :class:`LinearModel` (continuous time, dt = 0.02 s)."""
    A, B = linearisation()
    # Safety rows first (|x|, |theta|), then the loose velocity bounds.
    safety_rows, safety_rhs = box_rows(-np.array([X_LIMIT, THETA_LIMIT]), [X_LIMIT, THETA_LIMIT])
    bound_rows, bound_rhs = box_rows(
        -np.array([X_DOT_LIMIT, THETA_DOT_LIMIT]), [X_DOT_LIMIT, THETA_DOT_LIMIT]
    )
    embed_safety = np.zeros((4, 4))
    embed_safety[:, [0, 2]] = safety_rows
    embed_bound = np.zeros((4, 4))
    embed_bound[:, [1, 3]] = bound_rows
    action_rows, action_rhs = box_rows(np.array([-FORCE_LIMIT]), np.array([FORCE_LIMIT]))
    return LinearModel(
        name="cartpole",
        A=A,
        B=B,
        s_star=np.zeros(4),
        a_star=np.zeros(1),
        state_rows=np.concatenate([embed_safety, embed_bound]),
        state_rhs=np.concatenate([safety_rhs, bound_rhs]),
        action_rows=action_rows,
        action_rhs=action_rhs,
        dt=DT,
        state_names=("x", "x_dot", "theta", "theta_dot"),
        action_names=("force",),
        time="continuous",
        decay_rate=0.0,
        shrink=SHRINK,
        safety_rows_count=4,
        notes=(
            "Cart-pole (Florian 2007 / gym), mc=0.94 kg, mp=0.23 kg, l=0.32 m, g=9.8, friction "
            "not modelled. Safety |x| <= 0.5 m, |theta| <= 0.785 rad, tightened by shrink 0.5; "
            "loose bounds |x_dot| <= 6 m/s, |theta_dot| <= 16 rad/s; |force| <= 30 N."
        ),
    )
