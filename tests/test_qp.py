"""The fast QP path against independent formulations: the cvxpy reference, dense patterns, CasADi's VM.

Tolerances: the backends solve to 1e-7 (gap and feasibility) and the reference to 1e-10, so steps agree to 1e-6
relative to the step's size; the structural and dense patterns give the same matrices exactly; compiled C and the
VM agree to 1e-12 (relative, floating-point reassociation by the compiler).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pulley_verify import codegen
from pulley_verify import state as S
from pulley_verify.mpc import run_mpc
from pulley_verify.ocp.qp import GaussNewtonQp
from pulley_verify.ocp.reference import CvxpyReferenceQp
from pulley_verify.ocp.solver import RtiSolver
from pulley_verify.ocp.transcription import NR_STATE, Transcription
from pulley_verify.resources import data_dir
from pulley_verify.scenario import QP_BACKENDS, load_scenario

STEP_TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=20, dt=0.12).replace(duration=5.0)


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
    traj = run_mpc(params, scenario, solver_object=solver)
    assert traj.status == "completed"
    return solver, records


def _with_backend(scenario, backend):
    return scenario.replace(solver=dataclasses.replace(scenario.solver, qp_backend=backend))


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_each_backend_matches_the_cvxpy_reference_on_recorded_qps(params, scenario, recorded, backend):
    solver, records = recorded
    ocp = solver.ocp
    qp = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, backend=backend)
    reference = CvxpyReferenceQp(ocp.N, ocp.nr, NR_STATE, ocp.bounds)
    active = 0
    for lin, xs, us in records:
        data = qp.assemble(lin, xs, us)
        result = qp.solve(data)
        assert result.solved, result.status
        dxs, dus = qp.split(result.dz)
        ref_dxs, ref_dus = reference.solve(lin, xs, us)
        scale = max(np.abs(ref_dxs).max(), np.abs(ref_dus).max(), 1e-3)
        error = max(np.abs(dxs - ref_dxs).max(), np.abs(dus - ref_dus).max()) / scale
        assert error < STEP_TOLERANCE, f"step differs from the reference by {error:.2e} (relative)"
        active += int(np.sum(result.y[qp.n_eq:] > 1e-3))
    assert active > 0, "no bound was active: the comparison did not cover inequality constraints"


def test_structural_pattern_assembles_the_same_matrices_as_dense_blocks(params, scenario, recorded):
    solver, records = recorded
    ocp = solver.ocp
    dense = {name: np.ones_like(pattern) for name, pattern in ocp.patterns.items()}
    sparse_qp = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds)
    dense_qp = GaussNewtonQp(ocp.N, dense, ocp.bounds)
    assert sparse_qp.P_map.nnz < dense_qp.P_map.nnz and sparse_qp.A_map.nnz < dense_qp.A_map.nnz
    for lin, xs, us in records[::5]:
        a, b = sparse_qp.assemble(lin, xs, us), dense_qp.assemble(lin, xs, us)
        assert np.array_equal(sparse_qp.hessian(a).toarray(), dense_qp.hessian(b).toarray())
        assert np.array_equal(sparse_qp.A_map.matrix_from_data(a.A).toarray(),
                              dense_qp.A_map.matrix_from_data(b.A).toarray())
        assert np.array_equal(a.q, b.q) and np.array_equal(a.b, b.b)


def test_jacobians_vanish_outside_their_structural_patterns(params, scenario):
    ocp = Transcription(params, scenario)
    rng = np.random.default_rng(3)
    xs = np.tile(S.hanging_state(np.array([2.5, 0.1, 1.4]), 0.5), (ocp.N + 1, 1)) + 0.1 * rng.standard_normal(
        (ocp.N + 1, S.NX))
    us = np.tile(ocp.u_des(), (ocp.N, 1)) + rng.standard_normal((ocp.N, S.NU))
    ps = ocp.node_parameters(0.0)
    lin = ocp.linearize(xs, us, ps, ocp.windows(xs, ps))
    for name in ("A", "B", "Jx", "Ju"):
        assert np.all(lin[name][:, ~ocp.patterns[name]] == 0.0), name
    assert np.all(lin["Jx_N"][~ocp.patterns["Jx_N"]] == 0.0)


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
    for name in a:
        scale = max(1.0, np.abs(b[name]).max())
        assert np.abs(a[name] - b[name]).max() <= 1e-12 * scale, name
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
