"""The fast QP path against independent formulations: the cvxpy reference, dense patterns, CasADi's VM.

Tolerances: in the comparisons the backends solve to 1e-11 or 1e-12 and the reference to 1e-13, so steps, slacks and
multipliers agree to 1e-6 relative to the size of their vector; the structural and dense patterns give the same
matrices exactly; compiled C and the VM agree to 1e-12 (relative, floating-point reassociation by the compiler).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pulley_verify import codegen
from pulley_verify import state as S
from pulley_verify.mpc import run_mpc
from pulley_verify.names import QP_BACKENDS
from pulley_verify.ocp.linearization import SoftRowWeights
from pulley_verify.ocp.qp import GaussNewtonQp
from pulley_verify.ocp.reference import CvxpyReferenceQp
from pulley_verify.ocp.solver import RtiSolver
from pulley_verify.ocp.transcription import NR_STATE, Transcription
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario

STEP_TOLERANCE = 1e-6
#: the backends' tolerance in the comparisons with the reference: tight, so multipliers of inactive constraints
#: (of the order of the barrier parameter) are below the comparison's tolerance
QP_TOLERANCE = {"hpipm": 1e-11, "clarabel": 1e-12}  # HPIPM stalls at 1e-12; Clarabel at 1e-11 is off by 2e-6


@pytest.fixture(scope="module")
def scenario():
    base = load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=20, dt=0.12).replace(duration=5.0)
    # strict mode: no rows of its own (the tests add random ones) and the hover start, whose first steps reach the
    # bounds; the extended mode's rows are tested by its twins (test_obstacles.py) and closed loops
    return base.replace(cost=dataclasses.replace(base.cost, mode="strict"))


@pytest.fixture(scope="module")
def recorded(params, scenario):
    """(lin, xs, us, ps) of every QP of a closed loop that enters the tunnel (bounds become active)."""
    solver = RtiSolver(params, scenario)
    records = []
    original = solver.sqp_iteration

    def recording(iterate, ps, stats):
        result, ws, lin = original(iterate, ps, stats)
        records.append((lin, iterate.xs.copy(), iterate.us.copy()))
        return result, ws, lin

    solver.sqp_iteration = recording
    prepare = solver.prepare

    def prepare_unrecorded(x_hat):  # the converged plan the run starts from is not one of the loop's QPs
        stats = prepare(x_hat)
        records.clear()
        return stats

    solver.prepare = prepare_unrecorded
    traj = run_mpc(params, scenario, solver_object=solver)
    assert traj.status == "completed"
    return solver, records


def _with_backend(scenario, backend):
    return scenario.replace(solver=dataclasses.replace(scenario.solver, qp_backend=backend))


def _compare(solution, reference, what):
    """Two `StagewiseSolution`s, field by field, to STEP_TOLERANCE relative to the size of the vector the field
    belongs to: the primal step (dxs, dus), the slacks, the multipliers (all of them)."""
    groups = (("dxs", "dus"), ("slacks",), ("dynamics", "u_upper", "u_lower", "x_upper", "x_lower", "rows"))
    for group in groups:
        scale = max(max(np.abs(getattr(reference, name)).max(initial=0.0) for name in group), 1e-3)
        for name in group:
            ours, theirs = getattr(solution, name), getattr(reference, name)
            assert ours.shape == theirs.shape, (name, ours.shape, theirs.shape)
            error = np.abs(ours - theirs).max(initial=0.0) / scale
            assert error < STEP_TOLERANCE, f"{what}: {name} differs from the reference by {error:.2e} (relative)"


def _without_rows(lin):
    """``lin`` with its inequality rows (the scenario's obstacle and tension rows) removed: ng = 0."""
    N = lin.N
    return dataclasses.replace(lin, g=np.zeros((N + 1, 0)), Gx=np.zeros((N + 1, 0, S.NX)),
                               Gu=np.zeros((N + 1, 0, S.NU)))


def _with_random_rows(lin, rng, ng, pattern_x, pattern_u, step):
    """``lin`` with ng random rows per node whose bounds cut through ``step`` (the solution without rows): about a
    third of them violated there (so active or slack in the new solution), a third just satisfied, a third loose."""
    N = lin.N
    gx = rng.standard_normal((N + 1, ng, S.NX)) * pattern_x
    gu = rng.standard_normal((N + 1, ng, S.NU)) * pattern_u
    gu[N] = 0.0
    dxs, dus = step.dxs, np.vstack([step.dus, np.zeros((1, S.NU))])
    value = np.einsum("kij,kj->ki", gx, dxs) + np.einsum("kij,kj->ki", gu, dus)
    offset = rng.choice([0.05, -0.01, -1.0], size=(N + 1, ng)) * (1.0 + np.abs(value))
    return dataclasses.replace(lin, g=offset - value, Gx=gx, Gu=gu)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_each_backend_matches_the_cvxpy_reference_on_recorded_qps(params, scenario, recorded, backend):
    """Recorded QPs with active bounds and no rows (the scenario's rows removed): step and multipliers equal the
    reference's."""
    solver, records = recorded
    ocp = solver.ocp
    patterns = {**ocp.patterns, "Gx": ocp.patterns["Gx"][:0], "Gu": ocp.patterns["Gu"][:0]}
    qp = GaussNewtonQp(ocp.N, patterns, ocp.bounds, backend=backend, tolerance=QP_TOLERANCE[backend])
    reference = CvxpyReferenceQp(ocp.N, ocp.nr, NR_STATE, ocp.bounds)
    active = 0
    for lin, xs, us in records:
        lin = _without_rows(lin)
        result = qp.solve(qp.assemble(lin, xs, us))
        assert result.solved, result.status
        solution = result.solution
        _compare(solution, reference.solve(lin, xs, us), backend)
        active += _active_bounds(solution)
    assert active > 0, "no bound was active: the comparison did not cover inequality constraints"


def _active_bounds(solution):
    return int(sum(np.sum(getattr(solution, name) > 1e-3) for name in ("u_upper", "u_lower", "x_upper", "x_lower")))


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_soft_rows_match_the_cvxpy_reference_on_recorded_qps(params, scenario, recorded, backend):
    """Recorded QPs plus seeded random rows: primal step, slacks and all multipliers equal the reference's, with
    bounds and rows active and slacks both zero and positive; every other QP with dx_0 fixed away from zero (the
    feedback phase of the two-phase RTI), so Gx_0 acts too."""
    solver, records = recorded
    ocp = solver.ocp
    rng = np.random.default_rng(12)
    ng = 3
    pattern_x = rng.random((ng, S.NX)) < 0.3
    pattern_u = rng.random((ng, S.NU)) < 0.5
    patterns = {**ocp.patterns, "Gx": pattern_x, "Gu": pattern_u}
    soft = SoftRowWeights(l1=np.array([10.0, 3.0, 30.0]), l2=np.array([100.0, 20.0, 1.0]))
    plain = GaussNewtonQp(ocp.N, {**ocp.patterns, "Gx": pattern_x[:0], "Gu": pattern_u[:0]}, ocp.bounds)
    qp = GaussNewtonQp(ocp.N, patterns, ocp.bounds, soft=soft, backend=backend, tolerance=QP_TOLERANCE[backend])
    reference = CvxpyReferenceQp(ocp.N, ocp.nr, NR_STATE, ocp.bounds, soft)
    positive_slacks = active_rows = active_bounds = 0
    for index, (lin, xs, us) in enumerate(records):
        x0 = 1e-3 * rng.standard_normal(S.NX) if index % 2 else None
        lin = _without_rows(lin)
        step = plain.solve(plain.assemble(lin, xs, us, x0))
        rows = _with_random_rows(lin, rng, ng, pattern_x, pattern_u, step)
        result = qp.solve(qp.assemble(rows, xs, us, x0))
        assert result.solved, result.status
        solution = result.solution
        if x0 is not None:
            assert np.abs(solution.dxs[0] - x0).max() < 1e-9  # held to the QP's feasibility tolerance
        _compare(solution, reference.solve(rows, xs, us, x0), backend)
        positive_slacks += int(np.sum(solution.slacks > 1e-4))
        active_rows += int(np.sum((solution.rows > 1e-3) & (solution.slacks < 1e-8)))
        active_bounds += _active_bounds(solution)
    assert positive_slacks > 0 and active_rows > 0 and active_bounds > 0, (positive_slacks, active_rows,
                                                                          active_bounds)


def test_structural_pattern_stacks_the_same_matrices_as_dense_blocks(params, scenario, recorded):
    solver, records = recorded
    ocp = solver.ocp
    dense = {name: np.ones_like(pattern) for name, pattern in ocp.patterns.items()}
    sparse_qp = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, soft=ocp.soft_rows, backend="clarabel")
    dense_qp = GaussNewtonQp(ocp.N, dense, ocp.bounds, soft=ocp.soft_rows, backend="clarabel")
    sparse, full = sparse_qp.backend.stacked, dense_qp.backend.stacked
    assert sparse.P_map.nnz < full.P_map.nnz and sparse.A_map.nnz < full.A_map.nnz
    for lin, xs, us in records[::5]:
        data = sparse_qp.assemble(lin, xs, us)
        (p1, q1, a1, b1), (p2, q2, a2, b2) = sparse.stack(data), full.stack(data)
        assert np.array_equal(sparse.hessian(p1).toarray(), full.hessian(p2).toarray())
        assert np.array_equal(sparse.A_map.matrix_from_data(a1).toarray(), full.A_map.matrix_from_data(a2).toarray())
        assert np.array_equal(q1, q2) and np.array_equal(b1, b2)


