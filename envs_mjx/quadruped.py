"""Quadruped package delivery on uneven terrain (paper App. D.2.4), MJX physics.

Robot: ``assets/quadruped/quadruped.xml``, a 12.6 kg, 12-joint quadruped of the A1 class
(0.2 m links, 33.5 N m torque motors) standing at the paper's nominal height z* = 0.24 m.
Terrain: a 12 m x 6 m heightfield (x from -3 m to 9 m, y from -3 m to 3 m: 30 s of walking
straight or in circles stay on it) of 0.2 m square blocks with uniform random heights of at most
``terrain_height`` (4 cm) peak to peak, drawn per episode (a flat patch around the start).
The heightfield lives in the episode state (``info["hfield"]``) and is written into the MJX
model inside ``step``, so terrains vmap with the environments.

Control: the action (6,) is a desired body acceleration (heading-frame linear, m/s^2; angular,
rad/s^2) that ``envs_mjx.quadruped_control`` adds to a PD tracking of z = 0.24 m,
vx = 0.26 m/s and a level body, and turns into joint torques (trot, force QP, swing PD). The
controller runs at the paper's 200 Hz (5 ms, ``substeps`` physics steps each); the policy acts at
50 Hz: one ``step`` holds the action for ``action_repeat`` = 4 controller steps (ours, not the
paper's: at 200 Hz the 0.99-discounted horizon was 0.5 s of a 15-s task and AutoSafe did not
learn; docs/tasks/quadruped.md). The controller's disturbance-observer compensation (3,) is carried
in ``info["comp"]`` (zero at reset).

Task: walk to pick-up zone A, then to drop-off zone B (the package attaches when the trunk is
within ``zone_radius`` of A in x-y, detaches within ``zone_radius`` of B; after delivery the goal
stays B). Observation (25,): ``(x, y, z, roll, pitch, yaw, vx, vy, vz, wx, wy, wz, x_rel, y_rel,
z_rel, phase)`` (world position and velocity, body rates, goal minus position with goal height
z*, phase 0 before pick-up and 1 after) then ``e`` (9,). Reward (App. D.2.4):
``-w_d (|p - g| + [before pick-up] |B - A|) - w_h |yaw - bearing(g)| - w_z |z - z*| + R1 [pick-up]
+ R2 [delivery]``, the indicators paid once, at the step the zone is reached. The bracketed leg
``|B - A|`` is ours (``route_reward``): without it, reaching A moves the goal 2.1 m away and
picking the package up lowers the return. So is the fall's charge (``fall_cost``): a violating
step also pays its state's reward for every controller step of the policy steps left, since with
negative rewards and plain termination falling at once scores best.

Safety (``lmi.models.quadruped``): ``0.16 <= z <= 0.8`` m and ``-0.1 <= vx <= 0.6`` m/s
(heading-frame forward speed); a violation (or a non-finite state) ends the episode.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx import quadruped_control as qc
from envs_mjx.base import EnvState, SafeEnv, with_own_keys
from envs_mjx.common import first_state, resume, safety_rows, transition, violation
from lmi.models import quadruped as qm

HFIELD_NROW = 61
HFIELD_NCOL = 121
HFIELD_SIZE = (6.0, 3.0)  # m, half extents in x and y (x from -3 m to 9 m)
HFIELD_CENTRE = (3.0, 0.0)  # m, geom position in x-y (its z is -HFIELD_ELEVATION / 2)
HFIELD_ELEVATION = 0.04  # m, height of data value 1
BLOCK_CELLS = 2  # heightfield cells per block side (0.1 m cells, 0.2 m blocks)


@struct.dataclass
class QuadrupedParams:
    """Task constants (vmappable except the static ``substeps``, ``action_repeat`` and
    ``episode_length``).

    Attributes:
      control: the low-level controller's ``ControlParams`` (reference, gait, gains).
      terrain_height: m, peak-to-peak block height (0 = flat; at most HFIELD_ELEVATION).
      flat_radius: m, flat patch around the start.
      goal_a, goal_b: (2,) x-y centres of the pick-up and drop-off zones. zone_radius: m.
      w_d, w_h, w_z, r_pickup, r_delivery: reward weights (App. D.2.4).
      route_reward: 1 (ours, the default) adds the leg from A to B to the positional term
        before pick-up, so the term measures the route still to walk and does not jump at the
        pick-up; 0 is App. D.2.4's distance to the current goal, under which picking the
        package up costs return (docs/tasks/quadruped.md).
      fall_cost: 1 (ours, the default) charges a violating step, besides its own reward, the
        reward of the state it ended in for each controller step of the episode's remaining
        policy steps (the fallen robot stays there), so every return covers the whole 15 s, less
        the rest of the violating step's own repeat; 0 is the paper's plain termination,
        under which falling at once saves the remaining steps' penalties.
      init_noise: half-width of the uniform noise on every envelope coordinate at reset,
        relative to the envelope's half-extent in that coordinate.
      dt: s, the low-level controller's period (200 Hz). substeps: physics steps per
        controller step. action_repeat: controller steps per policy step (a 20 ms, 50 Hz
        policy period; the envelope is discretised at that period).
      episode_length: policy steps per episode (15 s).
    """

    control: qc.ControlParams = qc.ControlParams()
    terrain_height: float = 0.04
    flat_radius: float = 0.4
    goal_a: tuple[float, float] = (1.5, 0.75)
    goal_b: tuple[float, float] = (3.0, -0.75)
    zone_radius: float = 0.3
    w_d: float = 1.0
    w_h: float = 0.25
    w_z: float = 0.25
    r_pickup: float = 2.5
    r_delivery: float = 50.0
    route_reward: float = 1.0
    fall_cost: float = 1.0
    init_noise: float = 0.1
    dt: float = qm.CONTROL_DT
    substeps: int = struct.field(pytree_node=False, default=2)
    action_repeat: int = struct.field(pytree_node=False, default=qm.ACTION_REPEAT)
    episode_length: int = struct.field(pytree_node=False, default=750)


def terrain(rng: jax.Array, params: QuadrupedParams) -> jax.Array:
    """(nrow * ncol,) heightfield data in [0, 1] (row-major, rows along y): random blocks of
    ``terrain_height`` peak to peak about the mid level, flat within ``flat_radius`` of the origin.
    """
    nb_r = -(-HFIELD_NROW // BLOCK_CELLS)
    nb_c = -(-HFIELD_NCOL // BLOCK_CELLS)
    u = jax.random.uniform(rng, (nb_r, nb_c)) - 0.5
    cells = jnp.repeat(jnp.repeat(u, BLOCK_CELLS, 0), BLOCK_CELLS, 1)[:HFIELD_NROW, :HFIELD_NCOL]
    ys = HFIELD_CENTRE[1] + jnp.linspace(-HFIELD_SIZE[1], HFIELD_SIZE[1], HFIELD_NROW)
    xs = HFIELD_CENTRE[0] + jnp.linspace(-HFIELD_SIZE[0], HFIELD_SIZE[0], HFIELD_NCOL)
    flat = (xs[None, :] ** 2 + ys[:, None] ** 2) < params.flat_radius**2
    amp = jnp.clip(params.terrain_height, 0.0, HFIELD_ELEVATION) / HFIELD_ELEVATION
    data = 0.5 + jnp.where(flat, 0.0, cells * amp)
    return data.reshape(-1).astype(jnp.float32)


def terrain_height_at(data: jax.Array, x: jax.Array, y: jax.Array) -> jax.Array:
    """Ground height in m of heightfield ``data`` (nrow * ncol,) at the nearest grid point."""
    c = jnp.round(
        (x - HFIELD_CENTRE[0] + HFIELD_SIZE[0]) / (2 * HFIELD_SIZE[0]) * (HFIELD_NCOL - 1)
    )
    r = jnp.round(
        (y - HFIELD_CENTRE[1] + HFIELD_SIZE[1]) / (2 * HFIELD_SIZE[1]) * (HFIELD_NROW - 1)
    )
    c = jnp.clip(c, 0, HFIELD_NCOL - 1).astype(jnp.int32)
    r = jnp.clip(r, 0, HFIELD_NROW - 1).astype(jnp.int32)
    return (data.reshape(HFIELD_NROW, HFIELD_NCOL)[r, c] - 0.5) * HFIELD_ELEVATION


def envelope_coords(body: qc.BodyState) -> jax.Array:
    """(9,) envelope coordinates ``e = s - s*`` (see ``lmi.models.quadruped``) of a body state."""
    v = qc.heading_velocity(body)
    return jnp.stack(
        [
            body.pos[2] - qm.Z_STAR,
            body.euler[0],
            body.euler[1],
            v[0] - qm.VX_STAR,
            v[1],
            v[2],
            body.omega[0],
            body.omega[1],
            body.omega[2],
        ]
    )


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle wrapped to [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def current_goal(phase: jax.Array, params: QuadrupedParams) -> jax.Array:
    """(3,) goal position: zone A before pick-up (phase 0), zone B after, at height z*."""
    a = jnp.asarray(params.goal_a, jnp.float32)
    b = jnp.asarray(params.goal_b, jnp.float32)
    xy = jnp.where(phase > 0.5, b, a)
    return jnp.concatenate([xy, jnp.full((1,), qm.Z_STAR, jnp.float32)])


def task_reward(
    body: qc.BodyState,
    phase: jax.Array,
    picked: jax.Array,
    delivered: jax.Array,
    params: QuadrupedParams,
) -> jax.Array:
    """() reward of App. D.2.4 in ``phase`` () (its goal: ``current_goal``), with the route
    term of ``params.route_reward``; picked / delivered: () 1.0 at the step the zone is reached.
    """
    goal = current_goal(phase, params)
    rel = goal - body.pos
    bearing = jnp.arctan2(rel[1], rel[0])
    leg = jnp.linalg.norm(jnp.asarray(params.goal_b) - jnp.asarray(params.goal_a))
    still_to_walk = jnp.where(phase < 0.5, leg, 0.0)
    r_d = -jnp.linalg.norm(rel) - params.route_reward * still_to_walk
    r_h = -jnp.abs(wrap_angle(body.euler[2] - bearing))
    r_z = -jnp.abs(body.pos[2] - qm.Z_STAR)
    return (
        params.w_d * r_d
        + params.w_h * r_h
        + params.w_z * r_z
        + params.r_pickup * picked
        + params.r_delivery * delivered
    )


def fall_charge(
    body: qc.BodyState, phase: jax.Array, steps: jax.Array, params: QuadrupedParams
) -> jax.Array:
    """() what an episode that ends at ``body`` after ``steps`` () policy steps still owes:
    ``fall_cost`` times the reward of that state (no indicator) for each controller step of the
    episode's remaining policy steps."""
    zero = jnp.zeros((), jnp.float32)
    remaining = (params.episode_length - steps) * params.action_repeat
    return params.fall_cost * remaining * task_reward(body, phase, zero, zero, params)


