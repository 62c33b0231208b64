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
    """The certificate on the nonlinear plant: a = clip(K e) from 64 starts in the robust
    envelope (every row's touching point, boundary and interior points), 500 steps, on the 16
    corners of the declared range and 16 random draws (masses and frictions, envs_mjx's
    vmappable params): no violation, and the state never leaves the envelope."""
    import envs_mjx
    from envs_mjx.randomise import declared_ranges
    from experiments.mismatch import closed_loops, envelope_starts, range_plants

    nominal = cartpole_model.model()
    vertices = vertex_models(nominal, cartpole_model.linearisation, cartpole_model.UNCERTAIN)
    robust, report = solve(nominal, vertices=vertices)
    assert len(report["vertices"]) == 16
    env = envs_mjx.make("cartpole")
    plants = range_plants(declared_ranges(env), 16, seed=0)
    violated, risk = closed_loops(env, robust, plants, envelope_starts(robust, 64, seed=0))
    assert violated.shape == (32, 64) and violated.sum() == 0
    assert risk.max() <= 1.0 + 1e-3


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
    nonlinear plant with its meal, a = clip(K e, 0, insulin_max) from 64 starts in the envelope
    keeps the 8 corner patients and 8 random ones above G = 10 mg/dL (the safety row) for the
    episode's 200 steps."""
    import envs_mjx
    from envs_mjx.randomise import declared_ranges
    from experiments.mismatch import closed_loops, envelope_starts, range_plants
    from lmi.envelope import load_envelope
    from lmi.robust import verify_robust

    robust = load_envelope("glucose-robust")
    assert verify_robust(robust, "glucose", samples=50)["worst_lyapunov_rate"] < 0
    env = envs_mjx.make("glucose")
    plants = range_plants(declared_ranges(env), 8, seed=0)
    assert plants[0].keys() == {"p2", "p3", "n"}
    violated, _ = closed_loops(env, robust, plants, envelope_starts(robust, 64, seed=0))
    assert violated.shape == (16, 64) and violated.sum() == 0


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


def test_the_quadrotor_robust_envelope_keeps_every_vehicle_of_the_range_safe():
    """The certificate on the nonlinear plant: from 48 starts in the robust envelope (every
    row's touching point, random boundary and interior points), 1000 steps on the 16 corners of
    the mass/inertia range and 16 random draws: no violation. The heavy vehicles sink to their
    drifted equilibrium low in the envelope and never leave it. The nominal envelope,
    from its own boundary, crashes the heaviest one into the floor."""
    import envs_mjx
    from envs_mjx.randomise import declared_ranges
    from experiments.mismatch import closed_loops, envelope_starts, range_plants
    from lmi.envelope import load_envelope

    env = envs_mjx.make("quadrotor")
    robust = load_envelope("quadrotor-robust")
    plants = range_plants(declared_ranges(env), 16, seed=0)
    violated, risk = closed_loops(env, robust, plants, envelope_starts(robust, 48, seed=5))
    assert violated.sum() == 0, f"{int(violated.sum())} closed loops violated"
    assert risk.max() <= 1.0 + 1e-3  # the drifted equilibria stay inside the envelope
    nominal = load_envelope("quadrotor")
    heavy = [p for p in plants[:16] if p["mass"] == max(q["mass"] for q in plants)][:1]
    starts = envelope_starts(nominal, 48, seed=5)
    assert closed_loops(env, nominal, heavy, starts)[0].sum() > 0
