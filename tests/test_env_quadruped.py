"""Quadruped task (App. D.2.4): controller claims, terrain, flags, envelope vs closed loop.

Every rollout goes through one jitted, vmapped function (a module fixture) with the task
params, the start states and the feedback gain as arguments, so standing, walking on flat and on
uneven ground and the ``a = K e`` check share one compile. Each simulates the issue's 30 s
(``-s`` prints the measured numbers).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import make
from envs_mjx import quadruped_control as qc
from envs_mjx.common import sample_ellipsoid
from envs_mjx.quadruped import Quadruped, QuadrupedParams, terrain
from lmi.models import quadruped as qm

BATCH = 3  # random terrains per claim
LONG = 30.0  # s of simulated time (the claim; longer than a 15-s episode)
WALK_TOL = 0.06  # m/s on the mean forward speed over the second half


@pytest.fixture(scope="module")
def env() -> Quadruped:
    return make("quadruped")


# The long rollouts compile far longer than they run: LLVM's lighter optimisation compiles the
# program about a fifth faster (62 s to 50 s, measured beside other work) for a run about a second
# longer; their claims are tolerances, not bits.
ONE_ROLLOUT = {"xla_backend_optimization_level": 1}


def _rollout_fn(env: Quadruped, length: int):
    def one(params, rng, e0, gain, offset):
        # Rollouts longer than an episode: no truncation, which would hold the state.
        params = params.replace(episode_length=max(params.episode_length, length))
        state = env.reset_at(rng, e0, params)

        def body(s, _):
            nxt = env.step(s, gain @ s.safety_state + offset, params)
            d = nxt.pipeline_state
            b = qc.body_state(d.qpos, d.qvel)
            return nxt, (b.pos, qc.heading_velocity(b)[0], nxt.violation, nxt.safety_state)

        _, out = jax.lax.scan(body, state, None, length=length)
        return out

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, None, None)), compiler_options=ONE_ROLLOUT)


@pytest.fixture(scope="module")
def long_rollout(env):
    return _rollout_fn(env, round(LONG / env.policy_period))


def _stand_params() -> QuadrupedParams:
    return QuadrupedParams(control=qc.ControlParams(vx_ref=0.0, gait_on=0.0))


def _run(rollout, params, e0, gain=None, seed=0, offset=None):
    """Rollouts of ``a = gain e + offset`` from e0 on BATCH terrains: positions, forward
    speeds, violations and envelope states, each (BATCH, T, ...)."""
    rngs = jax.random.split(jax.random.PRNGKey(seed), BATCH)
    e0 = jnp.broadcast_to(jnp.asarray(e0, jnp.float32), (BATCH, 9))
    gain = jnp.zeros((6, 9)) if gain is None else jnp.asarray(gain, jnp.float32)
    offset = jnp.zeros(6) if offset is None else jnp.asarray(offset, jnp.float32)
    pos, vx, viol, e = rollout(params, rngs, e0, gain, offset)
    return np.asarray(pos), np.asarray(vx), np.asarray(viol), np.asarray(e)


def _check_stand(rollout):
    at_rest = np.zeros(9, np.float32)
    at_rest[3] = -qm.VX_STAR
    pos, vx, viol, _ = _run(rollout, _stand_params(), at_rest)
    assert np.all(np.isfinite(pos))
    settled = pos[:, pos.shape[1] // 5 :, 2]
    height_err = np.abs(settled - qm.Z_STAR).max()
    drift = np.abs(pos[:, -1, :2] - pos[:, 0, :2]).max()
    print(
        f"\nstand {pos.shape[1] * qm.DT:.0f} s x {BATCH}: max |z - z*| after the first fifth "
        f"{height_err:.2e} m, max |vx| at the end {np.abs(vx[:, -100:]).max():.2e} m/s, "
        f"x-y drift {drift:.2e} m, violations {int(viol.sum())}"
    )
    assert viol.max() == 0.0
    assert height_err < 0.01
    assert np.abs(vx[:, -100:]).max() < 0.05


def _check_walk(rollout, terrain_height):
    from lmi.envelope import load_envelope

    params = QuadrupedParams(terrain_height=terrain_height)
    pos, vx, viol, e = _run(rollout, params, np.zeros(9))
    assert np.all(np.isfinite(pos))
    half = vx.shape[1] // 2
    risk = np.einsum("bti,ij,btj->bt", e, load_envelope("quadruped").P, e)[:, half:]
    mean_vx = vx[:, half:].mean(axis=1)
    z = pos[:, :, 2]
    print(
        f"\nwalk {vx.shape[1] * qm.DT:.0f} s x {BATCH}, terrain {terrain_height * 100:.0f} cm: "
        f"mean vx over the second half {np.round(mean_vx, 4)} m/s (error "
        f"{np.abs(mean_vx - qm.VX_STAR).max():.4f}), z in [{z.min():.4f}, {z.max():.4f}] m, "
        f"mean |z - z*| {np.abs(z[:, half:] - qm.Z_STAR).mean():.4f} m, distance "
        f"{np.round(pos[:, -1, 0], 2)} m, violations {int(viol.sum())}; risk e'Pe over the "
        f"second half: median {np.median(risk):.3f}, 99th percentile "
        f"{np.percentile(risk, 99):.3f}, above 1 on {100 * (risk > 1).mean():.2f}% of steps"
    )
    assert viol.max() == 0.0, "left the height / speed constraints"
    assert np.all(np.abs(mean_vx - qm.VX_STAR) < WALK_TOL), mean_vx
    assert np.all(pos[:, -1, 0] > 0.5 * qm.VX_STAR * vx.shape[1] * qm.DT)
    assert np.all(z > qm.Z_MIN + 0.04) and np.all(z < qm.Z_MAX)


def test_disturbance_observer_learns_a_constant_shortfall():
    """The body makes 0.5 m/s^2 less than asked for in x and 0.3 more in z: after 3 s at the
    observer's 2/s the compensation has closed the gap (to e^-6) and stays inside its bound."""
    cp = qc.ControlParams()
    acc = jnp.array([0.4, 0.0, 0.0])
    loss = jnp.array([0.5, 0.0, -0.3])

    def step(comp, _):
        v0 = jnp.zeros(3)
        v1 = v0 + (acc + comp - loss) * 0.005
        return qc.update_compensation(comp, acc, v0, v1, 0.005, cp), None

    comp, _ = jax.lax.scan(step, jnp.zeros(3), None, length=600)
    np.testing.assert_allclose(comp, loss, atol=0.01)
    big = qc.update_compensation(
        jnp.zeros(3), jnp.full(3, 1e3), jnp.zeros(3), jnp.zeros(3), 1.0, cp
    )
    assert np.all(np.asarray(big) <= cp.dist_limit)