def test_stage_blocks_vanish_outside_their_structural_patterns(params, scenario, recorded):
    solver, records = recorded
    qp = solver.qp
    for lin, xs, us in records[::7]:
        data = qp.assemble(lin, xs, us)
        patterns = qp.structure.patterns
        for name in ("S", "A", "B"):
            assert np.all(getattr(data, name)[:, ~patterns[name]] == 0.0), name
        assert np.all(data.Q[:-1][:, ~patterns["Q"]] == 0.0) and np.all(data.Q[-1][~patterns["Q_N"]] == 0.0)
        assert np.all(data.R[:, ~patterns["R"]] == 0.0)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_a_qp_the_solver_cannot_solve_is_a_failed_result_not_a_crash(params, scenario, recorded, backend):
    solver, records = recorded
    ocp = solver.ocp
    qp = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, soft=ocp.soft_rows, backend=backend)
    lin, xs, us = records[3]
    data = qp.assemble(lin, xs, us)
    poisoned = dataclasses.replace(data, q=np.where(np.arange(data.q.size).reshape(data.q.shape) == 7, np.nan,
                                                    data.q))
    result = qp.solve(poisoned)
    assert not result.solved and result.status not in ("Solved",), result.status
    # and the backend still solves the next QP
    again = qp.solve(data)
    assert again.solved, again.status


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_data_of_the_wrong_shape_is_a_clear_error(params, scenario, recorded, backend):
    solver, records = recorded
    ocp = solver.ocp
    qp = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, soft=ocp.soft_rows, backend=backend)
    lin, xs, us = records[0]
    data = qp.assemble(lin, xs, us)
    with pytest.raises(ValueError, match=r"A \(19, 20, 20\) \(expected \(20, 20, 20\)\)"):
        qp.solve(dataclasses.replace(data, A=data.A[1:]))
    with pytest.raises(ValueError, match="inequality rows"):
        qp.assemble(dataclasses.replace(lin, g=np.zeros((ocp.N + 1, 2)), Gx=np.zeros((ocp.N + 1, 2, S.NX)),
                                        Gu=np.zeros((ocp.N + 1, 2, S.NU))), xs, us)


