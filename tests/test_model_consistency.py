"""Closed form vs Drake vs Pinocchio: at 1000 seeded random states, over a 2 s simulation, and able to fail."""

from __future__ import annotations

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.consistency import MODEL_TOLERANCE, block_errors, check_model, compare, evaluate_all, random_states
from pulley_verify.dynamics import MODEL_TERMS, ClosedFormModel, hover_input
from pulley_verify.multibody import DrakeModel
from pulley_verify.multibody.drake_simulation import simulate_open_loop

TOLERANCE = MODEL_TOLERANCE  # relative, per block of xdot (see consistency.RELATIVE_FLOOR), as check-model judges


@pytest.fixture(scope="module")
def report(params):
    return check_model(params, n=1000, seed=0)


def test_every_pair_agrees_at_1000_random_states(report):
    for pair, table in report.errors.items():
        for block, errors in table.items():
            assert errors["max_rel_err"] < TOLERANCE, (pair, block, errors)
    assert set(report.errors) == {"closed_form_vs_drake", "closed_form_vs_pinocchio", "drake_vs_pinocchio"}


def test_random_states_cover_the_required_ranges(params):
    xs, _ = random_states(params, 1000, seed=0)
    cable_angle = np.degrees(np.arccos(-xs[:, S.P.start + 2]))
    tilt = np.degrees(S.tilt_angle(xs))
    assert 55 < cable_angle.max() <= 60 + 1e-9 and 55 < tilt.max() <= 60 + 1e-9
    assert np.max(np.abs(np.einsum("ij,ij->i", xs[:, S.OMEGA], xs[:, S.P]))) < 1e-12
    assert xs[:, S.L].min() >= 0.3 and xs[:, S.L].max() <= 1.5


@pytest.mark.parametrize("name", ["drake_model", "pinocchio_model"])
def test_state_maps_round_trip(params, request, name):
    model = request.getfixturevalue(name)
    xs, _ = random_states(params, 200, seed=11)
    for x in xs:
        back = model.from_qv(*model.to_qv(x))
        np.testing.assert_allclose(back, x, atol=1e-12, rtol=0)


@pytest.mark.parametrize(("omit", "flip"), [((term,), ()) for term in MODEL_TERMS] + [((), ("pulley_reaction",)),
                                                                                       ((), ("cable_coriolis",))])
def test_a_broken_model_is_detected(params, drake_model, omit, flip):
    """Each dropped term or flipped sign makes the closed form disagree with Drake far beyond the tolerance."""
    xs, us = random_states(params, 50, seed=5)
    broken = ClosedFormModel(params, omit=omit, flip=flip)
    results, _ = evaluate_all(params, xs, us, {"closed_form": broken, "drake": drake_model})
    worst = compare(results)["closed_form_vs_drake"]["overall"]["max_rel_err"]
    assert worst > 1e-3


def test_block_errors_are_relative_with_a_floor():
    a, b = np.zeros(S.NX), np.zeros(S.NX)
    a[S.L], b[S.L] = 2.0, 2.0 + 2e-6
    a[S.LDOT], b[S.LDOT] = 1e-5, 1e-5 + 1e-12  # below the floor 1e-3: compared against the floor
    errors = block_errors(a, b)
    assert errors["L"][1] == pytest.approx(1e-6, rel=1e-5) and errors["x_L"] == (0.0, 0.0)
    assert errors["Ldot"][1] == pytest.approx(1e-9, rel=1e-3)


def _smooth_input(params):
    u_hover = hover_input(params)

    def u_of_t(t: float) -> np.ndarray:
        u = u_hover.copy()
        u[S.THRUST] *= 1.0 + 0.05 * np.sin(2.0 * t)
        u[S.MOMENT] += [0.002 * np.sin(3.0 * t), 0.002 * np.sin(2.5 * t + 0.4), 0.001 * np.sin(t)]
        u[S.TAU] += 0.003 * np.sin(1.7 * t)
        return u

    return u_of_t


def test_two_second_simulation_agrees_with_drake_simulator(params, closed_form):
    """RK4 of the closed form (1 ms) and Drake's error-controlled Simulator stay within 1e-6 over 2 s."""
    u_of_t = _smooth_input(params)
    x0 = S.hanging_state([0.0, 0.0, 1.0], 1.0)
    x0[S.V_L] = [0.4, -0.2, 0.1]
    x0[S.LDOT] = -0.1
    dt, steps = 1e-3, 2000
    xs = np.empty((steps + 1, S.NX))
    xs[0] = x = x0
    for k in range(steps):
        t = k * dt
        k1 = closed_form.xdot(x, u_of_t(t))
        k2 = closed_form.xdot(x + dt / 2 * k1, u_of_t(t + dt / 2))
        k3 = closed_form.xdot(x + dt / 2 * k2, u_of_t(t + dt / 2))
        k4 = closed_form.xdot(x + dt * k3, u_of_t(t + dt))
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs[k + 1] = x
    times = np.arange(steps + 1) * dt
    drake_states = simulate_open_loop(DrakeModel(params), u_of_t, x0, times[::50], accuracy=1e-11)
    moved = xs[-1] - x0
    assert np.linalg.norm(moved[S.X_L]) > 0.5 and abs(moved[S.L]) > 0.05  # a non-trivial motion
    assert np.degrees(S.tilt_angle(xs)).max() > 2.0
    assert np.max(np.abs(drake_states - xs[::50])) < 1e-6
