"""The OCP solvers: every QP solution meets its KKT conditions; RTI iterated to convergence equals the full SQP."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.names import QP_BACKENDS
from pulley_verify.ocp import FullSqpSolver, RtiSolver, StepStats
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario

TESTS = Path(__file__).resolve().parent / "scenarios"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=20, dt=0.12)


def kkt_residuals(data, solution, soft, x_bounded):
    """Stationarity, equality, sign and complementarity residuals of a stage-wise QP solution (relative), written
    out from the QP's definition (`pulley_verify.ocp.backends.base`), independently of any backend's layout."""
    d, z = data, solution
    N = d.A.shape[0]
    dx, du, s = z.dxs, z.dus, z.slacks
    bounds_x = np.zeros_like(dx)
    bounds_x[1:, x_bounded] = z.x_upper - z.x_lower
    grad_x = np.einsum("kij,kj->ki", d.Q, dx) + d.q + bounds_x + np.einsum("kij,ki->kj", d.Gx, z.rows)
    grad_x[:N] += np.einsum("kij,ki->kj", d.S, du) + np.einsum("kij,ki->kj", d.A, z.dynamics)
    grad_x[1:] -= z.dynamics
    grad_u = (np.einsum("kij,kj->ki", d.R, du) + np.einsum("kij,kj->ki", d.S, dx[:N]) + d.r
              + np.einsum("kij,ki->kj", d.B, z.dynamics) + z.u_upper - z.u_lower
              + np.einsum("kij,ki->kj", d.Gu, z.rows[:N]))
    slack_price = soft.l1 + soft.l2 * s - z.rows  # the multipliers of s >= 0
    scale = 1.0 + max(np.abs(d.q).max(), np.abs(d.r).max(), np.abs(d.b).max())
    stationarity = max(np.abs(grad_x[1:]).max(), np.abs(grad_u).max()) / scale
    gaps = np.einsum("kij,kj->ki", d.A, dx[:N]) + np.einsum("kij,kj->ki", d.B, du) - dx[1:] + d.b
    equality = max(np.abs(gaps).max(), np.abs(dx[0] - d.x0).max()) / scale
    rows = d.g + np.einsum("kij,kj->ki", d.Gx, dx) - s
    rows[:N] += np.einsum("kij,kj->ki", d.Gu, du)
    margins = [d.u_high - du, du - d.u_low, d.x_high - dx[1:, x_bounded], dx[1:, x_bounded] - d.x_low, -rows, s]
    multipliers = [z.u_upper, z.u_lower, z.x_upper, z.x_lower, z.rows, slack_price]
    sign = min(min(m.min(initial=0.0) for m in margins), min(y.min(initial=0.0) for y in multipliers)) / scale
    complementarity = max(np.abs(m * y).max(initial=0.0) for m, y in zip(margins, multipliers, strict=True)) / scale
    return stationarity, equality, sign, complementarity


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_each_qp_solution_meets_its_kkt_conditions(params, scenario, backend):
    # a tight tilt bound, so that the first steps from hover reach it
    scenario = scenario.replace(solver=dataclasses.replace(scenario.solver, qp_backend=backend),
                                bounds=dataclasses.replace(scenario.bounds, tilt=0.1))
    solver = RtiSolver(params, scenario)
    x = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    tol = 10 * scenario.solver.qp_tolerance
    active_bounds = 0
    for k in range(8):  # the first steps from hover, where the bounds on moment and tilt are active
        _u, stats = solver.step(x, k * scenario.horizon.dt)
        assert not stats.fault and stats.qp_status == "Solved"
        qp_result = solver.qp.solve(solver.last_qp_data)  # the same data again, for the multipliers
        stationarity, equality, sign, complementarity = kkt_residuals(
            solver.last_qp_data, qp_result.solution, solver.qp.soft, solver.ocp.bounds.x_index)
        assert stationarity < tol and equality < tol and sign > -tol and complementarity < tol, (
            stationarity, equality, sign, complementarity)
        z = qp_result.solution
        active_bounds += int(np.sum(z.u_upper > 1e-3) + np.sum(z.u_lower > 1e-3) + np.sum(z.x_upper > 1e-3)
                             + np.sum(z.x_lower > 1e-3))
        x = solver.solution.xs[1]
    assert active_bounds > 0  # the check covered active inequality constraints too


def _tight(scenario):
    """The scenario with the full SQP's KKT tolerance at 1e-9."""
    return scenario.replace(solver=dataclasses.replace(scenario.solver, kkt_tolerance=1e-9))


