"""The OCP solvers: every QP solution meets its KKT conditions; RTI iterated to convergence equals the full SQP."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from pulley_verify import state as S
from pulley_verify.ocp import FullSqpSolver, RtiSolver, StepStats
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario

TESTS = Path(__file__).resolve().parent / "scenarios"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=20, dt=0.12)


def kkt_residuals(qp, data, result):
    p_data, q, a_data, b = data
    upper = qp.P_map.matrix_from_data(p_data)
    hessian = upper + sp.triu(upper, k=1).T
    a = qp.A_map.matrix_from_data(a_data)
    x, z = result.dz, result.y
    s = b - a @ x
    scale = 1.0 + max(np.max(np.abs(q)), np.max(np.abs(b)))
    stationarity = np.max(np.abs(hessian @ x + q + a.T @ z)) / scale
    equality = np.max(np.abs(s[:qp.n_eq])) / scale
    ineq_s, ineq_z = s[qp.n_eq:], z[qp.n_eq:]
    sign = min(ineq_s.min(), ineq_z.min()) / scale
    complementarity = abs(ineq_s @ ineq_z) / scale
    return stationarity, equality, sign, complementarity


def test_each_qp_solution_meets_its_kkt_conditions(params, scenario):
    solver = RtiSolver(params, scenario)
    x = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    tol = 10 * scenario.solver.qp_tolerance
    active_bounds = 0
    for k in range(8):  # the first steps from hover, where the bounds on moment and tilt are active
        _u, stats = solver.step(x, k * scenario.horizon.dt)
        assert not stats.fault and stats.qp_status == "Solved"
        qp_result = solver.qp.solve(solver.last_qp_data)  # the same data again, for the multipliers
        stationarity, equality, sign, complementarity = kkt_residuals(solver.qp, solver.last_qp_data, qp_result)
        assert stationarity < tol and equality < tol and sign > -tol and complementarity < tol
        active_bounds += int(np.sum(qp_result.y[solver.qp.n_eq:] > 1e-3))
        x = solver.solution.xs[1]
    assert active_bounds > 0  # the check covered active inequality constraints too


def test_rti_iterated_to_convergence_equals_full_sqp(params):
    """Free flight (a unique solution): both reach the same point from the same start."""
    scenario = load_scenario(TESTS / "free_flight.toml").with_horizon(N=20, dt=0.12)
    x0 = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    rti = RtiSolver(params, scenario).converge(x0, 0.0, tol=1e-11)
    sqp = FullSqpSolver(params, scenario, tol=1e-11, max_iter=200)
    full = sqp.solve_nlp(x0, 0.0, StepStats())
    assert np.max(np.abs(rti.xs - full.xs)) < 1e-6
    assert np.max(np.abs(rti.us - full.us)) < 1e-6
    assert np.max(np.abs(sqp.ocp.defects(full.xs, full.us))) < 1e-8  # a feasible point of the NLP
    assert np.max(np.abs(full.xs[-1, S.X_L] - x0[S.X_L])) > 0.3  # the solution moves: not a trivial fixed point


def test_full_sqp_solution_is_a_fixed_point_of_rti(params, scenario):
    """With a tunnel the NLP is non-convex (the two may find different local minima from hover); the full SQP's
    solution must still be a stationary point that RTI iterations do not leave."""
    x0 = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    full = FullSqpSolver(params, scenario, tol=1e-11, max_iter=200).solve_nlp(x0, 0.0, StepStats())
    rti = RtiSolver(params, scenario)
    rti.iterate = full.copy()
    again = rti.converge(x0, 0.0, tol=1e-11)
    assert np.max(np.abs(again.xs - full.xs)) < 1e-6 and np.max(np.abs(again.us - full.us)) < 1e-6


def test_a_non_finite_measurement_falls_back_on_the_shifted_plan(params, scenario):
    solver = RtiSolver(params, scenario)
    x = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    solver.step(x, 0.0)
    planned = solver.iterate.us[0].copy()
    bad = x.copy()
    bad[S.V_L] = np.nan
    u, stats = solver.step(bad, scenario.horizon.dt)
    assert stats.fault == "measured state is not finite"
    np.testing.assert_array_equal(u, planned)