def test_jacobians_vanish_outside_their_structural_patterns(params, scenario):
    ocp = Transcription(params, scenario)
    rng = np.random.default_rng(3)
    xs = np.tile(S.hanging_state(np.array([2.5, 0.1, 1.4]), 0.5), (ocp.N + 1, 1)) + 0.1 * rng.standard_normal(
        (ocp.N + 1, S.NX))
    us = np.tile(ocp.u_des(), (ocp.N, 1)) + rng.standard_normal((ocp.N, S.NU))
    ps = ocp.node_parameters(0.0)
    lin = ocp.linearize(xs, us, ps, ocp.windows(xs, ps))
    for name in ("A", "B", "Jx", "Ju"):
        assert np.all(getattr(lin, name)[:, ~ocp.patterns[name]] == 0.0), name
    assert np.all(lin.Jx_N[~ocp.patterns["Jx_N"]] == 0.0)


def test_compiled_functions_equal_casadis_virtual_machine(params, scenario, tmp_path, monkeypatch, c_compiler):
    monkeypatch.setenv("PULLEY_VERIFY_CACHE", str(tmp_path))
    compiled = Transcription(params, _compiled_mode(scenario, "always"))
    interpreted = Transcription(params, _compiled_mode(scenario, "never"))
    assert compiled.compiled and not interpreted.compiled
    rng = np.random.default_rng(4)
    xs = np.tile(S.hanging_state(np.array([1.5, 0.0, 1.2]), 0.8), (compiled.N + 1, 1)) + 0.05 * rng.standard_normal(
        (compiled.N + 1, S.NX))
    us = np.tile(compiled.u_des(), (compiled.N, 1)) + rng.standard_normal((compiled.N, S.NU))
    ps = compiled.node_parameters(0.0)
    ws = compiled.windows(xs, ps)
    np.testing.assert_allclose(ws, interpreted.windows(xs, ps), rtol=1e-12, atol=1e-12)
    a, b = compiled.linearize(xs, us, ps, ws), interpreted.linearize(xs, us, ps, ws)
    for name in ("x_next", "A", "B", "r", "Jx", "Ju", "r_N", "Jx_N", "g", "Gx", "Gu"):
        x, y = getattr(a, name), getattr(b, name)
        scale = max(1.0, np.abs(y).max(initial=0.0))
        assert np.abs(x - y).max(initial=0.0) <= 1e-12 * scale, name
    assert compiled.cost(xs, us, ps, ws) == pytest.approx(interpreted.cost(xs, us, ps, ws), rel=1e-12)


