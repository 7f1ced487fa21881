"""The fast QP path against independent formulations: the cvxpy reference, dense patterns, CasADi's VM.

Tolerances: in the comparisons the backends solve to 1e-11 or 1e-12 and the reference to 1e-13, so steps, slacks and
multipliers agree to 1e-6 relative to the size of their vector; the structural and dense patterns give the same
matrices exactly; compiled C and the VM agree to 1e-12 (relative, floating-point reassociation by the compiler).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_ocp import kkt_residuals  # the QP's KKT conditions, written out independently of any backend

from pulley_verify import codegen
from pulley_verify import state as S
from pulley_verify.mpc import run_mpc, summarize
from pulley_verify.names import QP_BACKENDS
from pulley_verify.ocp.backends.clarabel import LOOKAHEAD_NODES, ClarabelBackend, RowSubset, lookahead
from pulley_verify.ocp.backends.hpipm import ROW_PRICE, HpipmBackend
from pulley_verify.ocp.backends.hpipm_c import HpipmLibraryError
from pulley_verify.ocp.backends.optimized import library_builds, library_choice, linked_folder, select_library
from pulley_verify.ocp.linearization import SoftRowWeights
from pulley_verify.ocp.qp import GaussNewtonQp
from pulley_verify.ocp.reference import CvxpyReferenceQp
from pulley_verify.ocp.solver import CHEAP_QP_ITERATIONS, RtiSolver
from pulley_verify.ocp.transcription import NR_STATE, Transcription
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario, paper_scenarios

STEP_TOLERANCE = 1e-6
#: the backends' tolerance in the comparisons with the reference: tight, so multipliers of inactive constraints
#: (of the order of the barrier parameter) are below the comparison's tolerance
QP_TOLERANCE = {"hpipm": 1e-11, "clarabel": 1e-12}  # HPIPM stalls at 1e-12; Clarabel at 1e-11 is off by 2e-6


@pytest.fixture(scope="module")
def scenario():
    base = load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=20, dt=0.12).replace(duration=5.0)
    # strict mode: no rows of its own (the tests add random ones) and the hover start, whose first steps reach the
    # bounds; the extended mode's rows are tested by their twins (test_obstacles.py) and closed loops
    return base.replace(cost=dataclasses.replace(base.cost, mode="strict"))


@pytest.fixture(scope="module")
def recorded(params, scenario):
    """(lin, xs, us) of every QP of a closed loop that enters the tunnel (bounds become active)."""
    solver = RtiSolver(params, scenario)
    recorded = solver.record_qps()
    traj = run_mpc(params, scenario, solver_object=solver)
    assert traj.status == "completed"
    return solver, [(record.lin, record.xs, record.us) for record in recorded]


def _with_backend(scenario, backend):
    return scenario.replace(solver=dataclasses.replace(scenario.solver, qp_backend=backend))


def _compare(solution, reference, what, tolerance=None):
    """Two `StagewiseSolution`s, field by field, to ``tolerance`` (default STEP_TOLERANCE) relative to the size of
    the vector the field belongs to: the primal step (dxs, dus), the slacks, the multipliers (all of them)."""
    tolerance = STEP_TOLERANCE if tolerance is None else tolerance
    groups = (("dxs", "dus"), ("slacks",), ("dynamics", "u_upper", "u_lower", "x_upper", "x_lower", "rows"))
    for group in groups:
        scale = max(max(np.abs(getattr(reference, name)).max(initial=0.0) for name in group), 1e-3)
        for name in group:
            ours, theirs = getattr(solution, name), getattr(reference, name)
            assert ours.shape == theirs.shape, (name, ours.shape, theirs.shape)
            error = np.abs(ours - theirs).max(initial=0.0) / scale
            assert error < tolerance, f"{what}: {name} differs from the reference by {error:.2e} (relative)"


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


def _random_row_setup(ocp, seed, l1, l2):
    """A seeded generator, random structural patterns of len(l1) rows, the QP patterns with them and their prices."""
    rng = np.random.default_rng(seed)
    ng = len(l1)
    pattern_x = rng.random((ng, S.NX)) < 0.3
    pattern_u = rng.random((ng, S.NU)) < 0.5
    patterns = {**ocp.patterns, "Gx": pattern_x, "Gu": pattern_u}
    return rng, pattern_x, pattern_u, patterns, SoftRowWeights(l1=np.array(l1), l2=np.array(l2))


#: every backend, HPIPM with each of its builds (the optimized one where it is installed: `library_builds`)
VARIANTS = [name for name in QP_BACKENDS if name != "hpipm"] + [f"hpipm-{kind}" for kind in library_builds()]


def _qp_options(variant):
    """Backend options that select the library of an HPIPM ``variant`` ("hpipm-generic", "hpipm-optimized")."""
    _, _, kind = variant.partition("-")
    return {"library": select_library(kind)} if kind else {}


def _qp(ocp, variant, patterns=None, **options):
    """The QP of ``ocp`` solved by ``variant`` ("clarabel", "hpipm-generic", "hpipm-optimized")."""
    backend = variant.partition("-")[0]
    options.setdefault("backend_options", _qp_options(variant))
    return GaussNewtonQp(ocp.N, patterns or ocp.patterns, ocp.bounds, backend=backend, **options)


@pytest.mark.parametrize("backend", VARIANTS)
def test_each_backend_matches_the_cvxpy_reference_on_recorded_qps(params, scenario, recorded, backend):
    """Recorded QPs with active bounds and no rows: step and multipliers equal the reference's."""
    solver, records = recorded
    ocp = solver.ocp
    qp = _qp(ocp, backend, tolerance=QP_TOLERANCE[backend.split("-")[0]])
    reference = CvxpyReferenceQp(ocp.N, ocp.nr, NR_STATE, ocp.bounds)
    active = 0
    for lin, xs, us in records:
        result = qp.solve(qp.assemble(lin, xs, us))
        assert result.solved, result.status
        solution = result.solution
        _compare(solution, reference.solve(lin, xs, us), backend)
        active += _active_bounds(solution)
    assert active > 0, "no bound was active: the comparison did not cover inequality constraints"


