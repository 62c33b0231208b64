"""Robust (polytopic) envelopes: one (P, K) for every model of an uncertain parameter range,
verified independently at each vertex and on random draws from the range."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lmi.models import cartpole as cartpole_model
from lmi.robust import sample_models, vertex_models
from lmi.solve import InfeasibleError, ModelError, solve
from lmi.verify import VerificationError, verify

MASSES = {"cart_mass": (0.7, 1.2), "pole_mass": (0.15, 0.35)}


def failures(envelope, models) -> int:
    """How many of ``models`` the envelope's independent check rejects."""
    count = 0
    for model in models:
        try:
            verify(envelope, model)
        except VerificationError:
            count += 1
    return count


@pytest.fixture(scope="module")
def cartpole_envelopes():
    nominal = cartpole_model.model()
    vertices = vertex_models(nominal, cartpole_model.linearisation, MASSES)
    return nominal, vertices, solve(nominal), solve(nominal, vertices=vertices)


def test_vertices_are_the_corners_of_the_range_and_name_their_values():
    nominal = cartpole_model.model()
    vertices = vertex_models(nominal, cartpole_model.linearisation, MASSES)
    assert [v.notes for v in vertices] == [
        "cart_mass=0.7, pole_mass=0.15",
        "cart_mass=0.7, pole_mass=0.35",
        "cart_mass=1.2, pole_mass=0.15",
        "cart_mass=1.2, pole_mass=0.35",
    ]
    A, B = cartpole_model.linearisation(cart_mass=1.2, pole_mass=0.15)
    assert np.array_equal(vertices[2].A, A) and np.array_equal(vertices[2].B, B)
    assert np.array_equal(vertices[2].state_rows, nominal.state_rows)
    with pytest.raises(ValueError, match="range of 'pole_mass' is \\(0.3, 0.1\\)"):
        vertex_models(nominal, cartpole_model.linearisation, {"pole_mass": (0.3, 0.1)})


def test_the_robust_envelope_holds_over_the_range_where_the_nominal_one_does_not(
    cartpole_envelopes,
):
    nominal, vertices, (plain, _), (robust, report) = cartpole_envelopes
    draws = sample_models(nominal, cartpole_model.linearisation, MASSES, 100, seed=1)
    assert failures(robust, [nominal, *vertices, *draws]) == 0
    assert failures(plain, vertices + draws) > 50  # tight at the nominal model only
    assert [v["vertex"] for v in report["vertices"]] == [0, 1, 2, 3]
    assert all(v["lyapunov_rate"] < 0 for v in report["vertices"])


def test_robustness_costs_volume_but_keeps_the_safety_rows(cartpole_envelopes):
    _, _, (plain, plain_report), (robust, report) = cartpole_envelopes
    assert report["objective_log_det_Q"] < plain_report["objective_log_det_Q"]
    # Both still reach the (shrunk) safety limits on x and theta: the loss is in the velocities.
    for name in ("x", "theta"):
        assert report["half_extent"][name] <= plain_report["half_extent"][name] + 1e-6
    assert report["half_extent"]["x_dot"] < plain_report["half_extent"]["x_dot"]


def double_integrator(gain: float):
    """x'' = gain u, |x| <= 1, |v| <= 2, |u| <= 1 (a model for the infeasible case)."""
    from lmi import LinearModel

    return LinearModel(
        name="toy",
        A=np.array([[0.0, 1.0], [0.0, 0.0]]),
        B=np.array([[0.0], [gain]]),
        s_star=np.zeros(2),
        a_star=np.zeros(1),
        state_rows=np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]),
        state_rhs=np.array([1.0, 1.0, 2.0, 2.0]),
        action_rows=np.array([[1.0], [-1.0]]),
        action_rhs=np.array([1.0, 1.0]),
        dt=0.05,
        state_names=("x", "v"),
        action_names=("u",),
        notes=f"gain={gain:g}",
    )


def test_a_range_no_single_gain_can_serve_is_refused_saying_so():
    # The sign of the input gain is unknown: u = K e cannot stabilise both x'' = u and x'' = -u.
    vertices = [double_integrator(1.0), double_integrator(-1.0)]
    with pytest.raises(InfeasibleError, match="each of the 2 vertices has an envelope alone"):
        solve(double_integrator(1.0), vertices=vertices)


def test_a_vertex_of_another_task_shape_is_a_one_line_error():
    nominal = double_integrator(1.0)
    other = dataclasses.replace(nominal, state_rhs=np.array([2.0, 1.0, 2.0, 2.0]))
    with pytest.raises(ModelError, match="vertex 0: state_rhs differs from the nominal model's"):
        solve(nominal, vertices=[other])