def test_neutral_foothold_is_under_the_centre_of_mass():
    assert abs(qc.ControlParams().foothold_x - float(qc.com_offset()[0])) < 1e-3


def test_linear_model_matches_controller_gains():
    A, B = qm.continuous()
    assert A[3, 3] == -qc.KV_X and A[4, 4] == -qc.KV_Y
    assert A[5, 0] == -qc.KP_Z and A[5, 5] == -qc.KD_Z
    assert A[6, 1] == -qc.KP_RP and A[6, 6] == -qc.KD_RP and A[8, 8] == -qc.KD_YAW
    assert np.allclose(B[3:], np.eye(6))


def test_kinematics_roundtrip():
    p = jnp.array([0.04, -0.03, -0.2])
    assert np.allclose(qc.leg_fk(qc.leg_ik(p)), p, atol=1e-5)
    feet = qc.foot_positions(
        qc.body_state(
            jnp.concatenate([jnp.array([0, 0, 0.24, 1, 0, 0, 0.0]), qc.standing_joints()]),
            jnp.zeros(18),
        )
    )
    assert np.allclose(feet[:, 2], -(0.24 - qc.FOOT_RADIUS), atol=1e-5)


def test_terrain_random_and_bounded(env):
    a = terrain(jax.random.PRNGKey(0), env.params)
    b = terrain(jax.random.PRNGKey(1), env.params)
    heights = (np.asarray(a) - 0.5) * 0.04
    assert np.abs(heights).max() <= 0.02 + 1e-6
    assert heights.max() - heights.min() > 0.03
    assert not np.allclose(a, b)
    flat = terrain(jax.random.PRNGKey(0), QuadrupedParams(terrain_height=0.0))
    assert np.allclose(flat, 0.5)