def _active_bounds(solution):
    return int(sum(np.sum(getattr(solution, name) > 1e-3) for name in ("u_upper", "u_lower", "x_upper", "x_lower")))


@pytest.mark.parametrize("backend", VARIANTS)
def test_soft_rows_match_the_cvxpy_reference_on_recorded_qps(params, scenario, recorded, backend):
    """Recorded QPs plus seeded random rows: primal step, slacks and all multipliers equal the reference's, with
    bounds and rows active and slacks both zero and positive; every other QP with dx_0 fixed away from zero (the
    feedback phase of the two-phase RTI), so Gx_0 acts too."""
    solver, records = recorded
    ocp = solver.ocp
    # the fourth row's price is above HPIPM's ROW_PRICE: HPIPM solves it scaled (`HpipmBackend.row_scale`)
    rng, pattern_x, pattern_u, patterns, soft = _random_row_setup(ocp, 12, [10.0, 3.0, 30.0, 1000.0],
                                                                  [100.0, 20.0, 1.0, 10.0])
    assert soft.l1.max() > ROW_PRICE
    ng = soft.ng
    plain = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, backend_options={"screen_rows": False})
    # with random rows, HPIPM's default "speed" mode stalls above 1e-11 on a few QPs of the strict-mode loop; its
    # "robust" mode reaches the tolerance, and the comparison is of the QP's solution, not of the mode's speed
    # "robust" mode reaches the tolerance
    extra = {"backend_options": {**_qp_options(backend), "mode": "robust"}} if backend.startswith("hpipm") else {}
    qp = _qp(ocp, backend, patterns, soft=soft, tolerance=QP_TOLERANCE[backend.split("-")[0]], **extra)
    reference = CvxpyReferenceQp(ocp.N, ocp.nr, NR_STATE, ocp.bounds, soft)
    positive_slacks = active_rows = active_bounds = 0
    for index, (lin, xs, us) in enumerate(records):
        x0 = 1e-3 * rng.standard_normal(S.NX) if index % 2 else None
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


def test_without_the_optimized_build_the_generic_one_is_chosen_and_the_reason_said(monkeypatch, tmp_path):
    monkeypatch.setenv("PULLEY_VERIFY_CACHE", str(tmp_path))
    folder, reason = library_choice()
    assert folder is None and "not installed" in reason and "pulley_verify.ocp.backends.optimized" in reason
    assert select_library().kind == "generic" and library_builds() == ("generic",)
    with pytest.raises(HpipmLibraryError, match="not installed"):
        select_library("optimized")


def test_the_default_build_is_the_optimized_one_where_installed(params, scenario):
    """``[solver] hpipm_build`` defaults to "auto": the optimized build where it is installed, else CasADi's generic
    one; "generic" always loads CasADi's."""
    installed = "optimized" in library_builds()
    assert scenario.solver.hpipm_build == "auto"
    assert RtiSolver(params, scenario).qp.backend.lib.kind == ("optimized" if installed else "generic")
    assert select_library("auto").kind == ("optimized" if installed else "generic")
    generic = scenario.replace(solver=dataclasses.replace(scenario.solver, hpipm_build="generic"))
    assert RtiSolver(params, generic).qp.backend.lib.kind == "generic"
    if installed:  # CasADi's own libhpipm (the same, newer HPIPM), only its BLASFEO differs
        chosen = scenario.replace(solver=dataclasses.replace(scenario.solver, hpipm_build="optimized"))
        optimized = RtiSolver(params, chosen).qp.backend.lib
        assert optimized.kind == "optimized" and optimized.path.resolve() == select_library("generic").path.resolve()
        assert "AVX2" in optimized.blasfeo_features
        assert optimized.blasfeo_features != select_library("generic").blasfeo_features


