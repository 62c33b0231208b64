"""Low-level controller of the quadruped: desired body acceleration -> joint torques (pure JAX).

The structure follows the A1 locomotion stack of Yang et al. (2022): a fixed trotting gait,
stance legs whose ground-reaction forces come from a small QP on single-rigid-body dynamics,
swing legs that follow a Raibert foothold with joint-space PD, and "hybrid" joint commands
``tau = tau_ff + kp (q_des - q) + kd (qd_des - qd)`` that the physics loop re-evaluates at every
physics substep (the QP runs once per 200 Hz control step).

Action semantics (``action`` (6,), heading frame = world frame rotated by the body's yaw):
the desired body acceleration is ``a_des = action + pd(reference)`` with

    ax     = action[0] + KV_X (vx_ref - vx)              forward velocity tracking
    ay     = action[1] + KV_Y (0 - vy)
    az     = action[2] + KP_Z (z_ref - z) - KD_Z vz       world height
    alpha_x = action[3] - KP_RP roll - KD_RP wx
    alpha_y = action[4] - KP_RP pitch - KD_RP wy
    alpha_z = action[5] - KD_YAW wz                     (no yaw-angle feedback: holds the heading)

so ``action = 0`` means "hold the nominal motion": height ``z_ref``, forward speed ``vx_ref``,
no sideways speed, level body, current heading. The envelope model (``lmi.models.quadruped``)
is exactly this closed loop on the body's double integrator. What the single-rigid-body force
QP leaves out (the legs' swing reactions, touchdown losses, the moment a diagonal stance pair
cannot make about its own line) would make the real body fall short of ``a_des`` (a trot at
0.20 m/s instead of 0.26); a disturbance observer (``update_compensation``, state carried by
the environment) measures that shortfall and adds it to the QP's request, so the robot follows
the model ``dv = a_des`` with no steady-state error.

Leg order FR, FL, RR, RL; joints per leg (abduction about x, hip about y, knee about y).
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import qpax
from flax import struct

ASSET = Path(__file__).parent / "assets" / "quadruped" / "quadruped.xml"

THIGH = 0.2  # m
CALF = 0.2  # m
FOOT_RADIUS = 0.02  # m
HIPS = np.array(
    [[0.183, -0.13, 0.0], [0.183, 0.13, 0.0], [-0.183, -0.13, 0.0], [-0.183, 0.13, 0.0]],
    dtype=np.float32,
)
"""(4, 3) hip (abduction joint) positions in the trunk frame."""
GAIT_OFFSETS = np.array([0.0, 0.5, 0.5, 0.0], dtype=np.float32)
"""(4,) trot: diagonal pairs FR+RL and FL+RR half a period apart."""
TORQUE_LIMIT = 33.5  # N m, A1 motors
GRAVITY = 9.81

# Reference tracking gains of ``desired_acceleration`` (1/s and 1/s^2).
KV_X = 10.0
KV_Y = 4.0
KP_Z = 100.0
KD_Z = 20.0
KP_RP = 100.0
KD_RP = 20.0
KD_YAW = 10.0


@struct.dataclass
class ControlParams:
    """Gains and gait constants of the low-level controller (all vmappable floats).

    Attributes:
      z_ref: m, reference trunk height (world z). vx_ref: m/s, forward speed reference.
      gait_on: 1.0 trots, 0.0 keeps all four feet in stance (standing).
      period: s, gait cycle; duty 0.5. swing_height: m, apex of the swing foot.
      raibert: s, foothold gain on the velocity error. mu: friction coefficient of the QP.
      f_min, f_max: N, normal-force bounds of a stance foot.
      kp_swing, kd_swing: joint PD gains of a swing leg (N m/rad, N m s/rad).
      kd_stance: N m s/rad, joint damping on a stance leg.
      dist_gain: 1/s, rate of the disturbance observer on the horizontal (heading-frame x, y)
        acceleration (0 switches it off); dist_gain_z: the same on the vertical acceleration.
      dist_limit: m/s^2, bound on each component of the observer's compensation.
      foothold_x: m, forward offset of the neutral foothold from the hip (heading frame);
        the default is the centre of mass's offset (``com_offset()[0]``), so that the line of
        each diagonal stance pair passes under the centre of mass and gravity makes no moment
        about it that the two feet cannot cancel.
    """

    z_ref: float = 0.24
    vx_ref: float = 0.26
    gait_on: float = 1.0
    period: float = 0.4
    swing_height: float = 0.08
    raibert: float = 0.08
    mu: float = 0.6
    f_min: float = 5.0
    f_max: float = 150.0
    kp_swing: float = 60.0
    kd_swing: float = 2.0
    kd_stance: float = 0.0
    dist_gain: float = 2.0
    dist_gain_z: float = 2.0
    dist_limit: float = 2.0
    foothold_x: float = -0.013


@struct.dataclass
class BodyState:
    """The trunk's state read off ``mjx.Data`` (all float32).

    Attributes:
      pos: (3,) world position. rot: (3, 3) body-to-world rotation. euler: (3,) ZYX roll, pitch,
      yaw. vel: (3,) world linear velocity. omega: (3,) body angular velocity.
      q, qd: (12,) joint positions and velocities.
    """

    pos: jax.Array
    rot: jax.Array
    euler: jax.Array
    vel: jax.Array
    omega: jax.Array
    q: jax.Array
    qd: jax.Array


def quat_to_rot(quat: jax.Array) -> jax.Array:
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z) (4,)."""
    w, x, y, z = quat / jnp.linalg.norm(quat)
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_euler(rot: jax.Array) -> jax.Array:
    """(3,) ZYX angles (roll, pitch, yaw) of a rotation (3, 3) ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    roll = jnp.arctan2(rot[2, 1], rot[2, 2])
    pitch = -jnp.arcsin(jnp.clip(rot[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
    return jnp.stack([roll, pitch, yaw])


def rot_z(yaw: jax.Array) -> jax.Array:
    """(3, 3) rotation about z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def body_state(qpos: jax.Array, qvel: jax.Array) -> BodyState:
    """The trunk state of MJX ``qpos`` (19,) and ``qvel`` (18,) (free joint first)."""
    rot = quat_to_rot(qpos[3:7])
    return BodyState(
        pos=qpos[0:3],
        rot=rot,
        euler=rot_to_euler(rot),
        vel=qvel[0:3],
        omega=qvel[3:6],
        q=qpos[7:19],
        qd=qvel[6:18],
    )