def _standing_feet():
    q = jnp.asarray(qc.standing_joints())
    body = qc.body_state(jnp.concatenate([jnp.array([0, 0, 0.24, 1, 0, 0, 0.0]), q]), jnp.zeros(18))
    return body, qc.foot_positions(body) - jnp.asarray(qc.com_offset())


def _wrench_map(feet: np.ndarray, stance: np.ndarray) -> np.ndarray:
    """(6, 12) forces -> (net force, net moment about the centre of mass)."""

    def skew(r):
        return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])

    cols = [np.concatenate([np.eye(3), skew(r)], axis=0) for r in np.asarray(feet, np.float64)]
    return np.concatenate(cols, axis=1) * np.repeat(stance, 3)[None, :]


def _wrench_of(acc) -> np.ndarray:
    acc = np.asarray(acc, np.float64)
    lin = qc.total_mass() * (acc[:3] + np.array([0.0, 0.0, qc.GRAVITY]))
    return np.concatenate([lin, qc.body_inertia().astype(np.float64) @ acc[3:]])


def _check_forces(f: np.ndarray, stance: np.ndarray, cp: qc.ControlParams) -> None:
    on = stance > 0.5
    assert np.all(f[~on] == 0.0)
    assert np.all(np.abs(f[on, :2]) <= cp.mu * f[on, 2:3] + 1e-3)
    assert np.all(f[on, 2] >= cp.f_min - 1e-3) and np.all(f[on, 2] <= cp.f_max + 1e-3)


def test_grf_qp_meets_feasible_wrench_and_friction():
    """A wrench the stance feet can make is met: four feet (any small wrench), and a diagonal
    pair (a wrench built from admissible forces on those two feet)."""
    cp = qc.ControlParams()
    body, feet = _standing_feet()
    four = np.ones(4, np.float32)
    acc = np.array([0.5, -0.2, 0.3, 0.5, -0.5, 0.2], np.float32)
    diag = np.array([1.0, 0.0, 0.0, 1.0], np.float32)
    forces = np.array([[3.0, -1.0, 60.0], [0, 0, 0], [0, 0, 0], [4.0, -2.0, 68.0]])
    wrench = _wrench_map(feet, diag) @ forces.reshape(-1)
    acc_diag = np.concatenate(
        [
            wrench[:3] / qc.total_mass() - np.array([0.0, 0.0, qc.GRAVITY]),
            np.linalg.solve(qc.body_inertia().astype(np.float64), wrench[3:]),
        ]
    ).astype(np.float32)
    for stance, a in ((four, acc), (diag, acc_diag)):
        f = np.asarray(qc.grf_qp(jnp.asarray(a), feet, jnp.asarray(stance), body.rot, cp))
        got = _wrench_map(feet, stance) @ f.reshape(-1)
        want = _wrench_of(a)
        np.testing.assert_allclose(got[:3], want[:3], atol=0.05 * qc.total_mass())  # 0.05 m/s^2
        np.testing.assert_allclose(got[3:], want[3:], atol=0.01)  # N m
        _check_forces(f, stance, cp)


def test_grf_qp_infeasible_wrench_is_the_weighted_best_fit():
    """Two diagonal feet cannot make a moment about their own line that their net force does not
    fix; asked for one anyway, the QP returns the weighted least-squares compromise (cvxpy
    solves the same problem)."""
    import cvxpy

    cp = qc.ControlParams()
    body, feet = _standing_feet()
    stance = np.array([1.0, 0.0, 0.0, 1.0], np.float32)
    acc = np.array([0.5, -0.2, 0.3, 0.5, -0.5, 0.2], np.float32)
    wmap, want = _wrench_map(feet, stance), _wrench_of(acc)
    x = cvxpy.Variable(12)
    cons = [x[3:9] == 0]
    for leg in (0, 3):
        fx, fy, fz = x[3 * leg], x[3 * leg + 1], x[3 * leg + 2]
        cons += [cvxpy.abs(fx) <= cp.mu * fz, cvxpy.abs(fy) <= cp.mu * fz]
        cons += [fz >= cp.f_min, fz <= cp.f_max]
    exact = cvxpy.Problem(cvxpy.Minimize(0), cons + [wmap @ x == want])
    exact.solve()
    assert exact.status == "infeasible"
    scale = qc.total_mass() * qc.GRAVITY / 4.0
    weight = np.array([1.0, 1.0, 1.0, 10.0, 10.0, 10.0])
    cost = cvxpy.sum(cvxpy.multiply(weight, cvxpy.square(wmap @ x - want)))
    cost = cost + 1e-3 * cvxpy.sum_squares(x / scale)
    cvxpy.Problem(cvxpy.Minimize(cost), cons).solve()
    f = np.asarray(qc.grf_qp(jnp.asarray(acc), feet, jnp.asarray(stance), body.rot, cp))
    _check_forces(f, stance, cp)
    np.testing.assert_allclose(wmap @ f.reshape(-1), wmap @ x.value, atol=0.05)