@pytest.mark.parametrize("backend", ["hpipm-generic", "clarabel"])
def test_screened_rows_give_the_full_qps_solution(params, scenario, recorded, backend):
    """Row screening (rows that cannot become active left out, checked after the solve, re-solved with the violated
    ones; Clarabel screens the bounds too) returns the solution of the QP with every row imposed (whose solution the
    tests above compare with the cvxpy reference): primal step, slacks and multipliers, on a sequence where the steps
    grow (residuals, shooting gaps and dx_0 about three times larger each QP), so rows left out are found violated and
    the re-solve path runs. Clarabel also without its look-ahead rows, which in this sequence hold every row
    violated later (so the re-solve path runs only without them)."""
    solver, records = recorded
    ocp = solver.ocp
    *_, patterns, soft = _random_row_setup(ocp, 5, [10.0, 3.0, 30.0, 5.0], [100.0, 20.0, 1.0, 10.0])
    options = {"tolerance": QP_TOLERANCE[backend.split("-")[0]], "soft": soft}
    if backend == "clarabel":
        without_lookahead = _qp(ocp, backend, patterns, backend_options={"lookahead_nodes": 0}, **options)
        _check_screening(ocp, backend, patterns, options, soft, records, _qp(ocp, backend, patterns, **options))
        _check_screening(ocp, backend, patterns, options, soft, records, without_lookahead)
    else:
        _check_screening(ocp, backend, patterns, options, soft, records, _qp(ocp, backend, patterns, **options))


def _check_screening(ocp, backend, patterns, options, soft, records, screened):
    """`test_screened_rows_give_the_full_qps_solution` with the screened QP ``screened``; the same random rows for
    every ``screened`` (seed 5)."""
    rng, pattern_x, pattern_u, _, _ = _random_row_setup(ocp, 5, soft.l1, soft.l2)
    ng = soft.ng
    full = _qp(ocp, backend, patterns, backend_options={**_qp_options(backend), "screen_rows": False}, **options)
    assert screened.backend.screen_rows and not full.backend.screen_rows
    lin, xs, us = records[len(records) // 2]
    plain = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds)
    masked = 0
    for scale in (0.01, 0.03, 0.1, 0.3, 1.0):
        x0 = 1e-3 * scale * rng.standard_normal(S.NX)
        scaled = dataclasses.replace(lin, r=scale * lin.r, r_N=scale * lin.r_N,
                                     x_next=xs[1:] + scale * (lin.x_next - xs[1:]))
        step = plain.solve(plain.assemble(scaled, xs, us, x0))
        # rows met at the linearization point, half of them cut by this QP's step without rows
        gx = rng.standard_normal((ocp.N + 1, ng, S.NX)) * pattern_x
        gu = rng.standard_normal((ocp.N + 1, ng, S.NU)) * pattern_u
        gu[ocp.N] = 0.0
        value = np.einsum("kij,kj->ki", gx, step.dxs)
        value[:-1] += np.einsum("kij,kj->ki", gu[:-1], step.dus)
        rows = dataclasses.replace(scaled, g=-0.5 * np.abs(value) - 0.05 * np.abs(value).max(), Gx=gx, Gu=gu)
        data = screened.assemble(rows, xs, us, x0)
        ours, theirs = screened.solve(data), full.solve(data)
        assert ours.solved and theirs.solved, (ours.status, theirs.status)
        if backend == "clarabel":
            # Clarabel solves the small-step QPs of this sequence only to about 1e-4 relative of the step, screened
            # or not (the cvxpy reference, itself Clarabel refined at 1e-13, is 2e-5 away): its screened solution
            # is checked as a KKT point of the full QP, and against the full solve to that accuracy
            residuals = kkt_residuals(data, ours.solution, soft, ocp.bounds.x_index)
            assert max(residuals[0], residuals[1], -residuals[2], residuals[3]) < 1e-9, residuals
            _compare(ours.solution, theirs.solution, f"screened rows, steps scaled by {scale:g}", tolerance=1e-3)
        else:
            _compare(ours.solution, theirs.solution, f"screened rows, steps scaled by {scale:g}")
        masked += screened.backend.masked_rows
        if backend != "clarabel":  # HPIPM's problem holds the kept rows only, not every row masked
            assert screened.backend.rows_per_stage.sum() == (ocp.N + 1) * ng - screened.backend.masked_rows
    assert masked > 0, "no row was screened out: the comparison did not cover the masks"
    if getattr(screened.backend, "lookahead_nodes", 0) == 0:
        assert screened.backend.screened_resolves > 0, "no masked row was violated: the re-solve path did not run"