def yaw_rate(body: BodyState) -> jax.Array:
    """() the trunk's turn rate about the world vertical, rad/s."""
    return (body.rot @ body.omega)[2]


def heading_velocity(body: BodyState) -> jax.Array:
    """(3,) trunk velocity in the heading frame (world rotated by yaw): forward, left, up."""
    return rot_z(body.euler[2]).T @ body.vel


def _rx(a: jax.Array) -> jax.Array:
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: jax.Array) -> jax.Array:
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def leg_fk(q: jax.Array) -> jax.Array:
    """(3,) foot centre relative to its hip, trunk frame, of one leg's joints q (3,)."""
    down = jnp.array([0.0, 0.0, -1.0])
    return _rx(q[0]) @ _ry(q[1]) @ (THIGH * down + _ry(q[2]) @ (CALF * down))


leg_jacobian = jax.jacfwd(leg_fk)
"""(3, 3) trunk-frame Jacobian d foot / d q of one leg at q (3,)."""


def leg_ik(p: jax.Array) -> jax.Array:
    """(3,) joints (knee bent backwards, q2 < 0) that put the foot at p (3,) relative to the hip."""
    q0 = jnp.arctan2(p[1], -p[2])
    length = jnp.sqrt(p[1] ** 2 + p[2] ** 2)
    r2 = p[0] ** 2 + length**2
    cos_knee = (r2 - THIGH**2 - CALF**2) / (2.0 * THIGH * CALF)
    q2 = -jnp.arccos(jnp.clip(cos_knee, -0.99, 0.99))
    q1 = jnp.arctan2(-p[0], length) + jnp.arctan2(-CALF * jnp.sin(q2), THIGH + CALF * jnp.cos(q2))
    return jnp.stack([q0, q1, q2])