# The single-step programs run a few steps each, so their compile is nearly all their time;
# XLA's lowest backend optimisation compiles them a third faster (same HLO, plainer machine
# code). The 30-s rollouts, which run thousands of steps, keep the default.
FEW_STEPS = {"xla_backend_optimization_level": 0}


@pytest.fixture(scope="module")
def batch_step(env):
    """One compile of a batched (reset_at, step) pair, shared by the single-step tests."""
    reset_at = jax.jit(jax.vmap(env.reset_at, in_axes=(0, 0, None)), compiler_options=FEW_STEPS)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None)), compiler_options=FEW_STEPS)
    return reset_at, step


def test_reset_step_jit_once_finite_and_batched(env, batch_step):
    reset_at, step = batch_step
    params = env.params
    states = reset_at(jax.random.split(jax.random.PRNGKey(0), 2), jnp.zeros((2, 9)), params)
    assert states.obs.shape == (2, env.observation_size)
    nxt = step(states, jnp.zeros((2, 6)), params)
    nxt = step(nxt, jnp.zeros((2, 6)), params)
    assert step._cache_size() == 1
    assert np.all(np.isfinite(np.asarray(nxt.obs)))
    assert np.all(np.asarray(nxt.steps) == 2)
    assert np.all(np.asarray(nxt.violation) == 0.0)
    # terrains differ between the two episodes
    assert not np.allclose(nxt.info["hfield"][0], nxt.info["hfield"][1])


def test_violation_flags(env, batch_step):
    """Below the height floor, or faster than the forward-speed bound: violation, done, no
    truncation, in the first step."""
    reset_at, step = batch_step
    e0 = jnp.zeros((2, 9))
    e0 = e0.at[0, 0].set(qm.Z_MIN - qm.Z_STAR - 0.02).at[1, 3].set(qm.X_DOT_MAX - qm.VX_STAR + 0.2)
    params = env.params
    nxt = step(
        reset_at(jax.random.split(jax.random.PRNGKey(0), 2), e0, params), jnp.zeros((2, 6)), params
    )
    assert np.all(np.asarray(nxt.violation) == 1.0) and np.all(np.asarray(nxt.done) == 1.0)
    assert np.all(np.asarray(nxt.truncation) == 0.0)
    # the fall's charge: the paper's plain termination pays only the step's own reward; ours
    # adds the fallen state's reward for each controller step of the 749 policy steps left
    from envs_mjx.quadruped import task_reward

    plain = step(
        reset_at(jax.random.split(jax.random.PRNGKey(0), 2), e0, params),
        jnp.zeros((2, 6)),
        params.replace(fall_cost=0.0),
    )
    assert step._cache_size() == 1
    body = jax.vmap(qc.body_state)(nxt.pipeline_state.qpos, nxt.pipeline_state.qvel)
    zeros = jnp.zeros(2)
    fallen = jax.vmap(task_reward, in_axes=(0, 0, 0, 0, None))(body, zeros, zeros, zeros, params)
    left = (params.episode_length - 1) * params.action_repeat
    np.testing.assert_allclose(nxt.reward - plain.reward, left * fallen, rtol=1e-5)
    assert np.all(np.asarray(fallen) < 0.0)