def test_clarabel_gathers_a_subsets_numbers_as_the_stacked_qp_holds_them(recorded_with_rows):
    """`RowSubset.values` (one gather from the stage blocks per matrix, into the subset's own CSC structure) equals
    the readable path: the full stacked QP's matrices (`StackedQp.stack`) sliced by scipy to the subset's rows and
    columns, the entries it leaves out set to zero, for random subsets of recorded QPs with rows. (`stack` reads the
    same block vectors, `StackedQp.raw`; the cvxpy reference tests and the dense-pattern test check those.)"""
    import scipy.sparse as sp

    structure, recorded = recorded_with_rows
    stacked = ClarabelBackend(structure).stacked
    rng = np.random.default_rng(3)
    for record in recorded[::6]:
        p, q, a, b = stacked.stack(record.data)
        for fraction in (0.0, 0.1, 0.5):
            entries = rng.random(stacked.A_map.nnz) < 0.9
            subset = RowSubset(stacked, rng.random(stacked.n_slack) < fraction, rng.random(stacked.n_bound) < fraction,
                               entries)
            p_data, q_data, a_data, b_data = subset.values(*stacked.raw(record.data))
            (p_indices, p_indptr, p_shape), (a_indices, a_indptr, a_shape) = subset._p_lists, subset._a_lists
            ours_p = sp.csc_matrix((p_data, p_indices, p_indptr), shape=p_shape).toarray()
            ours_a = sp.csc_matrix((a_data, a_indices, a_indptr), shape=a_shape).toarray()
            full_p = stacked.P_map.matrix_from_data(p).tocsr()[subset.cols][:, subset.cols].toarray()
            full_a = stacked.A_map.matrix_from_data(np.where(entries, a, 0.0)).tocsr()
            assert np.array_equal(ours_p, full_p)
            assert np.array_equal(ours_a, full_a[subset.rows][:, subset.cols].toarray())
            assert np.array_equal(q_data, q[subset.cols]) and np.array_equal(b_data, b[subset.rows])


def test_clarabel_lookahead_keeps_each_row_at_the_nodes_before_it(recorded_with_rows):
    """`lookahead` against a loop over rows and nodes: a soft row of node k (0..N) is also kept at nodes k - 1 ..
    k - n (not below 0), an input bound of node k (0..N-1) likewise, a state bound of node k (1..N, stored from
    node 1) at nodes down to 1; nothing else."""
    structure, _ = recorded_with_rows
    N, ng, nu, nxb = structure.N, structure.ng, structure.nu, structure.nxb
    rng = np.random.default_rng(8)
    for nodes in (0, 1, 2, N + 3):
        for _ in range(10):
            soft = rng.random((N + 1) * ng) < 0.05
            bounds = rng.random(2 * N * (nu + nxb)) < 0.05
            ours_soft, ours_bounds = lookahead(soft, bounds, structure, nodes)
            want_soft = np.zeros((N + 1, ng), dtype=bool)
            want_u, want_x = np.zeros((N, nu, 2), dtype=bool), np.zeros((N, nxb, 2), dtype=bool)
            given_u, given_x = bounds[:2 * N * nu].reshape(N, nu, 2), bounds[2 * N * nu:].reshape(N, nxb, 2)
            for k in range(N + 1):
                for row in range(ng):
                    if soft.reshape(N + 1, ng)[k, row]:
                        want_soft[max(k - nodes, 0):k + 1, row] = True
            for k in range(N):
                for i, side in np.argwhere(given_u[k]):
                    want_u[max(k - nodes, 0):k + 1, i, side] = True
                for j, side in np.argwhere(given_x[k]):  # row k is node k + 1; node 1 is the first one
                    want_x[max(k - nodes, 0):k + 1, j, side] = True
            assert np.array_equal(ours_soft, want_soft.ravel()), nodes
            assert np.array_equal(ours_bounds, np.concatenate([want_u.ravel(), want_x.ravel()])), nodes


def test_a_negative_lookahead_or_an_unknown_setting_is_a_clear_error(recorded_with_rows):
    structure, _ = recorded_with_rows
    with pytest.raises(ValueError, match=r"lookahead_nodes must be a number of nodes >= 0, got -1"):
        ClarabelBackend(structure, lookahead_nodes=-1)
    with pytest.raises(ValueError, match=r"Clarabel has no setting 'direct_solve_metod'"):
        ClarabelBackend(structure, settings={"direct_solve_metod": "mkl"})