def standing_joints(height: float = 0.24) -> np.ndarray:
    """(12,) joint angles with every foot straight below its hip at trunk height ``height``.

    Evaluated eagerly even when called while JAX traces a function (``com_offset`` and
    ``body_inertia`` are first computed inside the jitted ``step``), so it stays a constant.
    """
    with jax.ensure_compile_time_eval():
        q = leg_ik(jnp.array([0.0, 0.0, -(height - FOOT_RADIUS)]))
    return np.tile(np.asarray(q, dtype=np.float32), 4)


@functools.cache
def _composite() -> tuple[np.ndarray, np.ndarray]:
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(ASSET))
    d = mujoco.MjData(m)
    d.qpos[3] = 1.0
    d.qpos[7:] = standing_joints()
    mujoco.mj_kinematics(m, d)
    mass = m.body_mass[1:]
    com = (mass[:, None] * d.xipos[1:]).sum(0) / mass.sum()
    inertia = np.zeros((3, 3))
    for b in range(1, m.nbody):
        rot = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        inertia += rot @ np.diag(m.body_inertia[b]) @ rot.T
        inertia += m.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
    return inertia.astype(np.float32), (com - d.xpos[1]).astype(np.float32)


def body_inertia() -> np.ndarray:
    """(3, 3) composite inertia of the whole robot about its centre of mass (standing pose)."""
    return _composite()[0]


def com_offset() -> np.ndarray:
    """(3,) the whole robot's centre of mass in the trunk frame (standing pose): the legs' mass
    sits behind and below the trunk origin, which the force QP must know to stay level."""
    return _composite()[1]


@functools.cache
def total_mass() -> float:
    """kg, the robot's mass."""
    import mujoco

    return float(mujoco.MjModel.from_xml_path(str(ASSET)).body_subtreemass[1])


def contact_schedule(t: jax.Array, cp: ControlParams) -> tuple[jax.Array, jax.Array]:
    """Planned stance flags (4,) (1.0 stance) and leg phases (4,) in [0, 1) at time t (s)."""
    phase = jnp.mod(t / cp.period + jnp.asarray(GAIT_OFFSETS), 1.0)
    stance = jnp.where(cp.gait_on > 0.5, (phase < 0.5).astype(jnp.float32), 1.0)
    return stance, phase


def desired_acceleration(body: BodyState, action: jax.Array, cp: ControlParams) -> jax.Array:
    """(6,) desired body acceleration in world axes (linear, angular): ``action`` (6,) (heading-
    frame linear, body-axes angular) + the PD tracking of the reference (module docstring)."""
    v = heading_velocity(body)
    roll, pitch, _ = body.euler
    w = body.omega
    lin_heading = jnp.stack(
        [
            action[0] + KV_X * (cp.vx_ref - v[0]),
            action[1] - KV_Y * v[1],
            action[2] + KP_Z * (cp.z_ref - body.pos[2]) - KD_Z * v[2],
        ]
    )
    ang = jnp.stack(
        [
            action[3] - KP_RP * roll - KD_RP * w[0],
            action[4] - KP_RP * pitch - KD_RP * w[1],
            action[5] - KD_YAW * w[2],
        ]
    )
    # The heading frame turns with the robot: for its velocity to change by ``lin_heading``
    # the world acceleration needs the transport term yaw_rate x v too (the centripetal
    # acceleration of a turn). Without it a turning robot's request is a straight line, which
    # the disturbance observer then enforces against the PD on vy.
    turn = yaw_rate(body)
    lin_heading = lin_heading + jnp.stack([-turn * v[1], turn * v[0], 0.0])
    # The angular PD acts about the trunk's own axes (omega is body-frame); the force QP works
    # in world axes, so rotate it there: a roll correction must stay a roll correction after
    # the robot has turned (without this, any yaw rate tipped the robot over after ~1 rad).
    return jnp.concatenate([rot_z(body.euler[2]) @ lin_heading, body.rot @ ang])