def test_a_full_sqp_step_that_hits_its_iteration_limit_is_flagged(params, scenario):
    """Two SQP iterations cannot reach a KKT residual of 1e-14: every step says so (converged False, its residual
    over the tolerance), and the run's summary counts them."""
    from pulley_verify.mpc import run_mpc, summarize

    short = scenario.replace(duration=3 * scenario.horizon.dt,
                             solver=dataclasses.replace(scenario.solver, kkt_tolerance=1e-14))
    sqp = FullSqpSolver(params, short, max_iter=2)
    traj = run_mpc(params, short, solver_object=sqp)
    assert traj.kkt_residual.shape == (3,) and np.all(np.isfinite(traj.kkt_residual))
    summary = summarize(traj, params, short)
    assert summary.sqp_unconverged_steps == 3 and not traj.converged.any()
    assert np.all(traj.kkt_residual >= 1e-14) and np.all(traj.sqp_iterations == 2)
    assert summary.max_kkt_residual == pytest.approx(traj.kkt_residual.max())


def test_full_sqp_steps_converge_where_the_qps_accuracy_made_them_cycle(params):
    """fig4a at the default horizon with the rows' margin at 1.2 cm: its second full-SQP step (t = 0.06 s) cycled
    between three iterates (KKT 1.3e-6 to 6.0e-5) while its QPs were solved to qp_tolerance = 1e-7, and stopped at
    the iteration limit; the converged SQP's QP is solved to 1e-3 of the KKT tolerance, and every step converges."""
    from pulley_verify.mpc import run_mpc

    base = load_scenario(data_dir("ocp") / "fig4a.toml")
    scenario = base.replace(duration=3 * base.horizon.dt,
                            constraints=dataclasses.replace(base.constraints, margin=0.012))
    sqp = FullSqpSolver(params, scenario)
    assert sqp.nlp_qp.tolerance == pytest.approx(1e-3 * scenario.solver.kkt_tolerance)
    traj = run_mpc(params, scenario, solver_object=sqp)
    assert traj.converged.all() and traj.kkt_residual.max() < scenario.solver.kkt_tolerance, traj.kkt_residual
    assert not traj.line_search_failed.any() and traj.sqp_iterations.max() < sqp.max_iter


def test_rti_iterated_to_convergence_equals_full_sqp(params):
    """Free flight (a unique solution): both reach the same point from the same start."""
    scenario = load_scenario(TESTS / "free_flight.toml").with_horizon(N=20, dt=0.12)
    x0 = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    rti = RtiSolver(params, scenario).converge(x0, 0.0, tol=1e-11)
    sqp = FullSqpSolver(params, _tight(scenario), max_iter=200)
    stats = StepStats()
    full = sqp.solve_nlp(sqp.embed(x0), 0.0, stats, max_iter=200)
    assert stats.converged and stats.kkt_residual < 1e-9 and not stats.line_search_failed
    assert np.max(np.abs(rti.xs - full.xs)) < 1e-6
    assert np.max(np.abs(rti.us - full.us)) < 1e-6
    assert np.max(np.abs(sqp.ocp.defects(full.xs, full.us))) < 1e-8  # a feasible point of the NLP
    assert np.max(np.abs(full.xs[-1, S.X_L] - x0[S.X_L])) > 0.3  # the solution moves: not a trivial fixed point


def test_full_sqp_solution_is_a_fixed_point_of_rti(params, scenario):
    """With a tunnel the NLP is non-convex (the two may find different local minima from hover); the full SQP's
    solution must still be a stationary point that RTI iterations do not leave."""
    x0 = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    # a KKT residual below 1e-9 needs its QPs solved below that too (HPIPM stops at its tolerance, 1e-7 by default)
    tight = _tight(scenario)
    sqp = FullSqpSolver(params, tight.replace(solver=dataclasses.replace(tight.solver, qp_tolerance=1e-10)))
    stats = StepStats()
    full = sqp.solve_nlp(sqp.embed(x0), 0.0, stats, max_iter=200)
    assert stats.converged, stats.kkt_residual
    # a fixed point to 1e-11 needs QPs solved below the default 1e-7: there the step's accuracy is the QP's (with the
    # inactive rows screened out, HPIPM stops at the tolerance instead of over-solving; docs/qp-backends.md)
    rti = RtiSolver(params, scenario.replace(solver=dataclasses.replace(scenario.solver, qp_tolerance=1e-9)))
    rti.iterate = full.copy()
    again = rti.converge(x0, 0.0, tol=1e-11)
    assert np.max(np.abs(again.xs - full.xs)) < 1e-6 and np.max(np.abs(again.us - full.us)) < 1e-6