def test_compiled_libraries_are_cached_and_compilation_falls_back_cleanly(params, scenario, tmp_path, monkeypatch,
                                                                          c_compiler):
    monkeypatch.setenv("PULLEY_VERIFY_CACHE", str(tmp_path))
    first = Transcription(params, _compiled_mode(scenario, "auto"))
    assert all(group.compiled and not group.cache_hit and group.compile_seconds > 0 for group in first.codegen)
    second = Transcription(params, _compiled_mode(scenario, "auto"))
    assert all(group.cache_hit and group.compile_seconds == 0.0 for group in second.codegen)
    assert sorted(p.name for p in tmp_path.glob("*.so")) == sorted(g.library.name for g in first.codegen)
    # no compiler: "auto" keeps the VM and says why, "always" refuses
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    fallback = Transcription(params, _compiled_mode(scenario, "auto"))
    assert not fallback.compiled
    assert all(group.fallback_reason == "no C compiler found" for group in fallback.codegen)
    with pytest.raises(codegen.CodegenError, match="no C compiler"):
        Transcription(params, _compiled_mode(scenario, "always"))


def test_a_failing_compiler_falls_back_to_the_virtual_machine(params, scenario, tmp_path, monkeypatch):
    monkeypatch.setenv("PULLEY_VERIFY_CACHE", str(tmp_path))
    broken = tmp_path / "broken-cc"
    broken.write_text("#!/bin/sh\necho 'broken-cc: cannot compile' >&2\nexit 1\n")
    broken.chmod(0o755)
    monkeypatch.setattr(codegen, "find_compiler", lambda: str(broken))
    ocp = Transcription(params, _compiled_mode(scenario, "auto"))
    assert not ocp.compiled
    assert all("cannot compile" in group.fallback_reason for group in ocp.codegen)
    assert not list(tmp_path.glob("*.so")) and not list(tmp_path.glob(".*.tmp"))


def _compiled_mode(scenario, mode):
    return scenario.replace(solver=dataclasses.replace(scenario.solver, codegen=mode))


class _FailingEvery:
    """Fault injection: the wrapped backend's result is reported unsolved on every ``period``-th call."""

    def __init__(self, backend, period):
        self.backend, self.period, self.calls, self.name = backend, period, 0, backend.name

    def solve(self, data):
        self.calls += 1
        result = self.backend.solve(data)
        if self.calls % self.period == 0:
            result.solved, result.status = False, "MaxIterations (injected)"
        return result


def test_a_failed_qp_is_solved_by_the_fallback_backend_and_counted(params, scenario):
    hpipm = _with_backend(scenario, "hpipm")
    reference = run_mpc(params, hpipm, solver_object=RtiSolver(params, hpipm))
    solver = RtiSolver(params, hpipm)
    assert solver.qp.fallback is not None and solver.qp.fallback.name == "clarabel"
    solver.qp.backend = _FailingEvery(solver.qp.backend, period=3)
    traj = run_mpc(params, hpipm, solver_object=solver)
    assert traj.status == "completed" and not traj.fault.any()
    assert traj.qp_fallbacks.sum() == len(traj.u) // 3
    # Clarabel's solutions of those QPs agree with HPIPM's to the QP tolerance, so the flight is the same
    assert np.abs(traj.x - reference.x).max() < 1e-4


def test_without_a_fallback_a_failed_qp_is_a_fault_and_the_flight_goes_on(params, scenario):
    variant = scenario.replace(solver=dataclasses.replace(scenario.solver, qp_backend="hpipm", qp_fallback="none"))
    solver = RtiSolver(params, variant)
    assert solver.qp.fallback is None
    solver.qp.backend = _FailingEvery(solver.qp.backend, period=4)
    traj = run_mpc(params, variant, solver_object=solver)
    assert traj.status == "completed"
    assert traj.fault.sum() == len(traj.u) // 4 and traj.qp_fallbacks.sum() == 0
    assert all("injected" in message for message in traj.fault_messages)