def _check_envelope_gain(rollout):
    """From starts inside the shrunk envelope, ``a = K e`` on the MJX robot never violates."""
    from lmi.envelope import load_envelope

    envelope = load_envelope("quadruped")
    chol = np.linalg.cholesky(envelope.Q).astype(np.float32)
    rngs = jax.random.split(jax.random.PRNGKey(3), BATCH)
    e0 = jax.vmap(lambda r: sample_ellipsoid(r, chol, 0.25))(rngs)
    gain = jnp.asarray(envelope.K, jnp.float32)
    pos, vx, viol, _ = rollout(QuadrupedParams(), rngs, e0, gain, jnp.zeros(6))
    pos, vx = np.asarray(pos), np.asarray(vx)
    print(
        f"\na = K e, {pos.shape[1] * qm.DT:.0f} s x {BATCH} from inside the envelope: z in "
        f"[{pos[..., 2].min():.4f}, {pos[..., 2].max():.4f}] m, vx in [{vx.min():.3f}, "
        f"{vx.max():.3f}] m/s, violations {int(np.asarray(viol).sum())}"
    )
    assert np.all(np.isfinite(pos))
    assert np.asarray(viol).max() == 0.0


def test_envelope_gain_closed_loop_30s(long_rollout):
    """Longer than one 750-step (15 s) episode; ``K e`` held over each 20-ms policy step."""
    _check_envelope_gain(long_rollout)


def test_stand_30s(long_rollout):
    _check_stand(long_rollout)


def test_walk_flat_30s(long_rollout):
    _check_walk(long_rollout, 0.0)


def test_walk_uneven_30s(long_rollout):
    _check_walk(long_rollout, 0.04)


def test_turn_30s(long_rollout):
    """Walking a circle: a constant yaw command of 0.3 rad/s (alpha_z = 10/s x 0.3 against the
    controller's yaw damping of 10/s) on uneven terrain, 30 s (1.4 turns, radius ~0.9 m, which
    stays on the heightfield). The trot keeps its speed and height and the body stays level."""
    rate = 0.3
    offset = np.zeros(6, np.float32)
    offset[5] = qc.KD_YAW * rate
    params = QuadrupedParams(terrain_height=0.04)
    pos, vx, viol, e = _run(long_rollout, params, np.zeros(9), offset=offset)
    half = vx.shape[1] // 2
    yaw_rate, tilt = e[:, half:, 8], np.abs(e[:, :, 1:3]).max()
    radius = (pos[:, :, 0].max(axis=1) - pos[:, :, 0].min(axis=1)) / 2
    mean_rate, mean_vx = yaw_rate.mean(axis=1), vx[:, half:].mean(axis=1)
    print(
        f"\nturn {vx.shape[1] * qm.DT:.0f} s x {BATCH} at {rate} rad/s: mean yaw rate "
        f"{np.round(mean_rate, 3)} rad/s, mean vx {np.round(mean_vx, 3)} m/s, max |roll|, "
        f"|pitch| {tilt:.3f} rad, z in [{pos[..., 2].min():.4f}, {pos[..., 2].max():.4f}] m, "
        f"radius {np.round(radius, 2)} m, violations {int(viol.sum())}"
    )
    assert viol.max() == 0.0
    assert np.all(np.abs(mean_rate - rate) < 0.03)
    assert np.all(np.abs(mean_vx - qm.VX_STAR) < WALK_TOL)
    assert tilt < 0.15


def test_composite_constants_can_be_first_computed_inside_jit():
    """``com_offset`` / ``body_inertia`` are cached constants; the first call may come from
    inside the jitted ``step`` (a training run) and must not leak a tracer."""
    qc._composite.cache_clear()
    offset = jax.jit(lambda x: x + jnp.asarray(qc.com_offset()))(jnp.zeros(3))
    np.testing.assert_allclose(offset, qc.com_offset(), atol=1e-7)


def test_navigator_turns_towards_the_current_goal(env, batch_step):
    """The picture's scripted navigator: ``K e`` plus 10/s times the bearing error (clipped to
    0.5 rad) in the yaw acceleration; at the start (heading +x) the goal is zone A."""
    from envs_mjx.quadruped_plot import navigator_action
    from lmi.envelope import load_envelope

    reset_at, _ = batch_step
    states = reset_at(jax.random.split(jax.random.PRNGKey(0), 2), jnp.zeros((2, 9)), env.params)
    state = jax.tree.map(lambda x: x[0], states)
    gain = jnp.asarray(load_envelope("quadruped").K, jnp.float32)
    action = np.asarray(navigator_action(state, gain, env.params))
    base = np.asarray(gain @ state.safety_state)
    rel = np.asarray(env.params.goal_a) - np.asarray(state.obs[0:2])
    bearing = np.arctan2(rel[1], rel[0]) - float(state.obs[5])
    np.testing.assert_allclose(action[:5], base[:5], atol=1e-6)
    np.testing.assert_allclose(action[5], base[5] + 10.0 * np.clip(bearing, -0.5, 0.5), atol=1e-5)