def foot_positions(body: BodyState) -> jax.Array:
    """(4, 3) foot centres relative to the trunk origin, trunk frame."""
    return jnp.asarray(HIPS) + jax.vmap(leg_fk)(body.q.reshape(4, 3))


def grf_qp(
    acc: jax.Array,
    feet_world: jax.Array,
    stance: jax.Array,
    rot: jax.Array,
    cp: ControlParams,
    max_iter: int = 20,
) -> jax.Array:
    """Ground-reaction forces (4, 3) (world frame) that best produce the body acceleration.

    acc: (6,) desired linear (world) and angular acceleration; feet_world: (4, 3) foot positions
    relative to the centre of mass in world axes; stance: (4,) flags; rot: (3, 3) body-to-world.
    Single rigid body: ``sum f = m (a + g)``, ``sum r x f = I_w alpha`` (I_w = R I R'), weighted
    least squares plus a small force penalty, friction pyramid ``|fx|, |fy| <= mu fz`` and
    ``f_min <= fz <= f_max`` on stance feet; swing feet are out of the wrench map and penalised,
    so their force is zero (and masked to zero after the solve).
    """
    mass = total_mass()
    inertia_w = rot @ jnp.asarray(body_inertia()) @ rot.T
    wrench = jnp.concatenate(
        [mass * (acc[:3] + jnp.array([0.0, 0.0, GRAVITY])), inertia_w @ acc[3:]]
    )

    def skew(r: jax.Array) -> jax.Array:
        return jnp.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])

    blocks = [jnp.concatenate([jnp.eye(3), skew(r)], axis=0) for r in feet_world]
    wmap = jnp.concatenate(blocks, axis=1) * jnp.repeat(stance, 3)[None, :]  # (6, 12)
    weight = jnp.array([1.0, 1.0, 1.0, 10.0, 10.0, 10.0])
    # Forces scaled by the weight (m g / 4 ~ 30 N) so the QP is O(1).
    scale = mass * GRAVITY / 4.0
    wmap_s = wmap * scale
    reg = jnp.repeat(jnp.where(stance > 0.5, 1e-3, 1.0), 3)
    hess = wmap_s.T @ (weight[:, None] * wmap_s) + jnp.diag(reg)
    grad = -wmap_s.T @ (weight * wrench)
    mu = cp.mu
    leg_g = jnp.array(
        [
            [1.0, 0.0, -mu],
            [-1.0, 0.0, -mu],
            [0.0, 1.0, -mu],
            [0.0, -1.0, -mu],
            [0.0, 0.0, -1.0],
            [0.0, 0.0, 1.0],
        ]
    )
    g_mat = jax.scipy.linalg.block_diag(leg_g, leg_g, leg_g, leg_g)
    h_leg = jnp.stack(
        [
            jnp.zeros(4),
            jnp.zeros(4),
            jnp.zeros(4),
            jnp.zeros(4),
            -cp.f_min * stance / scale,
            jnp.full(4, cp.f_max / scale),
        ],
        axis=1,
    )
    x, *_ = qpax.solve_qp(
        hess,
        grad,
        jnp.zeros((0, 12)),
        jnp.zeros((0,)),
        g_mat,
        h_leg.reshape(-1),
        solver_tol=1e-5,
        max_iter=max_iter,
    )
    return x.reshape(4, 3) * scale * stance[:, None]


@struct.dataclass
class JointCommand:
    """Hybrid joint command held over one control step: ``tau = tau_ff + kp (q_des - q) +
    kd (qd_des - qd)``, all (12,)."""

    tau_ff: jax.Array
    q_des: jax.Array
    qd_des: jax.Array
    kp: jax.Array
    kd: jax.Array


