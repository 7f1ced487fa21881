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
cannot become active in this QP are left out of the problem Clarabel sees, a soft row together with its slack and the
slack's sign row. Dropping rows changes the sparsity, so the problem solved is a `RowSubset` of the stacked pattern (its
CSC structure and the entries it keeps, computed by masks); the solver of the last subset is updated in place while a QP
needs its rows, and a solver is set up for the new subset otherwise (about 2 ms at N = 40: AMD ordering, the symbolic
factorization, equilibration, the data crossing into Clarabel, as Python lists: `CscLists`). A new solver for a QP with
rows also keeps the rows they become over the next LOOKAHEAD_NODES shifts of the horizon (`lookahead`), and is reused
while it holds every row a QP needs and not too many more (SPARE_FRACTION): in front of a tunnel the rows in reach move
one node per step, and without that every step needed a set-up. A QP with no row in reach gets a solver without rows
(any inequality costs an equality-only QP iterations). After the solve every row left out is checked at the step and the
QP solved again with the violated ones (`base`): the answer is the full QP's, the rows left out with zero slack and zero
multiplier (the sign row of a left-out slack, whose multiplier is not reported, would carry l1).

Negligible entries: the structural patterns hold entries that are zero or rounding noise in a given flight (a planar
flight's cross couplings, 1e-16 and below; a tunnel's rows away from its footprint). A screened solve leaves out of
A every entry of magnitude at most NEGLIGIBLE_ENTRY_FRACTION of the tolerance (its term changes its row by at most
that per unit of step), which thins Clarabel's factor by a fifth to a quarter at N = 40. The entries kept are part
of the `RowSubset`: a QP reuses the solver while none of the entries left out is above the threshold in it.

Two phases: `load` takes the QP's stage blocks (`StackedQp.raw`), screens it and hands Clarabel every number, each
matrix gathered from the blocks in one step (`RowSubset.values`), setting a solver up if the subset changed;
`solve_loaded` changes the 20 numbers of dx_0 = x0 and solves.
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
#: A new solver for a QP with rows also keeps the rows those become over this many shifts of the horizon (a row of
#: node j at nodes j - 1, ..., j - LOOKAHEAD_NODES: `lookahead`), so that the next QPs, whose rows in reach have moved
#: one node per step, fit it without a set-up. Measured on the recorded fig4a and fig4d loops (docs/qp-backends.md):
#: 1 to 4 nodes cut the set-ups by a quarter to a half with the same iterations; 2 gave the fewest set-ups, and 1 and
#: 2 were within noise of each other in time.
LOOKAHEAD_NODES = 2
#: A solver with rows is reused for a QP that needs some of them while it holds no more rows than a new one would
#: (the QP's rows and their look-ahead rows) or than this fraction more than the QP needs, whichever is more: the rows
#: in reach also change at the far end of the horizon and as a tunnel is left, so the look-ahead rows alone rarely
#: cover the next QP's exactly (with that rule alone, the recorded loops saved no set-up).
SPARE_FRACTION = 0.5