def test_walk_ends_at_the_first_done(env):
    """The picture's episode stops where the env ended it: a raw env keeps stepping a fallen
    robot, and those later steps' rewards (the fall charged again) and violations must not
    count in the walk's return or its violation time."""
    from envs_mjx.quadruped_plot import until_done, violation_text

    reward = np.array([-1.0, -2.0, -500.0, -400.0, -400.0])
    viol = np.array([0.0, 0.0, 1.0, 1.0, 0.0])
    done = np.array([0.0, 0.0, 1.0, 1.0, 1.0])
    cut_reward, cut_viol = until_done(reward, viol, done)
    assert cut_reward.sum() == -503.0 and len(cut_viol) == 3
    period = env.params.dt * env.params.action_repeat
    assert violation_text(cut_viol, env.params) == f"violated at {3 * period:.2f} s"
    whole = until_done(reward, np.zeros(5), np.eye(5)[4])
    assert len(whole[0]) == 5 and violation_text(whole[1], env.params) == "no violation"
    from envs_mjx.quadruped_plot import HFIELD_NCOL, HFIELD_NROW, draw

    heights = np.zeros((HFIELD_NROW, HFIELD_NCOL))
    episode = (np.zeros((3, 2)), np.zeros(3), cut_viol, cut_reward, heights, env.params)
    title = draw(episode, "sac").axes[0].get_title()
    assert f"{3 * period:.1f} s under sac" in title and "violated at" in title and "-503" in title


@pytest.fixture(scope="module")
def repeat_fns(env, batch_step):
    """Reset and one policy step (the task's repeat) from ``batch_step``'s programs, on a batch
    of two equal starts (its shapes, so nothing compiles again), and one controller step
    (repeat 1, four times the episode length so the same time limit holds) batched the same
    way (so the two differ in the repeat only), jitted once. Both without the fall's charge,
    which counts the episode's remaining policy steps (``test_violation_flags`` checks it)."""
    held = env.params.replace(fall_cost=0.0)
    single = held.replace(action_repeat=1, episode_length=held.episode_length * held.action_repeat)
    reset_at, step = batch_step
    first = functools.partial(jax.tree.map, lambda x: x[0])
    pair = functools.partial(jax.tree.map, lambda x: jnp.stack([x, x]))
    batched_single = jax.jit(
        jax.vmap(lambda s, a: env.step(s, a, single)), compiler_options=FEW_STEPS
    )
    return (
        lambda rng, e0: first(reset_at(pair(rng), pair(e0), held)),
        lambda s, a: first(step(pair(s), pair(a), held)),
        lambda s, a: first(batched_single(pair(s), pair(a))),
    )


def _repeat_vs_single(repeat_fns, e0):
    """One policy step, and ``action_repeat`` single controller steps (every state kept) under
    the same action from the same start (same terrain)."""
    reset, step_held, step_single = repeat_fns
    action = jnp.asarray([0.5, -0.3, 0.2, 1.0, -1.0, 2.0], jnp.float32)
    start = reset(jax.random.PRNGKey(4), jnp.asarray(e0, jnp.float32))
    singles = [start]
    for _ in range(qm.ACTION_REPEAT):
        singles.append(step_single(singles[-1], action))
    return step_held(start, action), singles[1:]


def test_action_repeat_equals_controller_steps_under_a_held_action(env, repeat_fns):
    """A 50-Hz policy step is ``action_repeat`` 200-Hz controller steps with the action held:
    the same physics and controller state, the reward summed, one step counted."""
    one, singles = _repeat_vs_single(repeat_fns, np.zeros(9))
    many, fewer = singles[-1], singles[-2]
    assert env.params.action_repeat == qm.ACTION_REPEAT == 4
    assert abs(env.policy_period - qm.DT) < 1e-9 and abs(qm.DT - 0.02) < 1e-9
    # The programs differ (one loop, four calls), so contacts amplify float rounding in the
    # joints to ~1e-4 rad; one controller step fewer is two orders of magnitude further off.
    q_one, q_many = np.asarray(one.pipeline_state.qpos), np.asarray(many.pipeline_state.qpos)
    gap = np.abs(q_one - q_many).max()
    assert gap < 0.01 * np.abs(np.asarray(fewer.pipeline_state.qpos) - q_many).max(), gap
    np.testing.assert_allclose(q_one[:7], q_many[:7], atol=1e-5)  # trunk pose
    np.testing.assert_allclose(one.obs, many.obs, atol=1e-3)
    rewards = [float(s.reward) for s in singles]
    np.testing.assert_allclose(float(one.reward), sum(rewards), rtol=1e-5)
    assert int(one.steps) == 1 and int(many.steps) == env.params.action_repeat


