"""Clarabel (a sparse interior point on the whole KKT system) as a QP backend.

The stage-wise QP is stacked once into a fixed sparsity pattern of structural nonzeros (those of the stage blocks'
patterns in `QpStructure`); each solve gathers the stage numbers into the CSC data by precomputed index maps (no
Python loop over the horizon). Explicit zeros inside the pattern are kept, so the pattern never changes.

Stacked layout: z = [dx_0, du_0, dx_1, du_1, ..., dx_{N-1}, du_{N-1}, dx_N, s_0, ..., s_N]; rows of A z + s = b: the
20 rows dx_0 = x0 and the N * 20 shooting gaps (zero cone), then the bound rows (+-1 times one variable, ordered
(k, i, upper/lower)), the (N + 1) ng soft rows ``Gx_k dx_k + Gu_k du_k - s_k <= -g_k`` and the (N + 1) ng slack
signs ``-s_k <= 0`` (nonnegative cone). Clarabel's convention (P z + q + A' y = 0, y >= 0 on the nonnegative cone)
is the backends' convention, so the multipliers need no sign change.

Row screening (``screen_rows``, on by default; `base`'s rule, shared with HPIPM): the soft rows and the bounds that
cannot become active in this QP are left out of the problem Clarabel sees, a soft row together with its slack and
the slack's sign row. Dropping rows changes the sparsity, so the problem solved is a `RowSubset` of the stacked
pattern (its CSC structure and the entries it keeps, computed by masks); the solver of the last subset is updated in
place while a QP needs exactly its rows, and a solver is set up for the new subset otherwise (about 2 ms at N = 40:
AMD ordering, the symbolic factorization, equilibration, the data crossing into Clarabel, as Python lists:
`CscLists`). A solver kept with rows the QP does not need was
measured slower: each inactive row costs Clarabel's interior point iterations. After the solve every row left out is
checked at the step and the QP solved again with the violated ones (`base`): the answer is the full QP's, the rows
left out with zero slack and zero multiplier (the sign row of a left-out slack, whose multiplier is not reported,
would carry l1).

Negligible entries: the structural patterns hold entries that are zero or rounding noise in a given flight (a planar
flight's cross couplings, 1e-16 and below; a tunnel's rows away from its footprint). A screened solve leaves out of
A every entry of magnitude at most NEGLIGIBLE_ENTRY_FRACTION of the tolerance (its term changes its row by at most
that per unit of step), which thins Clarabel's factor by a fifth to a quarter at N = 40. The entries kept are part
of the `RowSubset`: a QP reuses the solver while none of the entries left out is above the threshold in it.

Two phases: `load` stacks the QP, screens it and hands Clarabel every number (setting a solver up if the subset
changed); `solve_loaded` changes the 20 numbers of dx_0 = x0 and solves.
"""

from __future__ import annotations

import time
from dataclasses import replace

import clarabel
import numpy as np
import scipy.sparse as sp

from pulley_verify.ocp.backends.base import (
    SCREEN_ROUNDS,
    QpResult,
    QpStructure,
    StageQp,
    StagewiseSolution,
    bounds_in_reach,
    failed_solution,
    rows_in_reach,
    step_reach,
    violated_bounds,
    violated_rows,
)

#: Settings beyond the required ones (measured on fig4a at N = 40: docs/qp-backends.md).
DEFAULT_SETTINGS: dict = {}
#: Clarabel statuses whose solution is used.
CLARABEL_SOLVED = ("Solved", "AlmostSolved")
#: An entry of A whose magnitude is at most this fraction of the solver's tolerance is negligible, and left out of a
#: screened solve's matrices: its term changes its row by at most 1e-5 of the tolerance per unit of step, and the
#: stationarity of its column by that per unit of multiplier (1e-3 and 1e-4 moved the RTI fixed point of
#: tests/test_ocp.py, whose QPs at 1e-9 must give steps below 1e-11: docs/qp-backends.md).
NEGLIGIBLE_ENTRY_FRACTION = 1e-5
#: A new solver keeps the entries above the negligible threshold / this, so that the next QPs' entries fit it.
NEGLIGIBLE_ENTRY_MARGIN = 100.0


