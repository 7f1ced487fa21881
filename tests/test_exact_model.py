"""The exact rotor model: its hanging equilibrium, its cross-check against multibody models with a rotating pulley
body (Drake and Pinocchio, the coupler eliminated by the velocity map), and that the check can fail."""

from __future__ import annotations

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.consistency import (
    check_model,
    compare,
    evaluate_all,
    hifi_agreement,
    random_disturbances,
    random_states,
)
from pulley_verify.dynamics import ClosedFormModel, hover_input
from pulley_verify.multibody.rotor_model import RotorDrakeModel, RotorPinocchioModel

TOLERANCE = 1e-9  # relative, per block of xdot, as for (1)-(6)


def test_exact_model_agrees_with_drake_and_pinocchio_rotor_bodies(params):
    report = check_model(params, n=300, seed=4, dynamics="exact")
    for pair, table in report.errors.items():
        for block, errors in table.items():
            assert errors["max_rel_err"] < TOLERANCE, (pair, block, errors)
    assert report.dynamics == "exact"


def test_the_paper_model_fails_the_rotor_body_check(params):
    """The paper's (5)-(6) against the rotor bodies: the reaction torque and the rotor terms show up."""
    xs, us = random_states(params, 20, seed=2)
    models = {"closed_form": ClosedFormModel(params), "drake": RotorDrakeModel(params),
              "pinocchio": RotorPinocchioModel(params)}
    errors = compare(evaluate_all(params, xs, us, models, random_disturbances(20, 2))[0])
    assert errors["closed_form_vs_drake"]["Omega"]["max_rel_err"] > 1e-3
    assert errors["drake_vs_pinocchio"]["overall"]["max_rel_err"] < TOLERANCE


@pytest.mark.parametrize("d", [np.zeros(S.ND), np.array([0.0, 0.0, -0.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
                               np.array([0.0, 0.0, 0.6, 0.02, -0.05, 0.01, 0.004, 0.0, 0.0]),
                               np.array([0.0, 0.0, 0.3, 0.01, 0.02, -0.01, 0.002, np.log(0.6), np.log(3.0)])])
def test_hanging_still_is_an_equilibrium_with_the_offset_free_target(params, d):
    for dynamics in ("paper", "exact"):
        x = S.hanging_state([0.3, -1.0, 1.2], 0.8, yaw=0.4)
        u = hover_input(params, dynamics, d)
        assert np.max(np.abs(ClosedFormModel(params, dynamics=dynamics).xdot(x, u, d))) < 1e-12
    assert np.all(hover_input(params, "exact")[S.MOMENT] == 0.0)  # the motor's reaction is internal


@pytest.mark.slow
def test_hifi_plant_agrees_with_the_exact_model_within_its_discretization_error(params):
    """Step replay of the exact model against the hifi plant (SAP, 1 ms): every interval's difference is within
    3x the plant's own discretization error (measured by halving its step; first order: about 2x), per block, and the
    paper's model misses by far more (the motor's reaction torque on the attitude)."""
    report = hifi_agreement(params, duration=0.6)
    for block in S.STATE_BLOCKS:
        assert report.exact[block] <= 3.0 * report.discretization[block] + 1e-12, block
    assert report.paper["Omega"] > 1e4 * report.exact["Omega"]
    assert report.paper["Phi"] > 1e2 * report.exact["Phi"]


@pytest.mark.slow
def test_verify_tension_of_a_hifi_run_is_drakes_cable_force(params):
    """verify judges a drake-hifi run's tension by the exact model with the plant's parameters: that is the force
    Drake's discrete plant puts on the load, m_L (dv_L/h + g e3) along -p, to its discretization error (the median
    difference halves with the time step); the paper's (6) is off by a constant that does not."""
    from pulley_verify.consistency import smooth_inputs
    from pulley_verify.dynamics import build_tension
    from pulley_verify.multibody.drake_plant import HifiPlant

    medians = {}
    for step in (1e-3, 5e-4):
        plant = HifiPlant(params, 0.06, step)
        x = S.hanging_state([0.0, 0.0, 1.0], 0.9)
        us = smooth_inputs(params, 0.06 * np.arange(10))
        errors = {"exact": [], "paper": []}
        for k in range(10):
            fine = np.vstack([x[None], plant.advance(x, us[k])])
            acceleration = np.diff(fine[:, S.V_L], axis=0) / step
            drake = -params.m_L * np.sum(fine[1:, S.P] * (acceleration + params.g * S.E3), axis=1)
            for name in errors:
                model = build_tension(params, dynamics=name).map(len(drake))
                errors[name].append(np.abs(drake - np.asarray(model(fine[1:].T, us[k])).ravel())[1:])
            x = S.project_cable(fine[-1])
        medians[step] = {name: float(np.median(np.concatenate(e))) for name, e in errors.items()}
    assert medians[1e-3]["exact"] < 1e-4
    assert medians[5e-4]["exact"] < 0.6 * medians[1e-3]["exact"]
    assert medians[5e-4]["paper"] > 5.0 * medians[5e-4]["exact"]


@pytest.mark.parametrize("dynamics", ["paper", "exact"])
def test_the_parameter_entries_are_the_model_built_with_those_parameters(params, dynamics):
    """d's entries mu and nu fly the model with the load mass m_L exp(mu) and the pulley inertia I_p exp(nu), at
    seeded random states, inputs and external disturbances (that model is itself cross-checked against Drake and
    Pinocchio); the multibody models, whose load mass and pulley inertia are parameters, refuse them."""
    xs, us = random_states(params, 30, seed=6)
    ds = random_disturbances(30, 6)
    model = ClosedFormModel(params, dynamics=dynamics)
    for mu, nu in ((np.log(0.5), 0.0), (np.log(1.6), np.log(0.25)), (0.0, np.log(8.0))):
        other = ClosedFormModel(params.replace(m_L=params.m_L * np.exp(mu), I_p=params.I_p * np.exp(nu)),
                                dynamics=dynamics)
        for x, u, d in zip(xs, us, ds, strict=True):
            with_parameters = d.copy()
            with_parameters[S.D_PARAMETERS] = mu, nu
            np.testing.assert_allclose(model.xdot(x, u, with_parameters), other.xdot(x, u, d), rtol=1e-12,
                                       atol=1e-12)
    for entry in (S.D_LOAD_MASS, S.D_PULLEY_INERTIA):
        d = np.zeros(S.ND)
        d[entry] = 0.1
        for multibody in (RotorDrakeModel(params), RotorPinocchioModel(params)):
            with pytest.raises(ValueError, match="load-mass or pulley-inertia"):
                multibody.xdot(xs[0], us[0], d)