def lookahead(soft: np.ndarray, bounds: np.ndarray, structure: QpStructure, nodes: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """The rows (soft (n_slack,), bounds (n_bound,)) together with the rows that they become over the next ``nodes``
    shifts of the horizon: a row of node j is also kept at nodes j - 1, ..., j - nodes."""
    N, nu, ng = structure.N, structure.nu, structure.ng
    by_node = (soft.reshape(N + 1, ng), bounds[:N * nu * 2].reshape(N, -1), bounds[N * nu * 2:].reshape(N, -1))
    kept = [rows.copy() for rows in by_node]
    for shift in range(1, nodes + 1):
        for rows, given in zip(kept, by_node, strict=True):
            rows[:-shift] |= given[shift:]
    soft_kept, u_kept, x_kept = kept
    return soft_kept.ravel(), np.concatenate([u_kept.ravel(), x_kept.ravel()])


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

    __slots__ = ("data", "has_canonical_format", "indices", "indptr", "shape")

    def __init__(self, data: list, indices: list, indptr: list, shape: tuple[int, int]) -> None:
        self.data, self.indices, self.indptr, self.shape = data, indices, indptr, shape
        self.has_canonical_format = True  # sorted row indices, no duplicates (`SparsityMap`)


class RowSubset:
    """The stacked QP with only some of its inequality rows, and of the entries of A only ``entries`` (boolean over
    A's CSC data; all when None): which rows and variables Clarabel sees, the CSC structure of its P and A, the
    entries of the full pattern's data that they keep, and where each comes from in the stage blocks (`StackedQp.raw`),
    so that a QP's numbers are gathered straight from its blocks (`values`)."""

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
        #: the positions in the raw block vectors (`StackedQp.raw`) of the entries kept, and of those left out of A
        self.p_gather, self.a_gather = stacked.p_source[self.p_kept], stacked.a_source[self.a_kept]
        self.left_out_gather = stacked.a_source[self.a_left_out]
        n = self.cols.size
        self._p_lists = (p_indices, p_indptr, (n, n))
        self._a_lists = (a_indices, a_indptr, (self.rows.size, n))

    def fits(self, soft: np.ndarray, bounds: np.ndarray, raw_a: np.ndarray, negligible: float,
             max_rows: int | None = None) -> bool:
        """Whether this subset holds the rows (soft, bounds), in all at most ``max_rows`` rows (None: exactly those
        rows), and, in them, every entry of A (from the raw block vector ``raw_a``, `StackedQp.raw`) of magnitude
        above ``negligible``."""
        if max_rows is None:
            rows_fit = np.array_equal(self.soft, soft) and np.array_equal(self.bounds, bounds)
        else:
            rows_fit = (self.size <= max_rows and not np.any(soft & ~self.soft) and not np.any(bounds & ~self.bounds))
        return bool(rows_fit and not np.any(np.abs(raw_a[self.left_out_gather]) > negligible))

    def values(self, raw_p: np.ndarray, q: np.ndarray, raw_a: np.ndarray, b: np.ndarray
               ) -> tuple[list, list, list, list]:
        """This subset's P data, q, A data and b, as lists (`CscLists`), gathered from the raw block vectors
        (`StackedQp.raw`): the same numbers as the subset's entries of `StackedQp.stack`, in one gather each."""
        return (raw_p[self.p_gather].tolist(), q[self.cols].tolist(), raw_a[self.a_gather].tolist(),
                b[self.rows].tolist())

    def cones(self) -> list:
        cones = [clarabel.ZeroConeT(self.n_eq)]
        return [*cones, clarabel.NonnegativeConeT(self.n_ineq)] if self.n_ineq else cones

    def solver(self, raw_p: np.ndarray, q: np.ndarray, raw_a: np.ndarray, b: np.ndarray,
               settings: clarabel.DefaultSettings) -> clarabel.DefaultSolver:
        """A Clarabel solver set up for this subset of a QP (its raw block vectors, `StackedQp.raw`), the data
        handed over as lists (`CscLists`)."""
        p_data, q_data, a_data, b_data = self.values(raw_p, q, raw_a, b)
        return clarabel.DefaultSolver(CscLists(p_data, *self._p_lists), q_data, CscLists(a_data, *self._a_lists),
                                      b_data, self.cones(), settings)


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
        self.raw_p_size = size_q + size_s + size_r + self.n_slack  #: length of `raw`'s P blocks
        rows, cols, source = np.concatenate(rows), np.concatenate(cols), np.concatenate(source)
        self.P_map = SparsityMap(rows, cols, (self.nz, self.nz))
        self.p_source = self.P_map.data(source)  #: each CSC entry of P: its position in `raw`'s P blocks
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
        self.a_source = self.A_map.data(source)  #: each CSC entry of A: its position in `raw`'s A blocks
        self._slack_signs = np.zeros(self.n_slack)

    def stack(self, data: StageQp) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P data (upper triangle, CSC order), q, A data (CSC order), b) of ``data``: the readable reference of
        `RowSubset.values`."""
        raw_p, q, raw_a, b = self.raw(data)
        return raw_p[self.p_source], q, raw_a[self.a_source], b

    def raw(self, data: StageQp) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(the blocks of P's entries, q, the blocks of A's entries, b) of ``data``: P's and A's entries are these
        blocks' flat vectors, indexed by the patterns' sources (`stack`, `RowSubset.values`); q and b are the
        stacked vectors."""
        raw_p = np.concatenate([data.Q.ravel(), data.S.ravel(), data.R.ravel(), self._l2_tiled])
        q = np.empty(self.nz)
        primal = q[:self.n_primal]
        primal[:-self.structure.nx].reshape(self.structure.N, -1)[:, :self.structure.nx] = data.q[:-1]
        primal[:-self.structure.nx].reshape(self.structure.N, -1)[:, self.structure.nx:] = data.r
        primal[-self.structure.nx:] = data.q[-1]
        q[self.n_primal:] = self._l1_tiled
        raw_a = np.concatenate([data.A.ravel(), data.B.ravel(), data.Gx.ravel(), data.Gu.ravel(), (-1.0, 1.0)])
        b = np.concatenate([data.x0, -data.b.ravel(), np.stack([data.u_high, -data.u_low], axis=-1).ravel(),
                            np.stack([data.x_high, -data.x_low], axis=-1).ravel(), -data.g.ravel(),
                            self._slack_signs])
        return raw_p, q, raw_a, b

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


