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