def test_the_converged_start_plan_converges_in_front_of_the_tightest_passable_gap(params):
    """fig4d (the lowest gap passed) at the default horizon: the active rotor-disc rows made the Gauss-Newton steps
    alternate between two points (KKT 2.5e-4 after 200 iterations); with the rows' curvature in the converged SQP's
    Hessian the start plan converges (in 41 iterations), with the rows on and met."""
    scenario = load_scenario(data_dir("ocp") / "fig4d.toml")
    solver = RtiSolver(params, scenario)
    x0 = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    stats = solver.start_plan(x0)
    assert stats.converged and not stats.fault and not stats.line_search_failed, (stats.kkt_residual,
                                                                                    stats.sqp_iterations)
    assert stats.kkt_residual < scenario.solver.kkt_tolerance
    plan = solver.iterate
    ps = solver.ocp.node_parameters(0.0)
    ws = solver.ocp.windows(plan.xs, ps)
    assert ws.max() > 0.99  # the plan reaches into the tunnel's footprint: its rows are on
    rows = solver.ocp.row_values(plan.xs, plan.us, ps, ws)
    assert rows.max() < 1e-6  # and met by the plan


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


def test_a_vehicle_that_cannot_rest_within_the_limits_is_a_clear_error(params):
    """A hover thrust or pulley torque above its bound, or a load lighter than the minimum tension (no rest state):
    a ConfigError naming the scenario's key and what the vehicle needs, before anything is built; at the limits
    themselves, none."""
    from pulley_verify.dynamics import hover_input
    from pulley_verify.errors import ConfigError
    from pulley_verify.ocp.transcription import Transcription, check_rest_within_limits, scenario_bounds

    scenario = load_scenario(data_dir("ocp") / "fig4a.toml")
    bounds, g = scenario.bounds, params.g
    heavy = dataclasses.replace(params, m_Q=bounds.thrust[1] / g - params.m_L + 0.01)
    with pytest.raises(ConfigError, match=r"fig4a.toml: bounds.thrust = \[0.0, 40.0\]: the vehicle cannot hover "
                                          r"within it: holding the load still needs thrust f = 40.1 N \(m_Q = 3.58"):
        Transcription(heavy, scenario)
    big_spool = dataclasses.replace(params, r=1.01 * bounds.pulley_torque / (params.m_L * g))
    with pytest.raises(ConfigError, match=r"bounds.pulley_torque = 0.5: .* needs pulley torque tau = -0.505 N m"):
        Transcription(big_spool, scenario)
    light = dataclasses.replace(params, m_L=0.99 * scenario.constraints.min_tension / g)
    with pytest.raises(ConfigError, match=r"constraints.min_tension = 2.0: above the cable's tension at rest, "
                                          r"m_L g = 1.98 N \(m_L = 0.2018"):
        Transcription(light, scenario)
    # the same checks at the limits: a hover thrust of exactly the bound, a load whose weight is the minimum tension
    limits = scenario_bounds(scenario)
    at_thrust = dataclasses.replace(params, m_Q=bounds.thrust[1] / g - params.m_L)
    check_rest_within_limits(at_thrust, scenario, hover_input(at_thrust), limits, True)
    at_tension = dataclasses.replace(params, m_L=scenario.constraints.min_tension / g)
    check_rest_within_limits(at_tension, scenario, hover_input(at_tension), limits, True)
    with pytest.raises(ConfigError, match="min_tension"):
        check_rest_within_limits(light, scenario, hover_input(light), limits, True)
    check_rest_within_limits(light, scenario, hover_input(light), limits, False)  # the paper's cost: no such rows
    # the paper's cost (whose u_des has M = 0): the paper's model still needs M_y = -m_L g r to rest
    strict = scenario.replace(cost=dataclasses.replace(scenario.cost, mode="strict"),
                              bounds=dataclasses.replace(scenario.bounds, moment=0.05))
    with pytest.raises(ConfigError, match=r"bounds.moment = 0.05: .* needs moment M_y = -0.0981 N m"):
        Transcription(params, strict)