def test_clarabel_reuses_its_solver_for_rows_moved_one_node_earlier(recorded_with_rows):
    """The reuse rule (`LOOKAHEAD_NODES`, `SPARE_FRACTION`): a solver set up for rows in reach at some nodes is reused
    when the same rows are in reach one and two nodes earlier (the next MPC steps), and for the same rows again, also
    a single row; it is not reused for rows it lacks, nor for a QP without rows; without the look-ahead only the
    same rows reuse it."""
    structure, recorded = recorded_with_rows
    N, ng = structure.N, structure.ng
    data = next(record.data for record in recorded if record.data.g.shape[1] > 0)
    no_bounds = np.zeros(2 * N * (structure.nu + structure.nxb), dtype=bool)

    def rows_at(nodes, row_indices):
        soft = np.zeros((N + 1, ng), dtype=bool)
        soft[np.ix_(nodes, row_indices)] = True
        return soft.ravel()

    for nodes_ahead in (LOOKAHEAD_NODES, 0):
        backend = ClarabelBackend(structure, lookahead_nodes=nodes_ahead)
        backend.load(data)  # the first QP: every row
        sequence = [(rows_at(range(20, 26), [0, 1, 2]), True),  # a new set of rows: a set-up
                    (rows_at(range(19, 25), [0, 1, 2]), False),  # one node earlier (the next step)
                    (rows_at(range(18, 24), [0, 1, 2]), False),  # two nodes earlier
                    (rows_at(range(18, 24), [0, 1, 2]), False),  # the same again
                    (rows_at(range(18, 24), [0, 1, 3]), True),  # a row it lacks
                    (rows_at([30], [4]), True),  # a single row
                    (rows_at([30], [4]), False),  # the same single row
                    (rows_at([], []), True)]  # no row in reach: a solver without rows
        for index, (soft, new) in enumerate(sequence):
            setups = backend.setups
            backend._use_rows(soft, no_bounds)
            if nodes_ahead == 0 and index in (1, 2):
                new = True  # without the look-ahead the moved rows are new rows
            assert (backend.setups == setups + 1) == new, (nodes_ahead, index)
            assert not np.any(soft & ~backend._subset.soft)
        assert backend._subset.size == 0


def test_clarabel_keeps_the_rows_of_the_next_nodes_and_gives_the_full_qps_solution(recorded_with_rows):
    """Look-ahead (`LOOKAHEAD_NODES`): on the consecutive QPs of a fig4a loop, whose rows in reach move one node per
    step, a solver set up with the rows of the next nodes is reused with rows to spare (fewer set-ups than without
    the look-ahead), and each solution is a KKT point of the full QP with its optimal value (HPIPM's on the full QP,
    robust mode at 1e-10). The solutions themselves are not compared: where several plate rows are active at once the
    multipliers, and in flat directions the step, are not unique (Clarabel's own full solve ends some of these QPs
    AlmostSolved, 1e-4 below the optimum with rows violated by 4e-8)."""
    structure, recorded = recorded_with_rows
    tolerance = 1e-9  # at 1e-12 Clarabel ends some of these QPs AlmostSolved
    ahead = ClarabelBackend(structure, tolerance=tolerance, max_iter=200)
    exact = ClarabelBackend(structure, tolerance=tolerance, max_iter=200, lookahead_nodes=0)
    full = HpipmBackend(structure, tolerance=1e-10, max_iter=300, screen_rows=False, mode="robust")
    assert ahead.lookahead_nodes == LOOKAHEAD_NODES > 0
    with_rows = spared = 0
    for record in recorded:
        setups = ahead.setups
        ours, theirs = ahead.solve(record.data), full.solve(record.data)
        exact.solve(record.data)
        assert ours.solved and theirs.solved, (ours.status, theirs.status)
        residuals = kkt_residuals(record.data, ours.solution, structure.soft, structure.x_bounded)
        assert max(residuals[0], residuals[1], -residuals[2], residuals[3]) < 1e-7, residuals
        value, optimum = (_qp_objective(record.data, result.solution, structure.soft) for result in (ours, theirs))
        assert abs(value - optimum) < 1e-6 * (1.0 + abs(optimum)), (value, optimum)
        kept, needed = ahead._subset.size, exact._subset.size
        with_rows += needed > 0
        if kept > needed and ahead.setups == setups:
            spared += 1
    assert with_rows > 5 and spared > 0, (with_rows, spared)
    assert ahead.setups < exact.setups, (ahead.setups, exact.setups)


def _qp_objective(data, solution, soft) -> float:
    """The stage-wise QP's objective at ``solution`` (`pulley_verify.ocp.backends.base`), written out."""
    dx, du, s = solution.dxs, solution.dus, solution.slacks
    N = du.shape[0]
    value = 0.5 * np.einsum("ki,kij,kj->", dx, data.Q, dx) + np.einsum("ki,ki->", data.q, dx)
    value += (0.5 * np.einsum("ki,kij,kj->", du, data.R, du) + np.einsum("ki,ki->", data.r, du)
              + np.einsum("ki,kij,kj->", du, data.S, dx[:N]))
    return float(value + np.sum(soft.l1 * s) + 0.5 * np.sum(soft.l2 * s ** 2))