def _settings(tolerance: float, max_iter: int, overrides: dict) -> clarabel.DefaultSettings:
    """Clarabel's settings for the backend (`ClarabelBackend`), ``overrides`` by name."""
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
    return settings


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
                 screen_rows: bool = True, lookahead_nodes: int = LOOKAHEAD_NODES,
                 settings: dict | None = None) -> None:
        if lookahead_nodes < 0:
            raise ValueError(f"lookahead_nodes must be a number of nodes >= 0, got {lookahead_nodes}")
        self.structure, self.screen_rows = structure, screen_rows
        self.lookahead_nodes = lookahead_nodes  #: nodes of look-ahead of a new solver's rows (LOOKAHEAD_NODES)
        overrides = dict(DEFAULT_SETTINGS, **(settings or {}))
        stacked = self.stacked = StackedQp(structure)
        self.settings, self.setting_overrides = _settings(tolerance, max_iter, overrides), overrides
        self._all_rows = stacked.all_rows()
        p_placeholder = np.zeros(stacked.raw_p_size)  # raw vectors (`StackedQp.raw`): ones on P's diagonal
        p_placeholder[stacked.p_source[stacked.diagonal_mask]] = 1.0
        a_placeholder = np.concatenate([np.zeros(stacked.placeholder_size), (-1.0, 1.0)])
        self._subset = self._all_rows
        self._x0_rows = list(range(structure.nx))
        self._solver = self._set_up(self._subset, p_placeholder, np.zeros(stacked.nz), a_placeholder,
                                    np.zeros(stacked.n_eq + stacked.n_ineq))
        self._loaded: tuple | None = None  # (data, raw P blocks, q, raw A blocks, b) of the loaded QP (`raw`)
        self._step_reach: tuple[np.ndarray, np.ndarray] | None = None  # |dx|, |du| per component, last solve
        self.setups = 1  #: Clarabel solvers set up so far (one per change of the rows kept)
        self.screened_resolves = 0  #: solves repeated because a row left out was violated (module docstring)
        self.masked_rows = 0  #: soft rows and bounds left out of the last solve
        #: entries of A of magnitude at most this are negligible (NEGLIGIBLE_ENTRY_FRACTION)
        self.negligible = NEGLIGIBLE_ENTRY_FRACTION * tolerance
        self.left_out_entries = 0  #: negligible entries of A left out of the last solve

    def _set_up(self, subset: RowSubset, raw_p, q, raw_a, b) -> clarabel.DefaultSolver:
        return subset.solver(raw_p, q, raw_a, b, self.settings)

    # --- the two phases --------------------------------------------------------------------------------------
    def solve(self, data: StageQp) -> QpResult:
        self.load(data)
        return self._solve(data)

    def load(self, data: StageQp) -> None:
        """Stack ``data``, choose the rows it needs and hand every number to a solver for them."""
        self.structure.check(data)
        self._loaded = (data, *self.stacked.raw(data))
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
        data, raw_p, q, raw_a, b = self._loaded
        data = replace(data, x0=np.ascontiguousarray(x0, dtype=float))
        b = b.copy()
        b[:self.structure.nx] = x0
        self._loaded = (data, raw_p, q, raw_a, b)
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
        """Choose the solver for a QP that needs the rows (soft, bounds) and hand it the loaded numbers: the current
        solver if it holds those rows, at most as many as SPARE_FRACTION allows, and every entry of A that is not
        negligible; else a new one with those rows and their look-ahead rows (`lookahead`). A QP without rows in
        reach gets a solver without rows (any inequality costs an equality-only QP interior-point iterations)."""
        raw_a = self._loaded[3]
        needed = int(soft.sum() + bounds.sum())
        if self.lookahead_nodes and needed:
            kept_soft, kept_bounds = lookahead(soft, bounds, self.structure, self.lookahead_nodes)
            max_rows = max(int(kept_soft.sum() + kept_bounds.sum()), needed + int(SPARE_FRACTION * needed))
        else:
            kept_soft, kept_bounds, max_rows = soft, bounds, None
        subset = self._subset
        if not subset.fits(soft, bounds, raw_a, self.negligible, max_rows):
            if self._all_rows.fits(kept_soft, kept_bounds, raw_a, self.negligible):
                subset = self._all_rows
            else:
                subset = self._new_subset(kept_soft, kept_bounds)
        self._use_subset(subset)

    def _new_subset(self, soft: np.ndarray, bounds: np.ndarray) -> RowSubset:
        """The rows (soft, bounds) with the entries of A of the loaded QP that are not negligible (with a margin of
        NEGLIGIBLE_ENTRY_MARGIN, so that entries near the threshold do not call for a new solver each QP)."""
        stacked = self.stacked
        a_data = self._loaded[3][stacked.a_source]
        return RowSubset(stacked, soft, bounds, np.abs(a_data) > self.negligible / NEGLIGIBLE_ENTRY_MARGIN)

    def _use_subset(self, subset: RowSubset) -> None:
        _, raw_p, q, raw_a, b = self._loaded
        if subset is self._subset:
            # Python lists cross into Clarabel faster than numpy arrays (1.0 against 1.5 ms for P and A at N = 40)
            p_data, q_data, a_data, b_data = subset.values(raw_p, q, raw_a, b)
            self._solver.update(P=p_data, q=q_data, A=a_data, b=b_data)
        else:
            self._solver = self._set_up(subset, raw_p, q, raw_a, b)
            self._subset = subset
            self.setups += 1

    def _solve(self, data: StageQp) -> QpResult:
        start = time.perf_counter()
        solution, status, z_subset, iterations = self._interior_point()
        if self.screen_rows:
            x_bounded = self.structure.x_bounded
            for round_ in range(SCREEN_ROUNDS + 1):
                if status not in CLARABEL_SOLVED:
                    break
                dxs, dus = self._step(z_subset)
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
                solution, status, z_subset, more = self._interior_point()
                iterations += more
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

    def _interior_point(self) -> tuple[object, str, np.ndarray, int]:
        """Clarabel's solve: (its solution, status, primal solution, iterations); the primal solution is read once
        (each read of ``solution.x`` builds a new list)."""
        solution = self._solver.solve()
        return solution, str(solution.status), np.asarray(solution.x), int(solution.iterations)

    def _step(self, z_subset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dxs, dus) of a solution of the current subset (the primal variables come first in every subset)."""
        st = self.structure
        N, nx, nu = st.N, st.nx, st.nu
        stages = z_subset[:N * (nx + nu)].reshape(N, nx + nu)
        return np.vstack([stages[:, :nx], z_subset[None, N * (nx + nu):self.stacked.n_primal]]), stages[:, nx:]