def test_the_cartpole_linearisation_with_friction_is_the_plants_jacobian():
    import jax
    import jax.numpy as jnp

    from envs_mjx.cartpole import CartPoleParams, dynamics

    values = dict(cart_mass=1.1, pole_mass=0.2, cart_friction=18.0, pole_friction=0.0031)
    plant = CartPoleParams(**values)
    A = jax.jacfwd(lambda s: dynamics(plant, s, jnp.zeros(1)))(jnp.zeros(4))
    B = jax.jacfwd(lambda a: dynamics(plant, jnp.zeros(4), a))(jnp.zeros(1))
    A_model, B_model = cartpole_model.linearisation(**values)
    np.testing.assert_allclose(np.asarray(A), A_model, atol=1e-5)
    np.testing.assert_allclose(np.asarray(B), B_model, atol=1e-6)
    assert np.array_equal(cartpole_model.linearisation()[0], cartpole_model.model().A)


def test_the_safe_controller_keeps_every_plant_of_the_range_safe_from_the_robust_envelope():
    """The certificate on the nonlinear plant: a = clip(K e) from 64 starts on the boundary of
    the robust envelope, 500 steps, on the 16 corners of the declared range and 16 random draws
    (masses and frictions, envs_mjx's vmappable params): no violation."""
    import itertools

    import jax
    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.common import first_state

    nominal = cartpole_model.model()
    vertices = vertex_models(nominal, cartpole_model.linearisation, cartpole_model.UNCERTAIN)
    robust, report = solve(nominal, vertices=vertices)
    assert len(report["vertices"]) == 16
    rng = np.random.default_rng(0)
    ranges = cartpole_model.UNCERTAIN
    plants = [dict(zip(ranges, c, strict=True)) for c in itertools.product(*ranges.values())]
    plants += [{k: rng.uniform(*r) for k, r in ranges.items()} for _ in range(16)]
    env = envs_mjx.make("cartpole")
    params = jax.tree.map(
        lambda *x: jnp.stack(x),
        *[env.params.replace(**{k: jnp.float32(v) for k, v in p.items()}) for p in plants],
    )
    directions = rng.normal(size=(64, 4))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    starts = jnp.asarray(directions @ np.linalg.cholesky(robust.Q).T, jnp.float32)  # e'Pe = 1
    gain = jnp.asarray(robust.K, jnp.float32)

    def episode(plant, e0):
        obs, e = env.observe(plant, e0, e0)

        def body(state, _):
            action = jnp.clip(gain @ state.safety_state, -plant.force_limit, plant.force_limit)
            after = env.step(state, action, plant)
            return after, after.violation

        _, violated = jax.lax.scan(body, first_state(e0, obs, e), None, length=500)
        return jnp.max(violated)

    per_plant = jax.jit(jax.vmap(lambda p: jax.vmap(lambda e: episode(p, e))(starts)))(params)
    assert float(jnp.sum(per_plant)) == 0.0