def joint_torque(cmd: JointCommand, q: jax.Array, qd: jax.Array) -> jax.Array:
    """(12,) clipped motor torques of a ``JointCommand`` at joints q (12,), qd (12,)."""
    tau = cmd.tau_ff + cmd.kp * (cmd.q_des - q) + cmd.kd * (cmd.qd_des - qd)
    return jnp.clip(tau, -TORQUE_LIMIT, TORQUE_LIMIT)


def swing_targets(
    body: BodyState, phase: jax.Array, cp: ControlParams
) -> tuple[jax.Array, jax.Array]:
    """Swing-foot targets relative to each hip in the trunk frame: positions and velocities
    (4, 3) each, for leg phases (4,) (swing is phase in [0.5, 1)).

    Raibert foothold in the heading frame: touchdown at
    ``v_hip T_stance / 2 + raibert (v - v_ref)`` (``v_hip`` the hip's velocity: the trunk's plus
    yaw rate x hip) ahead of the neutral point (the hip moved forward by ``foothold_x``),
    lift-off mirrored behind it, a cubic Hermite in x-y and a half-sine of height
    ``swing_height`` in z. Heights
    are in the world (flat-ground) frame: touchdown aims 5 mm below the nominal ground so the
    foot lands on slightly lower terrain too.
    """
    v = heading_velocity(body)
    rot_rp = rot_z(body.euler[2]).T @ body.rot  # body -> heading frame
    hips_h = (rot_rp @ jnp.asarray(HIPS).T).T  # (4, 3) hips in the heading frame
    # Each hip moves at the trunk's velocity plus the yaw rate's share (wz x r_hip): while the
    # body turns the hips sweep sideways, and footholds that ignore it tip the trunk over.
    sweep = jnp.stack([-hips_h[:, 1], hips_h[:, 0]], axis=1)  # (4, 2) z x r_hip
    v_hips = v[None, :2] + yaw_rate(body) * sweep  # (4, 2)
    t_stance = 0.5 * cp.period
    v_ref = jnp.stack([cp.vx_ref, 0.0])
    touchdown = v_hips * t_stance / 2.0 + cp.raibert * (v[None, :2] - v_ref)
    touchdown = jnp.clip(touchdown, -0.15, 0.15)
    s = jnp.clip((phase - 0.5) / 0.5, 0.0, 1.0)[:, None]  # (4, 1) swing progress
    t_swing = 0.5 * cp.period
    # Cubic Hermite from -touchdown to +touchdown with the foot at rest in the world at both ends
    # (velocity -v_hip relative to the hip), so lift-off and touchdown cost no momentum.
    m = -v_hips * t_swing
    h00, h10, h01, h11 = (
        2 * s**3 - 3 * s**2 + 1,
        s**3 - 2 * s**2 + s,
        -2 * s**3 + 3 * s**2,
        s**3 - s**2,
    )
    xy = h00 * -touchdown + h10 * m + h01 * touchdown + h11 * m  # (4, 2)
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    dxy = (d00 * -touchdown + d10 * m + d01 * touchdown + d11 * m) / t_swing
    s = s[:, 0]
    foot_z = FOOT_RADIUS - 0.005 + cp.swing_height * jnp.sin(jnp.pi * s)
    dfoot_z = cp.swing_height * jnp.pi * jnp.cos(jnp.pi * s) / (0.5 * cp.period)
    neutral = hips_h[:, :2] + jnp.stack([cp.foothold_x, 0.0])
    target_h = jnp.concatenate(
        [neutral + xy, (foot_z - body.pos[2])[:, None]], axis=1
    )  # relative to the trunk origin, heading frame
    vel_h = jnp.concatenate([dxy, (dfoot_z - v[2])[:, None]], axis=1)
    target_b = (rot_rp.T @ target_h.T).T - jnp.asarray(HIPS)
    vel_b = (rot_rp.T @ vel_h.T).T
    return target_b, vel_b