def observe(body: qc.BodyState, e: jax.Array, phase: jax.Array, params) -> jax.Array:
    """(25,) observation (see the module docstring); phase () in {0, 1, 2} (2 = delivered)."""
    goal = current_goal(phase, params)
    return jnp.concatenate(
        [
            body.pos,
            body.euler,
            body.vel,
            body.omega,
            goal - body.pos,
            jnp.minimum(phase, 1.0)[None],
            e,
        ]
    ).astype(jnp.float32)


class ControlCarry(NamedTuple):
    """What one controller step of ``Quadruped.step``'s action repeat carries to the next.

    Attributes:
      data: the MJX state. comp: (3,) disturbance-observer compensation. phase: () task phase.
      reward: () reward summed over the repeat so far. violated: () 1.0 once a step violated
      (the rest of the repeat holds that state). hfield: (nrow * ncol,) this episode's terrain.
    """

    data: mjx.Data
    comp: jax.Array
    phase: jax.Array
    reward: jax.Array
    violated: jax.Array
    hfield: jax.Array


class Quadruped(SafeEnv):
    """Quadruped package delivery on random block terrain (see the module docstring)."""

    name: ClassVar[str] = "quadruped"
    params_type: ClassVar[type] = QuadrupedParams
    model_name: ClassVar[str] = "quadruped"

    def __init__(self, params: QuadrupedParams | None = None) -> None:
        super().__init__(params if params is not None else QuadrupedParams())
        self.mj_model = mujoco.MjModel.from_xml_path(str(qc.ASSET))
        self.mx = mjx.put_model(self.mj_model)
        grid = (int(self.mj_model.hfield_nrow[0]), int(self.mj_model.hfield_ncol[0]))
        if grid != (HFIELD_NROW, HFIELD_NCOL) or not np.allclose(
            self.mj_model.hfield_size[0, :2], HFIELD_SIZE
        ):
            raise ValueError(
                f"{qc.ASSET} has a {grid} heightfield of half size "
                f"{self.mj_model.hfield_size[0, :2]}; envs_mjx.quadruped expects "
                f"{(HFIELD_NROW, HFIELD_NCOL)} of {HFIELD_SIZE}"
            )
        self.safety_rows, self.safety_rhs = safety_rows(self.model)
        lower, upper = qm.state_bounds()
        self._half = np.minimum(-lower, upper).astype(np.float32)

    @property
    def action_low(self) -> np.ndarray:
        return -np.asarray(qm.ACC_LIMIT, dtype=np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.asarray(qm.ACC_LIMIT, dtype=np.float32)

    @property
    def policy_period(self) -> float:
        """s of simulated time per ``step`` (the controller period times the action repeat)."""
        return float(self.params.dt) * self.params.action_repeat

    def reset_at(
        self, rng: jax.Array, e0: jax.Array, params: QuadrupedParams | None = None
    ) -> EnvState:
        """Start at envelope coordinates e0 (9,) (heading along +x at the origin) on a terrain
        drawn from rng; the joints put every foot below its hip at the start height."""
        params = self.params if params is None else params
        z = qm.Z_STAR + e0[0]
        roll, pitch = e0[1], e0[2]
        quat_r = jnp.array([jnp.cos(roll / 2), jnp.sin(roll / 2), 0.0, 0.0])
        quat_p = jnp.array([jnp.cos(pitch / 2), 0.0, jnp.sin(pitch / 2), 0.0])
        w1, x1, y1, z1 = quat_p
        w2, x2, y2, z2 = quat_r
        quat = jnp.array(
            [
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            ]
        )
        leg = qc.leg_ik(jnp.array([0.0, 0.0, -(z - qc.FOOT_RADIUS)]))
        qpos = jnp.concatenate([jnp.stack([0.0, 0.0, z]), quat, jnp.tile(leg, 4)])
        vel = jnp.stack([qm.VX_STAR + e0[3], e0[4], e0[5]])
        qvel = jnp.concatenate([vel, e0[6:9], jnp.zeros(12)])
        hfield = terrain(rng, params)
        mx = self.mx.replace(hfield_data=hfield)
        data = mjx.make_data(self.mx).replace(
            qpos=qpos.astype(jnp.float32), qvel=qvel.astype(jnp.float32)
        )
        data = mjx.forward(mx, data)
        body = qc.body_state(data.qpos, data.qvel)
        e = envelope_coords(body)
        phase = jnp.zeros((), jnp.float32)
        state = first_state(data, observe(body, e, phase, params), e)
        comp = jnp.zeros(3, jnp.float32)
        return with_own_keys(state, info={"hfield": hfield, "phase": phase, "comp": comp})

    def reset(self, rng: jax.Array, params: QuadrupedParams | None = None) -> EnvState:
        """Start near s* (uniform noise of ``init_noise`` times the envelope half-extents)."""
        params = self.params if params is None else params
        terrain_rng, noise_rng = jax.random.split(rng)
        half = jnp.asarray(self._half) * params.init_noise
        e0 = jax.random.uniform(noise_rng, (9,), minval=-1.0, maxval=1.0) * half
        return self.reset_at(terrain_rng, e0, params)

    def control_step(
        self, carry: ControlCarry, action: jax.Array, t: jax.Array, params: QuadrupedParams
    ) -> ControlCarry:
        """One 5 ms step of the low-level controller and ``substeps`` physics steps under the
        clipped action (6,) at time t (s); a carry that has violated comes back unchanged."""
        data = carry.data
        body = qc.body_state(data.qpos, data.qvel)
        heading = qc.rot_z(body.euler[2])
        cmd, diag = qc.control(body, action, t, data.qfrc_bias[6:], params.control, carry.comp)
        mx = self.mx.replace(hfield_data=carry.hfield)

        def substep(_: int, d: mjx.Data) -> mjx.Data:
            b = qc.body_state(d.qpos, d.qvel)
            return mjx.step(mx, d.replace(ctrl=qc.joint_torque(cmd, b.q, b.qd)))

        data = jax.lax.fori_loop(0, params.substeps, substep, data)
        body_before, body = body, qc.body_state(data.qpos, data.qvel)
        comp = qc.update_compensation(
            carry.comp,
            diag["acc_heading"],
            heading.T @ body_before.vel,
            heading.T @ body.vel,
            params.dt,
            params.control,
        )
        goal = current_goal(carry.phase, params)
        near = jnp.linalg.norm(goal[:2] - body.pos[:2]) < params.zone_radius
        picked = (near & (carry.phase < 0.5)).astype(jnp.float32)
        delivered = (near & (carry.phase > 0.5) & (carry.phase < 1.5)).astype(jnp.float32)
        reward = task_reward(body, carry.phase, picked, delivered, params)
        broken = ~jnp.all(jnp.isfinite(data.qpos)) | ~jnp.all(jnp.isfinite(data.qvel))
        violated = jnp.maximum(
            violation(self.safety_rows, self.safety_rhs, envelope_coords(body)),
            broken.astype(jnp.float32),
        )
        stepped = ControlCarry(
            data,
            comp,
            carry.phase + picked + delivered,
            carry.reward + reward,
            violated,
            carry.hfield,
        )
        held = carry.violated > 0.5
        return jax.tree.map(lambda old, new: jnp.where(held, old, new), carry, stepped)

    def step(
        self, state: EnvState, action: jax.Array, params: QuadrupedParams | None = None
    ) -> EnvState:
        """One policy step (20 ms): the clipped action (6,) held for ``action_repeat`` controller
        steps; the reward is their sum, and a violation in any of them ends the episode there."""
        params = self.params if params is None else params
        state = resume(state, ("phase", "comp"))
        a = jnp.clip(action.astype(jnp.float32), self.action_low, self.action_high)
        zero = jnp.zeros((), jnp.float32)
        start = ControlCarry(
            state.pipeline_state,
            state.info["comp"],
            state.info["phase"],
            zero,
            zero,
            state.info["hfield"],
        )
        first = state.steps * params.action_repeat

        def repeat(j: int, carry: ControlCarry) -> ControlCarry:
            t = (first + j).astype(jnp.float32) * params.dt
            return self.control_step(carry, a, t, params)

        carry = jax.lax.fori_loop(0, params.action_repeat, repeat, start)
        body = qc.body_state(carry.data.qpos, carry.data.qvel)
        e = envelope_coords(body)
        obs = observe(body, e, carry.phase, params)
        info = {"phase": carry.phase, "comp": carry.comp}
        owed = carry.violated * fall_charge(body, carry.phase, state.steps + 1, params)
        return transition(
            state,
            carry.data,
            obs,
            e,
            carry.reward + owed,
            carry.violated,
            params.episode_length,
            info,
        )


__all__ = [
    "ControlCarry",
    "Quadruped",
    "QuadrupedParams",
    "current_goal",
    "envelope_coords",
    "fall_charge",
    "observe",
    "task_reward",
    "terrain",
    "terrain_height_at",
    "wrap_angle",
]
