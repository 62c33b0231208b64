"""Blood-glucose regulation (App. D.2.2): the Bergman minimal model with a meal disturbance.

State ``s = (G, X, I)`` (mg/dL, 1/min, uU/mL) plus the clock ``t`` (minutes); ``pipeline_state``
is ``(G, X, I, t)``. One control step is 10 minutes of zero-order-held insulin rate
``a`` in uU/mL/min, clipped to ``[0, insulin_max]``, integrated with RK4 substeps.

Observation (6,), each entry divided by a fixed constant so that it is O(1) (``OBS_SCALE``):
``(G/100, dG/10, (t - meal_time)/1000, (G - 138)/100, X/0.01, (I - 7)/10)`` where
``dG = G_t - G_{t-1}`` (0 at reset) and the last three are the envelope coordinates
``e = s - s*``; the raw ``e`` is ``safety_state``.

Reward: ``-reward_scale * magni_risk(G)`` with the Magni risk of Fox et al. (2020),
``risk = 10 (3.35506 (ln(G)^0.8353 - 3.7932))^2`` (zero at G ~ 138.9), and
``-violation_penalty = -1e3`` on the step that leaves ``10 <= G <= 1000`` (App. D.2.2).
DESIGN.md writes the constant as 3.5506; the paper and Fox et al.'s code use 3.35506.
``reward_scale = 0.1`` removes Fox's factor 10, which leaves the paper's per-step magnitude
(0 to ~36 over the safe range) so that SAC's entropy coefficient 0.2 (Table 2) is not swamped.

Initial state: the fasting state ``(138 + U(-init_glucose_noise, init_glucose_noise), 0, 7)``
at ``t = 0``; the meal arrives at ``meal_time`` (default 0, i.e. the episode starts at
ingestion).
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.ode_task import OdeTask
from lmi.models import glucose as glucose_model

OBS_SCALE = np.array([100.0, 10.0, 1000.0, 100.0, 0.01, 10.0], dtype=np.float32)
"""Divisors of the observation entries (G, dG, t, e_G, X, e_I)."""

MAGNI_C0, MAGNI_C1, MAGNI_C2 = 3.35506, 0.8353, 3.7932


@struct.dataclass
class GlucoseParams:
    """Physical constants, meal, limits and reward of the glucose task (all vmappable but the
    two static fields ``episode_length`` and ``substeps``).

    Attributes:
      g_basal, i_basal: fasting glucose Gb (mg/dL) and basal insulin Ib (uU/mL) of the plant.
      n, p1, p2, p3: Bergman model rates (1/min; p3 in mL/(uU min^2)).
      meal_size: peak meal glucose rate ``D`` in mg/dL/min at ``meal_time``.
      meal_decay: 1/min, ``D(t) = meal_size exp(-meal_decay (t - meal_time))`` for t >= meal_time.
      meal_time: minutes after the episode start.
      insulin_max: upper insulin-rate limit in uU/mL/min (the lower one is 0).
      control_period: minutes per control step.
      init_glucose_noise: half-width in mg/dL of the uniform noise on the initial G.
      reward_scale: multiplies ``-magni_risk(G)``.
      violation_penalty: reward ``-violation_penalty`` on the step that breaks 10 <= G <= 1000.
      episode_length: steps per episode (200 x 10 min, Table 2).
      substeps: RK4 steps per control step.
    """

    g_basal: float = glucose_model.G_BASAL
    i_basal: float = glucose_model.I_BASAL
    n: float = glucose_model.N_DECAY
    p1: float = glucose_model.P1
    p2: float = glucose_model.P2
    p3: float = glucose_model.P3
    meal_size: float = 4.0
    meal_decay: float = 0.01
    meal_time: float = 0.0
    insulin_max: float = glucose_model.INSULIN_MAX
    control_period: float = glucose_model.CONTROL_PERIOD
    init_glucose_noise: float = 10.0
    reward_scale: float = 0.1
    violation_penalty: float = 1000.0
    episode_length: int = struct.field(pytree_node=False, default=200)
    substeps: int = struct.field(pytree_node=False, default=20)


def meal(params: GlucoseParams, t: jax.Array) -> jax.Array:
    """Meal glucose appearance rate D(t) in mg/dL/min; t: () minutes."""
    since = t - params.meal_time
    return jnp.where(
        since >= 0.0, params.meal_size * jnp.exp(-params.meal_decay * jnp.maximum(since, 0.0)), 0.0
    )


def dynamics(params: GlucoseParams, s: jax.Array, a: jax.Array, t: jax.Array) -> jax.Array:
    """ds/dt (3,) of the Bergman minimal model. s: (3,) (G, X, I); a: (1,) insulin rate; t: ()."""
    g, x, i = s[0], s[1], s[2]
    dg = -params.p1 * (g - params.g_basal) - g * x + meal(params, t)
    dx = -params.p2 * x + params.p3 * (i - params.i_basal)
    di = -params.n * (i - params.i_basal) + a[0]
    return jnp.stack([dg, dx, di])


def magni_risk(g: jax.Array) -> jax.Array:
    """Magni risk of glucose g (mg/dL, any shape), Fox et al. 2020; 0 near 138.9."""
    g = jnp.maximum(g, 1.0)  # ln(G)^c1 needs G > 1; only reached past a violation
    return 10.0 * (MAGNI_C0 * (jnp.log(g) ** MAGNI_C1 - MAGNI_C2)) ** 2


class Glucose(OdeTask):
    """Blood-glucose regulation with insulin (App. D.2.2). obs (6,), action (1,), e (3,).

    The pipeline state is (G, X, I, t): the model's state with the time since the episode
    start appended (the meal term depends on it)."""

    name: ClassVar[str] = "glucose"
    params_type: ClassVar[type] = GlucoseParams
    model_name: ClassVar[str] = "glucose"
    uncertain_fields: ClassVar[dict[str, str]] = {"n_decay": "n"}
    time_unit: ClassVar[str] = "min"
    state_units: ClassVar[tuple[str, ...]] = ("mg/dL", "1/min", "uU/mL")
    action_units: ClassVar[tuple[str, ...]] = ("uU/mL/min",)

    def __init__(self, params: GlucoseParams | None = None) -> None:
        super().__init__(GlucoseParams() if params is None else params)

    @property
    def action_low(self) -> np.ndarray:
        return np.zeros((1,), np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.full((1,), self.params.insulin_max, np.float32)

    def initial_state(self, params: GlucoseParams, rng: jax.Array) -> jax.Array:
        """Fasting state with uniform noise on G at t = 0."""
        noise = jax.random.uniform(rng, (), minval=-1.0, maxval=1.0) * params.init_glucose_noise
        return jnp.stack(
            [params.g_basal + noise, jnp.zeros(()), jnp.asarray(params.i_basal), jnp.zeros(())]
        ).astype(jnp.float32)

    def dynamics(self, params: GlucoseParams, z: jax.Array, a: jax.Array) -> jax.Array:
        """d/dt of (G, X, I, t) (4,): the minimal model and the clock."""
        return jnp.concatenate([dynamics(params, z[:3], a, z[3]), jnp.ones((1,))])

    def observe(
        self, params: GlucoseParams, ps: jax.Array, previous: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """The scaled (G, dG, t - meal_time, e) (6,) and e (3,); dG is 0 at reset."""
        e = ps[:3] - self.s_star
        dg = ps[0] - previous[0]
        raw = jnp.concatenate([jnp.stack([ps[0], dg, ps[3] - params.meal_time]), e])
        return raw / OBS_SCALE, e

    def reward(
        self, params: GlucoseParams, ps: jax.Array, a: jax.Array, violated: jax.Array
    ) -> jax.Array:
        """``-reward_scale * Magni risk``, or ``-violation_penalty`` on a violation."""
        return jnp.where(
            violated > 0.5, -params.violation_penalty, -params.reward_scale * magni_risk(ps[0])
        )

    def clip_action(self, params: GlucoseParams, action: jax.Array) -> jax.Array:
        """The insulin rate clipped to ``[0, insulin_max]`` of ``params`` (vmappable)."""
        return jnp.clip(action, 0.0, params.insulin_max)