def update_compensation(
    comp: jax.Array,
    acc: jax.Array,
    vel_before: jax.Array,
    vel_after: jax.Array,
    dt: float,
    cp: ControlParams,
) -> jax.Array:
    """The disturbance observer's next compensation (3,) (heading frame, m/s^2).

    The force QP asks for ``m (acc + comp + g)``; whatever the single-rigid-body model leaves
    out (swing-leg reactions, touchdown losses, forces the diagonal stance cannot make) shows up
    as a gap between the desired acceleration ``acc`` (its linear part, heading frame, (3,))
    and the measured one ``(vel_after - vel_before) / dt`` (heading-frame velocities (3,)).
    ``comp`` integrates that gap at rate ``dist_gain`` (x, y) and ``dist_gain_z`` (z), so that
    in steady state the body follows the envelope model ``dv = acc`` (no steady-state speed
    error) without fighting the policy's action, which is part of ``acc``.
    """
    gain = jnp.stack([cp.dist_gain, cp.dist_gain, cp.dist_gain_z])
    comp = comp + gain * (acc * dt - (vel_after - vel_before))
    return jnp.clip(comp, -cp.dist_limit, cp.dist_limit)


def control(
    body: BodyState,
    action: jax.Array,
    t: jax.Array,
    bias: jax.Array,
    cp: ControlParams,
    comp: jax.Array | None = None,
) -> tuple[JointCommand, dict[str, jax.Array]]:
    """One control step: the joint command for ``action`` (6,) at gait time t (s).

    bias: (12,) the legs' gravity and Coriolis torques (MJX ``qfrc_bias[6:]``), fed forward on
    every leg: at the small hip torques that make horizontal forces, the legs' own weight is
    not negligible. comp: (3,) heading-frame linear-acceleration compensation of the
    disturbance observer (``update_compensation``), added to what the force QP is asked for
    (default zero).

    Returns the command and diagnostics: ``acc`` (6,) desired acceleration (world linear,
    angular; without ``comp``), ``acc_heading`` (3,) its linear part in the heading frame,
    ``forces`` (4, 3) world ground-reaction forces, ``stance`` (4,) planned contacts.
    """
    stance, phase = contact_schedule(t, cp)
    acc = desired_acceleration(body, action, cp)
    heading = rot_z(body.euler[2])
    comp = jnp.zeros(3) if comp is None else comp
    request = acc.at[:3].add(heading @ comp)
    feet_b = foot_positions(body)
    feet_w = (body.rot @ (feet_b - jnp.asarray(com_offset())).T).T
    forces = grf_qp(request, feet_w, stance, body.rot, cp)
    q = body.q.reshape(4, 3)
    jac = jax.vmap(leg_jacobian)(q)  # (4, 3, 3)
    forces_b = (body.rot.T @ forces.T).T
    tau_stance = -jnp.einsum("lij,li->lj", jac, forces_b)
    target_b, vel_b = swing_targets(body, phase, cp)
    q_swing = jax.vmap(leg_ik)(target_b)
    qd_swing = jax.vmap(jnp.linalg.solve)(jac, vel_b)
    st = stance[:, None]
    cmd = JointCommand(
        tau_ff=(st * tau_stance).reshape(-1) + bias,
        q_des=jnp.where(st > 0.5, q, q_swing).reshape(-1),
        qd_des=jnp.where(st > 0.5, 0.0, qd_swing).reshape(-1),
        kp=jnp.broadcast_to((1.0 - st) * cp.kp_swing, (4, 3)).reshape(-1),
        kd=jnp.broadcast_to(st * cp.kd_stance + (1.0 - st) * cp.kd_swing, (4, 3)).reshape(-1),
    )
    diag = {"acc": acc, "acc_heading": heading.T @ acc[:3], "forces": forces, "stance": stance}
    return cmd, diag
