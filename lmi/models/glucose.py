"""Blood-glucose regulation: the Bergman minimal model (App. D.2.2, as in RL-AR, Tian et al. 2024).

Nonlinear plant (time in minutes, G in mg/dL, X in 1/min, I in uU/mL, insulin rate a in uU/mL/min)::

    dG/dt = -p1 (G - Gb) - G X + D(t)
    dX/dt = -p2 X + p3 (I - Ib)
    dI/dt = -n (I - Ib) + a

with the meal disturbance ``D(t) = meal_size * exp(-meal_decay (t - meal_time))`` for
``t >= meal_time`` (``envs_mjx.glucose``). Linearised about the fasting state
``s* = (Gb, 0, Ib) = (138, 0, 7)`` with ``D = 0`` (the meal is a disturbance the envelope must
absorb) and ``p1 = 0``::

    A = [[0, -Gb, 0], [0, -p2, p3], [0, 0, -n]],   B = [0, 0, 1]'

Choices where the paper is silent:

- Basal insulin: at ``s*`` the equilibrium input is ``a* = 0`` while insulin is bounded below
  by 0, so the one-sided action set ``0 <= a <= INSULIN_MAX`` cannot be written as rows with
  positive right-hand sides around ``a*``. A positive basal operating point does not exist either
  (with ``p1 = 0`` any ``X* != 0`` drives G). So the LMI gets the magnitude bound
  ``|u| <= INSULIN_MAX`` and the environment clips ``a`` to ``[0, INSULIN_MAX]`` at run time.
  The clipping only bites when ``K e < 0`` (too little glucose / too much insulin action), where
  the plant can still only lower G through X, which then decays with ``p2``; the closed-loop
  tests check that no start inside the envelope ever reaches ``G < 10``.
- ``INSULIN_MAX = 20`` uU/mL/min: about 4x the steady rate that balances the peak default meal
  (``X = D/G ~ 0.02`` needs ``I - Ib ~ 19``, i.e. ``a ~ 5.3``).
- Loose conditioning rows (DESIGN.md section 4): ``|X| <= 0.05`` 1/min and ``|I - Ib| <= 100``
  uU/mL; the safety rows ``10 <= G <= 1000`` are the first two rows. Only the lower one binds
  (the ellipsoid is symmetric about ``s*``), so the envelope reaches ``|G - 138| <= 128 shrink``.
- Time unit is the minute: ``A`` is per minute and ``dt = 10`` (minutes, not seconds).
"""

from __future__ import annotations

import numpy as np

from lmi.model import LinearModel, box_rows

G_BASAL = 138.0  # mg/dL, fasting glucose Gb (= G*)
I_BASAL = 7.0  # uU/mL, basal plasma insulin Ib (= I*)
N_DECAY = 0.2814  # 1/min, insulin clearance n
P1 = 0.0  # 1/min, glucose effectiveness p1
P2 = 0.0142  # 1/min, decay of the remote insulin action X
P3 = 15e-6  # mL/(uU min^2), gain of insulin on X
G_MIN = 10.0  # mg/dL, safety set lower bound (App. D.2.2)
G_MAX = 1000.0  # mg/dL, safety set upper bound
INSULIN_MAX = 20.0  # uU/mL/min, upper insulin-rate limit (lower limit is 0)
X_LOOSE = 0.05  # 1/min, loose conditioning bound on |X|
I_LOOSE = 100.0  # uU/mL, loose conditioning bound on |I - Ib|
CONTROL_PERIOD = 10.0  # minutes
SHRINK = 0.9  # 1.0 already never violates but came within 0.4 mg/dL of G = 10 (see tests)


# The range a robust envelope is certified over (lmi.robust): the patient parameters p2, p3 and
# n at +-25 % of the one patient the paper and RL-AR use. Our choice: no population data ships
# here. A is affine in them, so the corners cover the whole box.
UNCERTAIN = {
    "p2": (0.75 * P2, 1.25 * P2),
    "p3": (0.75 * P3, 1.25 * P3),
    "n_decay": (0.75 * N_DECAY, 1.25 * N_DECAY),
}


def linearisation(
    p2: float = P2, p3: float = P3, n_decay: float = N_DECAY
) -> tuple[np.ndarray, np.ndarray]:
    """``(A (3, 3), B (3, 1))`` of the minimal model about the fasting state (``p1 = 0``)."""
    a = np.array(
        [
            [-P1, -G_BASAL, 0.0],
            [0.0, -p2, p3],
            [0.0, 0.0, -n_decay],
        ]
    )
    return a, np.array([[0.0], [0.0], [1.0]])


def model() -> LinearModel:
    """The glucose linear model: n = 3 (G, X, I), m = 1 (insulin rate)."""
    a, b = linearisation()
    safety_rows, safety_rhs = box_rows(
        np.array([G_MIN - G_BASAL]), np.array([G_MAX - G_BASAL])
    )  # e_G <= 862, -e_G <= 128
    loose_rows, loose_rhs = box_rows(np.array([-X_LOOSE, -I_LOOSE]), np.array([X_LOOSE, I_LOOSE]))
    state_rows = np.concatenate(
        [np.pad(safety_rows, ((0, 0), (0, 2))), np.pad(loose_rows, ((0, 0), (1, 0)))]
    )
    state_rhs = np.concatenate([safety_rhs, loose_rhs])
    action_rows, action_rhs = box_rows(np.array([-INSULIN_MAX]), np.array([INSULIN_MAX]))
    return LinearModel(
        name="glucose",
        A=a,
        B=b,
        s_star=np.array([G_BASAL, 0.0, I_BASAL]),
        a_star=np.array([0.0]),
        state_rows=state_rows,
        state_rhs=state_rhs,
        action_rows=action_rows,
        action_rhs=action_rhs,
        dt=CONTROL_PERIOD,
        state_names=("G", "X", "I"),
        action_names=("insulin",),
        shrink=SHRINK,
        state_scale=np.array([G_BASAL - G_MIN, X_LOOSE, I_LOOSE]),
        action_scale=np.array([INSULIN_MAX]),
        safety_rows_count=2,
        notes=(
            "Bergman minimal model linearised at the fasting state (138, 0, 7), meal as "
            "disturbance; time in minutes. |u| <= 20 in the LMI, a clipped to [0, 20] at run "
            "time (a* = 0 sits on the lower insulin bound)."
        ),
    )