def test_violation_inside_the_repeat_ends_the_step_there(repeat_fns):
    """Starting below the height floor, the first controller step violates: the policy step
    returns that state and that step's reward, not three more controller steps."""
    e0 = np.zeros(9, np.float32)
    e0[0] = qm.Z_MIN - qm.Z_STAR - 0.02
    one, singles = _repeat_vs_single(repeat_fns, e0)
    first = singles[0]
    assert float(one.violation) == 1.0 and float(one.done) == 1.0
    np.testing.assert_allclose(one.pipeline_state.qpos, first.pipeline_state.qpos, atol=1e-6)
    np.testing.assert_allclose(float(one.reward), float(first.reward), rtol=1e-6)


def _trunk_at(xy: np.ndarray) -> qc.BodyState:
    """Body states (N,) at x-y points ``xy`` (N, 2), at the nominal height, level, at rest."""
    n = len(xy)
    pos = jnp.concatenate([jnp.asarray(xy, jnp.float32), jnp.full((n, 1), qm.Z_STAR)], axis=1)
    zeros = jnp.zeros((n, 3))
    return qc.BodyState(
        pos,
        jnp.tile(jnp.eye(3), (n, 1, 1)),
        zeros,
        zeros,
        zeros,
        jnp.zeros((n, 12)),
        jnp.zeros((n, 12)),
    )


def _episode_return(params, xy, phase, picked, delivered) -> float:
    """Sum of ``task_reward`` (heading term off) along a scripted path of x-y points (N, 2)."""
    from envs_mjx.quadruped import task_reward

    params = params.replace(w_h=0.0)
    rewards = jax.vmap(task_reward, in_axes=(0, 0, 0, 0, None))(
        _trunk_at(xy), jnp.asarray(phase), jnp.asarray(picked), jnp.asarray(delivered), params
    )
    return float(rewards.sum())


def test_route_reward_pays_for_the_pick_up_and_the_paper_reward_does_not():
    """At A's centre, moving to phase 1 changes the route reward (the default) by less than a
    zone radius, and drops App. D.2.4's (``route_reward=0``) by the leg ``|B - A|``. Over one
    episode (750 steps, the walk to A shared), picking up at A and walking to B at the gait's
    0.26 m/s, delivering and standing there, earns more than staying just outside A's zone
    under the route reward, and less under the paper's: the trap the learned policies found."""
    params = QuadrupedParams()
    a, b = np.asarray(params.goal_a), np.asarray(params.goal_b)
    leg = float(np.linalg.norm(b - a))
    at_a = np.stack([a, a])
    for route, jump in ((1.0, 0.0), (0.0, leg)):
        p = params.replace(route_reward=route)
        before = _episode_return(p, at_a[:1], [0.0], [0.0], [0.0])
        after = _episode_return(p, at_a[:1], [1.0], [0.0], [0.0])
        assert abs(before - after - jump) < 1e-4, (route, before, after)
    length, walk = params.episode_length, int(np.ceil(leg / (qm.VX_STAR * 0.02)))
    path = a + np.minimum(np.arange(length) / walk, 1.0)[:, None] * (b - a)
    phase = np.where(np.arange(length) == 0, 0.0, np.where(np.arange(length) <= walk, 1.0, 2.0))
    picked = (np.arange(length) == 0).astype(np.float32)
    delivered = (np.arange(length) == walk).astype(np.float32)
    edge = np.tile(a + np.array([params.zone_radius + 0.01, 0.0]), (length, 1))
    zeros = np.zeros(length, np.float32)
    for route, delivery_wins in ((1.0, True), (0.0, False)):
        p = params.replace(route_reward=route)
        deliver = _episode_return(p, path, phase, picked, delivered)
        loiter = _episode_return(p, edge, zeros, zeros, zeros)
        assert (deliver > loiter) == delivery_wins, (route, deliver, loiter)