class SparsityMap:
    """A CSC pattern built once from (row, col) entries, with the map from entry order to CSC data order."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        order = np.arange(1, rows.size + 1, dtype=float)
        matrix = sp.csc_matrix((order, (rows, cols)), shape=shape)
        matrix.sort_indices()
        if matrix.nnz != rows.size:
            raise ValueError("duplicate entries in a QP sparsity pattern")
        self.to_csc = (matrix.data - 1).astype(np.int64)  # csc.data[j] = entry to_csc[j]
        self.indices, self.indptr, self.shape = matrix.indices.copy(), matrix.indptr.copy(), shape
        self.nnz = rows.size
        self.columns = np.repeat(np.arange(shape[1]), np.diff(self.indptr))  #: column of each CSC entry

    def matrix_from_data(self, data: np.ndarray) -> sp.csc_matrix:
        """CSC matrix with the pattern's structure (explicit zeros kept) and data in CSC order."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)

    def data(self, entry_values: np.ndarray) -> np.ndarray:
        return entry_values[self.to_csc]

    def submatrix(self, keep_rows: np.ndarray, keep_cols: np.ndarray, keep_entries: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, list, list]:
        """The pattern restricted to the rows and columns where ``keep_rows`` and ``keep_cols`` are True and to the
        entries where ``keep_entries`` is (all when None), renumbered: (the entries in those rows and columns, the
        entries kept (both boolean over the CSC data, the kept data in CSC order), indices, indptr (lists))."""
        inside = keep_rows[self.indices] & keep_cols[self.columns]
        kept = inside if keep_entries is None else inside & keep_entries
        new_row = np.cumsum(keep_rows) - 1
        counts = np.bincount(self.columns[kept], minlength=self.shape[1])[keep_cols]
        indptr = np.zeros(counts.size + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        return inside, kept, new_row[self.indices[kept]].tolist(), indptr.tolist()


class CscLists:
    """A CSC matrix as Python lists, in the attributes through which Clarabel's Python binding reads a scipy CSC
    matrix (it converts each element: from lists about 1 ms faster per set-up at N = 40 than from numpy arrays)."""

    __slots__ = ("data", "indices", "indptr", "shape", "has_canonical_format")

    def __init__(self, data: np.ndarray, indices: list, indptr: list, shape: tuple[int, int]) -> None:
        self.data, self.indices, self.indptr, self.shape = data.tolist(), indices, indptr, shape
        self.has_canonical_format = True  # sorted row indices, no duplicates (`SparsityMap`)


class RowSubset:
    """The stacked QP with only some of its inequality rows, and of the entries of A only ``entries`` (boolean over
    A's CSC data; all when None): which rows and variables Clarabel sees, the CSC structure of its P and A, and the
    entries of the full pattern's data that they keep."""

    def __init__(self, stacked: StackedQp, soft: np.ndarray, bounds: np.ndarray,
                 entries: np.ndarray | None = None) -> None:
        self.soft, self.bounds = soft, bounds  #: boolean, the kept soft rows (n_slack,) and bound rows (n_bound,)
        self.size = int(soft.sum() + bounds.sum())
        keep_cols = np.concatenate([np.ones(stacked.n_primal, dtype=bool), soft])
        keep_rows = np.concatenate([np.ones(stacked.n_eq, dtype=bool), bounds, soft, soft])
        self.cols, self.rows = np.flatnonzero(keep_cols), np.flatnonzero(keep_rows)
        self.n_eq, self.n_ineq = stacked.n_eq, self.rows.size - stacked.n_eq
        _, self.p_kept, p_indices, p_indptr = stacked.P_map.submatrix(keep_cols, keep_cols)
        a_inside, self.a_kept, a_indices, a_indptr = stacked.A_map.submatrix(keep_rows, keep_cols, entries)
        #: entries of A in this subset's rows and columns that it leaves out (CSC data positions)
        self.a_left_out = np.flatnonzero(a_inside & ~self.a_kept)
        n = self.cols.size
        self._p_lists = (p_indices, p_indptr, (n, n))
        self._a_lists = (a_indices, a_indptr, (self.rows.size, n))

    def fits(self, soft: np.ndarray, bounds: np.ndarray, a_data: np.ndarray, negligible: float) -> bool:
        """Whether this subset has exactly the rows (soft, bounds) and, in them, every entry of A (CSC data
        ``a_data``) of magnitude above ``negligible``."""
        return bool(np.array_equal(self.soft, soft) and np.array_equal(self.bounds, bounds)
                    and not np.any(np.abs(a_data[self.a_left_out]) > negligible))

    def cones(self) -> list:
        cones = [clarabel.ZeroConeT(self.n_eq)]
        return [*cones, clarabel.NonnegativeConeT(self.n_ineq)] if self.n_ineq else cones

    def solver(self, p_data: np.ndarray, q: np.ndarray, a_data: np.ndarray, b: np.ndarray,
               settings: clarabel.DefaultSettings) -> clarabel.DefaultSolver:
        """A Clarabel solver set up for this subset of the stacked data (handed over as lists, `CscLists`)."""
        return clarabel.DefaultSolver(CscLists(p_data[self.p_kept], *self._p_lists), q[self.cols].tolist(),
                                      CscLists(a_data[self.a_kept], *self._a_lists), b[self.rows].tolist(),
                                      self.cones(), settings)


class StackedQp:
    """The stage-wise QP of a `QpStructure` as one sparse problem 1/2 z'Pz + q'z s.t. A z + s = b, s in cones."""

    def __init__(self, structure: QpStructure) -> None:
        st = self.structure = structure
        N, nx, nu, ng = st.N, st.nx, st.nu, st.ng
        self.n_primal = N * (nx + nu) + nx
        self.n_slack = (N + 1) * ng
        self.nz = self.n_primal + self.n_slack
        self.x_offset = (nx + nu) * np.arange(N + 1)
        self.u_offset = self.x_offset[:N] + nx
        self._build_hessian()
        self._build_constraints()

    def _build_hessian(self) -> None:
        """Upper-triangular entries of P, each with its flat index into [Q, S, R, l2 tiled (N + 1, ng)]."""
        st = self.structure
        N, nx, nu = st.N, st.nx, st.nu
        size_q, size_s, size_r = (N + 1) * nx * nx, N * nu * nx, N * nu * nu
        rows, cols, source = [], [], []
        iq, jq = np.nonzero(np.triu(st.patterns["Q"]))
        i_s, j_s = np.nonzero(st.patterns["S"])  # S[k, i, j] couples u_k[i] and x_k[j]: entry (x j, u i)
        ir, jr = np.nonzero(np.triu(st.patterns["R"]))
        for k in range(N):
            x0, u0 = self.x_offset[k], self.u_offset[k]
            rows += [x0 + iq, x0 + j_s, u0 + ir]
            cols += [x0 + jq, u0 + i_s, u0 + jr]
            source += [k * nx * nx + iq * nx + jq, size_q + k * nu * nx + i_s * nx + j_s,
                       size_q + size_s + k * nu * nu + ir * nu + jr]
        iN, jN = np.nonzero(np.triu(st.patterns["Q_N"]))
        rows.append(self.x_offset[N] + iN)
        cols.append(self.x_offset[N] + jN)
        source.append(N * nx * nx + iN * nx + jN)
        slack = self.n_primal + np.arange(self.n_slack)
        rows.append(slack)
        cols.append(slack)
        source.append(size_q + size_s + size_r + np.arange(self.n_slack))
        rows, cols, source = np.concatenate(rows), np.concatenate(cols), np.concatenate(source)
        self.P_map = SparsityMap(rows, cols, (self.nz, self.nz))
        self._p_source = self.P_map.data(source)
        self.diagonal_mask = (rows == cols)[self.P_map.to_csc]  #: diagonal entries of P in its CSC data
        self._l2_tiled = np.tile(st.soft.l2, N + 1)
        self._l1_tiled = np.tile(st.soft.l1, N + 1)

    def _build_constraints(self) -> None:
        """Entries of A, each with its flat index into [A, B, Gx, Gu, -1, +1]."""
        st = self.structure
        N, nx, nu, ng = st.N, st.nx, st.nu, st.ng
        size_a, size_b, size_gx, size_gu = N * nx * nx, N * nx * nu, (N + 1) * ng * nx, N * ng * nu
        minus_one = size_a + size_b + size_gx + size_gu
        plus_one = minus_one + 1
        self.placeholder_size = minus_one
        rows, cols, source = [np.arange(nx)], [np.arange(nx)], [np.full(nx, plus_one)]  # dx_0 = x0
        ia, ja = np.nonzero(st.patterns["A"])
        ib, jb = np.nonzero(st.patterns["B"])
        for k in range(N):
            r0 = nx + k * nx
            rows += [r0 + ia, r0 + ib, r0 + np.arange(nx)]
            cols += [self.x_offset[k] + ja, self.u_offset[k] + jb, self.x_offset[k + 1] + np.arange(nx)]
            source += [k * nx * nx + ia * nx + ja, size_a + k * nx * nu + ib * nu + jb, np.full(nx, minus_one)]
        self.n_eq = nx + N * nx
        # bounds, ordered (k, i, upper/lower) for the inputs, then (k, j, upper/lower) for the states
        k_u, i_u, up_u = (a.ravel() for a in np.meshgrid(np.arange(N), np.arange(nu), [True, False], indexing="ij"))
        k_x, j_x, up_x = (a.ravel() for a in np.meshgrid(np.arange(1, N + 1), np.arange(st.nxb), [True, False],
                                                         indexing="ij"))
        self.n_bound = k_u.size + k_x.size
        rows.append(self.n_eq + np.arange(self.n_bound))
        cols.append(np.concatenate([self.u_offset[k_u] + i_u, self.x_offset[k_x] + st.x_bounded[j_x]]))
        source.append(np.where(np.concatenate([up_u, up_x]), plus_one, minus_one))
        # soft rows, then slack signs
        self.soft_row0 = self.n_eq + self.n_bound
        igx, jgx = np.nonzero(st.patterns["Gx"])
        igu, jgu = np.nonzero(st.patterns["Gu"])
        for k in range(N + 1):
            r0 = self.soft_row0 + k * ng
            rows.append(r0 + igx)
            cols.append(self.x_offset[k] + jgx)
            source.append(size_a + size_b + k * ng * nx + igx * nx + jgx)
            if k < N:
                rows.append(r0 + igu)
                cols.append(self.u_offset[k] + jgu)
                source.append(size_a + size_b + size_gx + k * ng * nu + igu * nu + jgu)
        slack = np.arange(self.n_slack)
        rows += [self.soft_row0 + slack, self.soft_row0 + self.n_slack + slack]
        cols += [self.n_primal + slack, self.n_primal + slack]
        source += [np.full(self.n_slack, minus_one), np.full(self.n_slack, minus_one)]
        self.n_ineq = self.n_bound + 2 * self.n_slack
        rows, cols, source = np.concatenate(rows), np.concatenate(cols), np.concatenate(source)
        self.A_map = SparsityMap(rows, cols, (self.n_eq + self.n_ineq, self.nz))
        self._a_source = self.A_map.data(source)
        self._slack_signs = np.zeros(self.n_slack)

    def stack(self, data: StageQp) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P data (upper triangle, CSC order), q, A data (CSC order), b) of ``data``."""
        p_data = np.concatenate([data.Q.ravel(), data.S.ravel(), data.R.ravel(), self._l2_tiled])[self._p_source]
        q = np.empty(self.nz)
        primal = q[:self.n_primal]
        primal[:-self.structure.nx].reshape(self.structure.N, -1)[:, :self.structure.nx] = data.q[:-1]
        primal[:-self.structure.nx].reshape(self.structure.N, -1)[:, self.structure.nx:] = data.r
        primal[-self.structure.nx:] = data.q[-1]
        q[self.n_primal:] = self._l1_tiled
        a_data = np.concatenate([data.A.ravel(), data.B.ravel(), data.Gx.ravel(), data.Gu.ravel(),
                                 (-1.0, 1.0)])[self._a_source]
        b = np.concatenate([data.x0, -data.b.ravel(), np.stack([data.u_high, -data.u_low], axis=-1).ravel(),
                            np.stack([data.x_high, -data.x_low], axis=-1).ravel(), -data.g.ravel(),
                            self._slack_signs])
        return p_data, q, a_data, b

    def all_rows(self) -> RowSubset:
        """The subset of every row: the full stacked QP."""
        return RowSubset(self, np.ones(self.n_slack, dtype=bool), np.ones(self.n_bound, dtype=bool))

    def unstack(self, z: np.ndarray, y: np.ndarray) -> StagewiseSolution:
        """The stage-wise solution of a stacked primal-dual pair."""
        st = self.structure
        N, nx, nu, ng, nxb = st.N, st.nx, st.nu, st.ng, st.nxb
        stages = z[:N * (nx + nu)].reshape(N, nx + nu)
        dxs = np.vstack([stages[:, :nx], z[None, N * (nx + nu):self.n_primal]])
        n_u = 2 * N * nu
        u_bounds = y[self.n_eq:self.n_eq + n_u].reshape(N, nu, 2)
        x_bounds = y[self.n_eq + n_u:self.n_eq + self.n_bound].reshape(N, nxb, 2)
        return StagewiseSolution(
            dxs=dxs, dus=stages[:, nx:].copy(), slacks=z[self.n_primal:].reshape(N + 1, ng).copy(),
            dynamics=y[nx:self.n_eq].reshape(N, nx).copy(), u_upper=u_bounds[:, :, 0].copy(),
            u_lower=u_bounds[:, :, 1].copy(), x_upper=x_bounds[:, :, 0].copy(), x_lower=x_bounds[:, :, 1].copy(),
            rows=y[self.soft_row0:self.soft_row0 + self.n_slack].reshape(N + 1, ng).copy())

    def hessian(self, p_data: np.ndarray) -> sp.csc_matrix:
        """The full symmetric P of stacked data (for checks, not for the loop)."""
        upper = self.P_map.matrix_from_data(p_data)
        return (upper + sp.triu(upper, k=1).T).tocsc()


class ClarabelBackend:
    """Clarabel on the stacked QP, its rows screened (``screen_rows``, module docstring); ``settings`` overrides
    Clarabel's settings by name.

    Settings: presolve and the dropping of explicit zeros are off (required for in-place updates of a fixed
    pattern); iterative refinement is off, which at these tolerances changes the solution by less than the tolerance
    and saves about a quarter of the time. The solver of the full pattern is set up in the constructor, on
    placeholder numbers, so the first MPC step does not pay for it.
    """

    name = "clarabel"
    has_sensitivity = False  #: no sensitivity (`QpBackend`): the feedback solves the QP

    def __init__(self, structure: QpStructure, *, tolerance: float = 1e-7, max_iter: int = 100,
                 screen_rows: bool = True, settings: dict | None = None) -> None:
        self.structure, self.screen_rows = structure, screen_rows
        overrides = dict(DEFAULT_SETTINGS, **(settings or {}))
        stacked = self.stacked = StackedQp(structure)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        settings.input_sparse_dropzeros = False
        settings.iterative_refinement_enable = False
        settings.max_iter = max_iter
        for name in ("tol_gap_abs", "tol_gap_rel", "tol_feas"):
            setattr(settings, name, tolerance)
        for name, value in overrides.items():
            if not hasattr(settings, name):
                raise ValueError(f"Clarabel has no setting {name!r}")
            setattr(settings, name, value)
        self.settings, self.setting_overrides = settings, overrides
        self._all_rows = stacked.all_rows()
        p_placeholder = stacked.diagonal_mask.astype(float)
        a_placeholder = np.concatenate([np.zeros(stacked.placeholder_size), (-1.0, 1.0)])[stacked._a_source]
        self._subset = self._all_rows
        self._x0_rows = list(range(structure.nx))
        self._solver = self._set_up(self._subset, p_placeholder, np.zeros(stacked.nz), a_placeholder,
                                    np.zeros(stacked.n_eq + stacked.n_ineq))
        self._loaded: tuple | None = None  # (data, P data, q, A data, b) of the loaded QP
        self._step_reach: tuple[np.ndarray, np.ndarray] | None = None  # |dx|, |du| per component, last solve
        self.setups = 1  #: Clarabel solvers set up so far (one per change of the rows kept)
        self.screened_resolves = 0  #: solves repeated because a row left out was violated (module docstring)
        self.masked_rows = 0  #: soft rows and bounds left out of the last solve
        #: entries of A of magnitude at most this are negligible (NEGLIGIBLE_ENTRY_FRACTION)
        self.negligible = NEGLIGIBLE_ENTRY_FRACTION * tolerance
        self.left_out_entries = 0  #: negligible entries of A left out of the last solve

    def _set_up(self, subset: RowSubset, p_data, q, a_data, b) -> clarabel.DefaultSolver:
        return subset.solver(p_data, q, a_data, b, self.settings)

    # --- the two phases --------------------------------------------------------------------------------------
    def solve(self, data: StageQp) -> QpResult:
        self.load(data)
        return self._solve(data)

    def load(self, data: StageQp) -> None:
        """Stack ``data``, choose the rows it needs and hand every number to a solver for them."""
        self.structure.check(data)
        p_data, q, a_data, b = self.stacked.stack(data)
        self._loaded = (data, p_data, q, a_data, b)
        if self.screen_rows:
            bounds_u, bounds_x = bounds_in_reach(data, self._step_reach, self.structure.x_bounded)
            self._use_rows(rows_in_reach(data, self._step_reach).ravel(),
                           np.concatenate([bounds_u.ravel(), bounds_x.ravel()]))
        else:
            self._use_subset(self._all_rows)

    def solve_loaded(self, x0: np.ndarray) -> QpResult:
        """Solve the loaded QP with dx_0 fixed to ``x0`` instead (20 numbers of b change)."""
        if self._loaded is None:
            raise RuntimeError(f"{self.name}: solve_loaded before load")
        if x0.shape != (self.structure.nx,):
            raise ValueError(f"x0 must have shape ({self.structure.nx},), got {x0.shape}")
        data, p_data, q, a_data, b = self._loaded
        data = replace(data, x0=np.ascontiguousarray(x0, dtype=float))
        b = b.copy()
        b[:self.structure.nx] = x0
        self._loaded = (data, p_data, q, a_data, b)
        self._solver.update(b=(self._x0_rows, b[:self.structure.nx].tolist()))  # the first rows of every subset
        return self._solve(data)

    def solve_prepared(self) -> QpResult:
        """Solve the loaded QP at its own dx_0."""
        if self._loaded is None:
            raise RuntimeError(f"{self.name}: solve_prepared before load")
        return self._solve(self._loaded[0])

    def sensitivity_feedback(self, x0: np.ndarray) -> QpResult | None:
        """None: this backend has no sensitivity step (`QpBackend`)."""
        return None

    # --- screening -------------------------------------------------------------------------------------------
    def _use_rows(self, soft: np.ndarray, bounds: np.ndarray) -> None:
        """Solve with exactly the rows (soft, bounds): the current solver if it has them and every entry of A that
        is not negligible, else a new one."""
        a_data = self._loaded[3]
        subset = self._subset
        if not subset.fits(soft, bounds, a_data, self.negligible):
            subset = (self._all_rows if self._all_rows.fits(soft, bounds, a_data, self.negligible)
                      else self._new_subset(soft, bounds))
        self._use_subset(subset)

    def _new_subset(self, soft: np.ndarray, bounds: np.ndarray) -> RowSubset:
        """The rows (soft, bounds) with the entries of A of the loaded QP that are not negligible (with a margin of
        NEGLIGIBLE_ENTRY_MARGIN, so that entries near the threshold do not call for a new solver each QP)."""
        return RowSubset(self.stacked, soft, bounds,
                         np.abs(self._loaded[3]) > self.negligible / NEGLIGIBLE_ENTRY_MARGIN)

    def _use_subset(self, subset: RowSubset) -> None:
        _, p_data, q, a_data, b = self._loaded
        if subset is self._subset:
            # Python lists cross into Clarabel faster than numpy arrays (1.0 against 1.5 ms for P and A at N = 40)
            self._solver.update(P=p_data[subset.p_kept].tolist(), q=q[subset.cols].tolist(),
                                A=a_data[subset.a_kept].tolist(), b=b[subset.rows].tolist())
        else:
            self._solver = self._set_up(subset, p_data, q, a_data, b)
            self._subset = subset
            self.setups += 1

    def _solve(self, data: StageQp) -> QpResult:
        start = time.perf_counter()
        solution, iterations = self._interior_point()
        if self.screen_rows:
            x_bounded = self.structure.x_bounded
            for round_ in range(SCREEN_ROUNDS + 1):
                if str(solution.status) not in CLARABEL_SOLVED:
                    break
                dxs, dus = self._step(np.asarray(solution.x))
                subset = self._subset
                soft = violated_rows(data, dxs, dus).ravel() & ~subset.soft
                bounds_u, bounds_x = violated_bounds(data, dxs, dus, x_bounded)
                bounds = np.concatenate([bounds_u.ravel(), bounds_x.ravel()]) & ~subset.bounds
                if not (soft.any() or bounds.any()):
                    break
                if round_ < SCREEN_ROUNDS:
                    self._use_subset(self._new_subset(subset.soft | soft, subset.bounds | bounds))
                else:
                    self._use_subset(self._all_rows)
                self.screened_resolves += 1
                solution, more = self._interior_point()
                iterations += more
        status = str(solution.status)
        z_subset = np.asarray(solution.x)
        solved = status in CLARABEL_SOLVED and bool(np.all(np.isfinite(z_subset)))
        subset, stacked = self._subset, self.stacked
        self.masked_rows = self._all_rows.size - subset.size
        self.left_out_entries = int(subset.a_left_out.size)
        if not np.all(np.isfinite(z_subset)):
            return QpResult(solution=failed_solution(self.structure), status=status, solved=False,
                            iterations=iterations, solve_time=time.perf_counter() - start)
        z = np.zeros(stacked.nz)
        z[subset.cols] = z_subset
        y = np.zeros(stacked.n_eq + stacked.n_ineq)
        y[subset.rows] = np.asarray(solution.z)
        result = stacked.unstack(z, y)
        if solved and self.screen_rows:
            self._step_reach = step_reach(result.dxs, result.dus)
        return QpResult(solution=result, status=status, solved=solved, iterations=iterations,
                        solve_time=time.perf_counter() - start)

    def _interior_point(self):
        solution = self._solver.solve()
        return solution, int(solution.iterations)

    def _step(self, z_subset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dxs, dus) of a solution of the current subset (the primal variables come first in every subset)."""
        st = self.structure
        N, nx, nu = st.N, st.nx, st.nu
        stages = z_subset[:N * (nx + nu)].reshape(N, nx + nu)
        return np.vstack([stages[:, :nx], z_subset[None, N * (nx + nu):self.stacked.n_primal]]), stages[:, nx:]