def test_clarabel_leaves_out_only_negligible_entries_of_a(params, scenario, recorded):
    """A screened Clarabel solve leaves out of its matrices the negligible entries of A (at most 1e-5 of the
    tolerance: the recorded planar flight's cross couplings, 1e-16 and below), with the
    unscreened solve's solution; an entry grown above the threshold in the next QP is taken in (a new solver),
    again with the unscreened solution."""
    solver, records = recorded
    ocp = solver.ocp
    tolerance = QP_TOLERANCE["clarabel"]
    screened = _qp(ocp, "clarabel", tolerance=tolerance)
    full = _qp(ocp, "clarabel", backend_options={"screen_rows": False}, tolerance=tolerance)
    lin, xs, us = records[len(records) // 2]
    data = screened.assemble(lin, xs, us)
    backend = screened.backend
    for what in ("the QP", "the QP again"):  # the second: the first solve had every row (no step to screen by)
        _compare(screened.solve(data).solution, full.solve(data).solution, what)
    assert backend.left_out_entries > 0 and backend.masked_rows > 0, (backend.left_out_entries, backend.masked_rows)
    k, i, j = np.argwhere(ocp.patterns["A"] & (np.abs(data.A) <= backend.negligible))[0]
    grown_a = data.A.copy()
    grown_a[k, i, j] = 1e-3
    grown = dataclasses.replace(data, A=grown_a)
    position = np.flatnonzero(backend.stacked.a_source == (k * S.NX + i) * S.NX + j)  # its place in A's CSC data
    assert position in backend._subset.a_left_out
    setups = backend.setups
    _compare(screened.solve(grown).solution, full.solve(grown).solution, "an entry grown above the threshold")
    assert backend.setups == setups + 1 and position not in backend._subset.a_left_out


def test_casadis_own_hpipm_plugin_still_works_after_every_build_is_loaded():
    """The optimized build lives in its own link namespace: CasADi's HPIPM plugin (which links libhpipm.so by
    soname) keeps finding CasADi's own library."""
    import casadi as ca

    for kind in library_builds():
        select_library(kind)
    hessian, gradient, dynamics = ca.DM.eye(3), ca.DM([-1.0, -2.0, -3.0]), ca.DM([[1.0, 1.0, -1.0]])
    solver = ca.conic("check", "hpipm", {"h": hessian.sparsity(), "a": dynamics.sparsity()},
                      {"N": 1, "nx": [1, 1], "nu": [1, 0], "ng": [0, 0]})
    x = np.array(solver(h=hessian, g=gradient, a=dynamics, lba=0, uba=0, lbx=-10, ubx=10)["x"]).ravel()
    np.testing.assert_allclose(x, [1.0, 2.0, 3.0], atol=1e-6)


def test_structural_pattern_stacks_the_same_matrices_as_dense_blocks(params, scenario, recorded):
    solver, records = recorded
    ocp = solver.ocp
    dense = {name: np.ones_like(pattern) for name, pattern in ocp.patterns.items()}
    sparse_qp = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, backend="clarabel")
    dense_qp = GaussNewtonQp(ocp.N, dense, ocp.bounds, backend="clarabel")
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


def _recorded_qp(recorded, backend, index):
    """(QP of ``backend``, lin, xs, us, assembled data) of the recorded QP number ``index``."""
    solver, records = recorded
    qp = _qp(solver.ocp, backend)
    lin, xs, us = records[index]
    return qp, lin, xs, us, qp.assemble(lin, xs, us)


@pytest.mark.parametrize("backend", VARIANTS)
def test_a_qp_the_solver_cannot_solve_is_a_failed_result_not_a_crash(recorded, backend):
    qp, *_, data = _recorded_qp(recorded, backend, 3)
    poisoned = dataclasses.replace(data, q=np.where(np.arange(data.q.size).reshape(data.q.shape) == 7, np.nan,
                                                    data.q))
    result = qp.solve(poisoned)
    assert not result.solved and result.status not in ("Solved",), result.status
    # and the backend still solves the next QP
    again = qp.solve(data)
    assert again.solved, again.status


@pytest.mark.parametrize("backend", VARIANTS)
def test_data_of_the_wrong_shape_is_a_clear_error(recorded, backend):
    qp, lin, xs, us, data = _recorded_qp(recorded, backend, 0)
    N = qp.N
    with pytest.raises(ValueError, match=r"A \(19, 20, 20\) \(expected \(20, 20, 20\)\)"):
        qp.solve(dataclasses.replace(data, A=data.A[1:]))
    with pytest.raises(ValueError, match="inequality rows"):
        qp.assemble(dataclasses.replace(lin, g=np.zeros((N + 1, 2)), Gx=np.zeros((N + 1, 2, S.NX)),
                                        Gu=np.zeros((N + 1, 2, S.NU))), xs, us)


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

    has_sensitivity = False  # every feedback solves the QP, so the injected failures reach the feedback

    def __init__(self, backend, period):
        self.backend, self.period, self.calls, self.name = backend, period, 0, backend.name

    def solve(self, data):
        return self._count(self.backend.solve(data))

    def load(self, data):
        self.backend.load(data)

    def solve_loaded(self, x0):
        return self._count(self.backend.solve_loaded(x0))

    def _count(self, result):
        self.calls += 1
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