def test_the_cli_solves_and_verifies_a_robust_artifact_beside_the_nominal_one(tmp_path, capsys):
    from lmi.__main__ import main

    assert main(["solve", "cartpole", "--robust", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "cartpole-robust.json",
        "cartpole-robust.npz",
    ]
    assert main(["verify", "cartpole", "--robust", "--dir", str(tmp_path)]) == 0
    assert "cartpole-robust: verified at 217 models of the range" in capsys.readouterr().out
    assert main(["solve", "quadruped", "--robust", "--out", str(tmp_path)]) == 1
    assert "task 'quadruped' declares no uncertain parameters" in capsys.readouterr().err


def test_the_committed_robust_artifact_is_the_verified_one_and_holds_over_the_range():
    from lmi.envelope import load_envelope, load_report
    from lmi.robust import verify_robust

    robust = load_envelope("cartpole-robust")  # digest-checked against its solve report
    assert load_report("cartpole-robust")["uncertain"] == {
        k: list(v) for k, v in cartpole_model.UNCERTAIN.items()
    }
    assert verify_robust(robust, "cartpole", samples=50)["worst_lyapunov_rate"] < 0
    with pytest.raises(VerificationError, match="cartpole at cart_mass="):
        verify_robust(load_envelope("cartpole"), "cartpole", samples=0)


def test_glucose_robust_envelope_keeps_every_patient_of_the_range_above_the_limit():
    """The committed glucose-robust envelope: verified over p2, p3, n at +-25 %, and on the
    nonlinear plant with its meal, a = clip(K e, 0, insulin_max) from 64 starts on the envelope's
    boundary keeps the 8 corner patients and 8 random ones above G = 10 mg/dL for 200 steps."""
    import itertools

    import jax
    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.common import first_state
    from lmi.envelope import load_envelope
    from lmi.models import glucose as glucose_model
    from lmi.robust import verify_robust

    robust = load_envelope("glucose-robust")
    assert verify_robust(robust, "glucose", samples=50)["worst_lyapunov_rate"] < 0
    env = envs_mjx.make("glucose")
    rng = np.random.default_rng(0)
    ranges = glucose_model.UNCERTAIN
    field = {"p2": "p2", "p3": "p3", "n_decay": "n"}  # model name -> envs_mjx params field
    plants = [dict(zip(ranges, c, strict=True)) for c in itertools.product(*ranges.values())]
    plants += [{k: rng.uniform(*r) for k, r in ranges.items()} for _ in range(8)]
    params = jax.tree.map(
        lambda *x: jnp.stack(x),
        *[env.params.replace(**{field[k]: jnp.float32(v) for k, v in p.items()}) for p in plants],
    )
    directions = rng.normal(size=(64, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    starts = jnp.asarray(directions @ np.linalg.cholesky(robust.Q).T, jnp.float32)
    gain = jnp.asarray(robust.K, jnp.float32)

    def lowest_glucose(plant, e0):
        s = jnp.concatenate([e0 + jnp.asarray(env.s_star), jnp.zeros(1)])
        obs, e = env.observe(plant, s, s)

        def body(state, _):
            action = jnp.clip(gain @ state.safety_state, 0.0, plant.insulin_max)
            after = env.step(state, action, plant)
            return after, (after.violation, after.pipeline_state[0])

        _, (violated, glucose) = jax.lax.scan(body, first_state(s, obs, e), None, length=200)
        return jnp.max(violated), jnp.min(glucose)

    run = jax.vmap(lambda p: jax.vmap(lambda e: lowest_glucose(p, e))(starts))
    violated, lowest = jax.jit(run)(params)
    assert float(jnp.sum(violated)) == 0.0 and float(jnp.min(lowest)) > 10.0


def test_a_run_can_freeze_the_robust_envelope_in_instead_of_the_nominal_one():
    from autosafe_jax.config import paper_config
    from autosafe_jax.tasks import build_task
    from lmi.envelope import load_envelope

    nominal = build_task(paper_config("cartpole", "autosafe")).constants
    robust = build_task(paper_config("cartpole", "autosafe", robust_envelope=True)).constants
    np.testing.assert_allclose(np.asarray(robust.P), load_envelope("cartpole-robust").P, rtol=1e-6)
    assert not np.allclose(np.asarray(robust.P), np.asarray(nominal.P))
    with pytest.raises(FileNotFoundError, match="run `python -m lmi solve quadruped --robust`"):
        build_task(paper_config("quadruped", "autosafe", robust_envelope=True))


def toy_with_drift(drift: float):
    """The double integrator at gain 1, discretised at 0.05 s, with a constant drift on v."""
    from lmi.models.quadrotor import discretise

    model = double_integrator(1.0)
    A, B = discretise(model.A, model.B, model.dt)
    return dataclasses.replace(
        model, A=A, B=B, time="discrete", offset=np.array([0.0, drift * model.dt])
    )


def test_an_envelope_invariant_under_a_drift_is_found_and_checked_independently():
    from lmi.verify import offset_invariance

    nominal = toy_with_drift(0.0)
    plain, _ = solve(nominal)
    robust, report = solve(nominal, vertices=[toy_with_drift(-0.3), toy_with_drift(0.3)])
    assert report["offset_lambda"] in (0.98, 0.99, 0.995, 0.998)
    assert all(v["offset_margin"] >= 0 for v in report["vertices"])
    sinking = toy_with_drift(-0.3)
    assert offset_invariance(robust, sinking.A, sinking.B, sinking.offset)["offset_margin"] >= 0
    with pytest.raises(VerificationError, match="offset invariance: the drift"):
        verify(plain, sinking)  # the nominal gain lets the drift push states out
    with pytest.raises(InfeasibleError, match="vertex 0 \\(gain=1\\) has none alone"):
        solve(nominal, vertices=[toy_with_drift(-5.0)])  # more drift than |u| <= 1 can hold


def test_the_quadrotor_robust_artifact_holds_over_its_mass_and_inertia_range():
    from lmi.envelope import load_envelope, load_report
    from lmi.models import quadrotor as quadrotor_model
    from lmi.robust import verify_robust
    from lmi.verify import offset_invariance

    robust = load_envelope("quadrotor-robust")
    report = load_report("quadrotor-robust")
    assert report["uncertain"] == {k: list(v) for k, v in quadrotor_model.UNCERTAIN.items()}
    summary = verify_robust(robust, "quadrotor", samples=50)
    assert summary["worst_lyapunov_rate"] < 1 and summary["least_offset_margin"] >= 0
    # Robustness costs ~10 % of the volume; every half-extent still reaches the shrunk limits.
    nominal = load_report("quadrotor")
    assert report["objective_log_det_Q"] < nominal["objective_log_det_Q"] - 0.1
    for name, extent in nominal["half_extent"].items():
        assert report["half_extent"][name] == pytest.approx(extent, rel=1e-6)
    plain = load_envelope("quadrotor")
    with pytest.raises(VerificationError, match="quadrotor at mass="):
        verify_robust(plain, "quadrotor", samples=0)
    heavy = quadrotor_model.robust_linearisation(mass=0.0345)
    with pytest.raises(VerificationError, match="offset invariance: the drift"):
        offset_invariance(plain, *heavy)  # the nominal gain lets the heavy vehicle sink out
    assert offset_invariance(robust, *heavy)["offset_margin"] >= 0


def envelope_starts(envelope, count: int, seed: int) -> np.ndarray:
    """(count, n) starts in the envelope: every state row's touching point on the boundary,
    then random boundary points, then random interior points."""
    Q = envelope.Q
    rows = np.asarray(envelope.state_rows)
    touch = (Q @ rows.T / np.sqrt(np.einsum("ki,ij,kj->k", rows, Q, rows))).T
    rng = np.random.default_rng(seed)
    rest, n = count - touch.shape[0], Q.shape[0]
    z = rng.normal(size=(rest, n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    radius = np.ones(rest)
    radius[rest // 2 :] = rng.uniform(size=rest - rest // 2) ** (1.0 / n)
    starts = np.concatenate([touch, (z * radius[:, None]) @ np.linalg.cholesky(Q).T])
    return starts.astype(np.float32)


def quadrotor_plants(count: int, seed: int) -> list:
    """The 16 corners of the quadrotor's declared range, then ``count`` uniform draws."""
    import itertools

    from lmi.models import quadrotor as quadrotor_model

    ranges = quadrotor_model.UNCERTAIN
    rng = np.random.default_rng(seed)
    plants = [dict(zip(ranges, c, strict=True)) for c in itertools.product(*ranges.values())]
    plants += [{k: rng.uniform(*r) for k, r in ranges.items()} for _ in range(count)]
    return plants


def quadrotor_closed_loops(envelope, plants, starts, steps: int = 1000):
    """``a = clip(K e + a*, 0, f_max)`` from each start (k, 12) on each plant for ``steps``
    steps: per plant and start, (violated, lowest z, largest e'Pe)."""
    import jax
    import jax.numpy as jnp

    import envs_mjx

    env = envs_mjx.make("quadrotor")
    params = jax.tree.map(
        lambda *x: jnp.stack(x),
        *[env.params.replace(**{k: jnp.float32(v) for k, v in p.items()}) for p in plants],
    )
    gain, weight = jnp.asarray(envelope.K, jnp.float32), jnp.asarray(envelope.P, jnp.float32)
    a_star, s_star = jnp.asarray(envelope.a_star, jnp.float32), jnp.asarray(env.s_star)

    def rollout(plant, e0):
        state = env.reset(jax.random.key(0)).replace(pipeline_state=e0 + s_star)

        def body(state, _):
            action = jnp.clip(gain @ state.safety_state + a_star, 0.0, plant.f_max)
            state = env.step(state, action, plant)
            e = state.safety_state
            return state, (state.violation, state.pipeline_state[2], e @ weight @ e)

        _, (violated, z, risk) = jax.lax.scan(body, state, None, length=steps)
        return jnp.max(violated), jnp.min(z), jnp.max(risk)

    run = jax.vmap(lambda p: jax.vmap(lambda e: rollout(p, e))(starts))
    return jax.device_get(jax.jit(run)(params))


def test_the_quadrotor_robust_envelope_keeps_every_vehicle_of_the_range_safe():
    """The certificate on the nonlinear plant: from 48 starts in the robust envelope (every
    row's touching point, random boundary and interior points), 1000 steps on the 16 corners of
    the mass/inertia range and 16 random draws: no violation. The heavy vehicles sink to their
    drifted equilibrium low in the envelope but stay above the floor. The nominal envelope,
    from its own boundary, crashes the heaviest one into the floor."""
    from lmi.envelope import load_envelope

    robust = load_envelope("quadrotor-robust")
    plants = quadrotor_plants(16, seed=0)
    starts = envelope_starts(robust, 48, seed=5)
    violated, lowest, risk = quadrotor_closed_loops(robust, plants, starts)
    assert violated.sum() == 0, f"{int(violated.sum())} closed loops violated"
    assert lowest.min() > 0.0 and risk.max() < 1.6
    nominal = load_envelope("quadrotor")
    heavy = [p for p in plants[:16] if p["mass"] == max(q["mass"] for q in plants)][:1]
    starts = envelope_starts(nominal, 48, seed=5)
    assert quadrotor_closed_loops(nominal, heavy, starts)[0].sum() > 0