# --- the two phases of the RTI ------------------------------------------------------------------------------------

def test_the_feedback_qp_equals_a_one_shot_qp_linearized_at_the_predicted_state(params, scenario):
    """The preparation linearizes at the shifted plan (node 0 at the predicted state); the feedback changes only
    dx_0. Its QP equals the one assembled from scratch there with dx_0 = x_meas - x_pred, and its solution equals
    the cvxpy reference's of that QP."""
    solver = RtiSolver(params, scenario)
    ocp = solver.ocp
    reference = CvxpyReferenceQp(ocp.N, ocp.nr, NR_STATE, ocp.bounds)
    rng = np.random.default_rng(13)
    x = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    checked, paths = 0, []
    for k in range(12):
        t = k * scenario.horizon.dt
        if k:
            solver.prepare(t)
            prepared = solver.prepared
            it = prepared.iterate
            x_meas = solver.solution.xs[1] + 1e-3 * rng.standard_normal(S.NX)  # the prediction, disturbed
            ps = ocp.node_parameters(t)
            lin = ocp.linearize(it.xs, it.us, ps, ocp.windows(it.xs, ps))
            one_shot = solver.qp.assemble(lin, it.xs, it.us, x_meas - it.xs[0])
            u, stats = solver.feedback(x_meas, t)
            assert not stats.fault and stats.preparation > 0 and stats.feedback > 0
            assert stats.total == stats.preparation + stats.feedback + stats.after_feedback
            paths.append(stats.feedback_path)
            fed_back = solver.last_qp_data
            for name in fed_back.__dataclass_fields__:
                assert np.array_equal(getattr(fed_back, name), getattr(one_shot, name)), name
            assert not np.array_equal(prepared.data.x0, fed_back.x0)  # the prepared QP had dx_0 = 0
            expected = reference.solve(lin, it.xs, it.us, x_meas - it.xs[0])
            assert np.abs(u - (it.us[0] + expected.dus[0])).max() < 1e-5 * max(1.0, np.abs(expected.dus).max())
            assert np.array_equal(solver.solution.xs[0], x_meas)
            checked += 1
            x = x_meas
        else:
            u, stats = solver.step(x, t)
    assert checked == 11
    # HPIPM (the scenario's backend) takes the feedback by sensitivity where the active set stays, else solves
    assert set(paths) <= {"sensitivity", "solve"} and "sensitivity" in paths


def test_a_cheap_qp_is_left_to_the_feedback_and_an_expensive_one_prepared(params):
    """The preparation solves the QP at the predicted state only when the last QP took more than
    `CHEAP_QP_ITERATIONS` (and no refusal asked it to wait): fig4a's QPs in front of its tunnel take 9-31 iterations
    and are prepared, those of the free flight after it 2-3 and are solved in the feedback; both kinds occur."""
    scenario = _with_backend(load_scenario(data_dir("ocp") / "fig4a.toml").replace(duration=4.0), "hpipm")
    solver = RtiSolver(params, scenario)
    original, decisions = solver.prepare, []

    def prepare(t):
        before, waiting = solver.last_qp_iterations, solver.preparations_to_skip
        original(t)
        decisions.append((before, waiting, solver.prepared.sensitivity))

    solver.prepare = prepare
    assert run_mpc(params, scenario, solver_object=solver).status == "completed"
    decided = [(before, prepared) for before, waiting, prepared in decisions if before is not None and not waiting]
    cheap = [prepared for before, prepared in decided if before <= CHEAP_QP_ITERATIONS]
    costly = [prepared for before, prepared in decided if before > CHEAP_QP_ITERATIONS]
    assert cheap and costly and not any(cheap) and all(costly), (len(cheap), len(costly))


@pytest.fixture(scope="module")
def recorded_with_rows(params):
    """The QPs of a short fig4a closed loop in its own (extended) mode, soft rows and row screening included."""
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").replace(duration=1.5)
    scenario = _with_backend(scenario, "hpipm")
    solver = RtiSolver(params, scenario)
    recorded = solver.record_qps()
    assert run_mpc(params, scenario, solver_object=solver).status == "completed"
    assert solver.qp.ng > 0
    return solver.qp.structure, recorded


def test_the_sensitivity_feedback_equals_a_one_shot_solve_at_the_measured_dx0(recorded_with_rows):
    """Advanced-step feedback: the QP solved at the predicted state (dx_0 = 0) plus one sensitivity solve along
    dx_0 equals HPIPM's one-shot solve of the same QP with that dx_0 (all rows imposed), primal and multipliers; for
    a dx_0 that changes the active set the sensitivity is refused and the solve equals the one-shot one."""
    structure, recorded = recorded_with_rows
    recorded = recorded[1::4]
    tolerance = QP_TOLERANCE["hpipm"]
    advanced = GaussNewtonQp.__new__(GaussNewtonQp)  # only its backend wrappers are exercised
    advanced.backend = HpipmBackend(structure, tolerance=tolerance, max_iter=200)
    advanced.fallback = None
    one_shot = HpipmBackend(structure, tolerance=tolerance, max_iter=200, screen_rows=False)
    # "speed" can stall on an unscreened QP with dx_0 of 1e-2 (MaxIterations on one QP of this loop at the 1 cm
    # margin): that QP's reference is then solved in HPIPM's "robust" mode (the comparison is of the QP's solution)
    robust = HpipmBackend(structure, tolerance=tolerance, max_iter=200, screen_rows=False, mode="robust")
    assert advanced.has_sensitivity
    rng = np.random.default_rng(4)
    accepted = refused = 0
    for record in recorded:
        direction = rng.standard_normal(S.NX)
        for scale in (1e-6, 1e-3, 1e-2):
            x0 = scale * direction
            advanced.load(record.data)
            assert advanced.solve_prepared().solved
            expected = one_shot.solve(dataclasses.replace(record.data, x0=x0))
            if not expected.solved:
                expected = robust.solve(dataclasses.replace(record.data, x0=x0))
            assert expected.solved, (scale, expected.status, expected.iterations)
            result = advanced.sensitivity_feedback(x0)
            if result is None:  # refused: a (nearly) degenerate constraint's multiplier or slack changed sign
                result = advanced.solve_loaded(x0)
                refused += 1
            else:
                assert result.iterations == 0
                accepted += scale == 1e-6
            assert np.abs(result.dxs[0] - x0).max() < 1e-9  # the embedding, to the equality tolerance
            _compare(result.solution, expected.solution, f"dx_0 of {scale:g}")
    assert accepted >= 0.75 * len(recorded) and refused > len(recorded)  # small dx_0 mostly, large ones not


def test_without_a_sensitivity_the_feedback_solves_the_qp(params, scenario):
    """A backend without ``has_sensitivity`` (Clarabel) keeps the one-phase QP in the feedback."""
    variant = _with_backend(scenario, "clarabel").replace(duration=0.6)
    solver = RtiSolver(params, variant)
    assert not solver.qp.has_sensitivity
    traj = run_mpc(params, variant, solver_object=solver)
    assert traj.status == "completed" and not traj.feedback_sensitivity.any()


class _MeasurementEmbedded:
    """The one-phase RTI as before the two phases: node 0 linearized at the measurement itself."""

    name = "rti"

    def __init__(self, solver):
        self.solver = solver

    @property
    def solution(self):
        return self.solver.solution

    @property
    def ocp(self):
        return self.solver.ocp

    def start_plan(self, x0):
        return self.solver.start_plan(x0)

    def replan(self, x, t):
        return self.solver.replan(x, t)

    def prepare(self, t):
        pass

    def feedback(self, x_hat, t):
        if self.solver.iterate is not None:
            self.solver.iterate.xs[0] = x_hat
        return self.solver.step(x_hat, t)


@pytest.mark.slow
@pytest.mark.parametrize("path", paper_scenarios(), ids=lambda p: p.stem)
def test_the_two_phase_loop_passes_like_the_one_phase_loop(params, path):
    """Every paper scenario: reached, collision-free, with clearances within 5 mm of the one-phase RTI's."""
    scenario = load_scenario(path)
    two_phase = summarize(run_mpc(params, scenario, solver_object=RtiSolver(params, scenario)), params, scenario)
    one_phase = summarize(run_mpc(params, scenario, solver_object=_MeasurementEmbedded(RtiSolver(params, scenario))),
                          params, scenario)
    for summary in (two_phase, one_phase):
        assert summary.reached and summary.collision_free and summary.faults == 0, summary.status
    assert abs(two_phase.min_clearance_m - one_phase.min_clearance_m) < 0.005



def test_the_linked_folder_names_a_missing_blasfeo(monkeypatch, tmp_path):
    """The optimized build's link folder refuses a library folder without libblasfeo.so, naming it."""
    monkeypatch.setenv("PULLEY_VERIFY_CACHE", str(tmp_path / "cache"))
    empty = tmp_path / "no-blasfeo"
    empty.mkdir()
    with pytest.raises(HpipmLibraryError, match=f"no libblasfeo.so in {empty}"):
        linked_folder(empty)


def test_the_clarabel_replay_reads_a_setting_as_json_or_as_a_string():
    """`benchmarks/clarabel_replay.py --setting NAME=VALUE`: numbers and booleans as JSON, names as strings, and a
    setting without '=' refused, naming it."""
    from benchmarks.clarabel_replay import clarabel_setting

    assert clarabel_setting("direct_solve_method=mkl") == ("direct_solve_method", "mkl")
    assert clarabel_setting("max_threads=2") == ("max_threads", 2)
    assert clarabel_setting("equilibrate_enable=false") == ("equilibrate_enable", False)
    with pytest.raises(SystemExit, match="'max_threads'"):
        clarabel_setting("max_threads")
