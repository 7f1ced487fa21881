"""The Gauss-Newton QP of one SQP iteration, with a sparsity pattern fixed at set-up, solved by Clarabel in place.

Variables z = [du_0, dx_1, du_1, ..., dx_{N-1}, du_{N-1}, dx_N] (dx_0 = 0: the measured state is embedded in the
linearization point). Objective 1/2 z' P z + q' z with P = blockdiag(J_k' J_k) + eps I and q = J_k' r_k.
Constraints in Clarabel's form A z + s = b: the linearized shooting gaps (zero cone), then the input and state
bounds (nonnegative cone).
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from pulley_verify import state as S
from pulley_verify.ocp.transcription import BoundsVectors

#: Levenberg-Marquardt regularization added to the Gauss-Newton Hessian's diagonal.
HESSIAN_REGULARIZATION = 1e-8


@dataclass
class QpResult:
    """One QP solve: the step, the multipliers, Clarabel's status and statistics."""

    dz: np.ndarray
    y: np.ndarray  #: multipliers of A z + s = b (Clarabel's z)
    status: str
    solved: bool
    iterations: int
    solve_time: float  #: s, Clarabel's own timer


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

    def matrix_from_data(self, data: np.ndarray) -> sp.csc_matrix:
        """CSC matrix with the pattern's structure (explicit zeros kept) and data in CSC order."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)

    def data(self, entry_values: np.ndarray) -> np.ndarray:
        return entry_values[self.to_csc]


class GaussNewtonQp:
    """Fixed-structure QP of a horizon of N intervals, and a Clarabel solver updated in place each solve."""

    def __init__(self, N: int, nr: int, nr_terminal: int, bounds: BoundsVectors, *, tolerance: float = 1e-7,
                 max_iter: int = 100) -> None:
        nx, nu = S.NX, S.NU
        self.N, self.nr = N, nr
        self.bounds = bounds
        self.nz = nu + (N - 1) * (nx + nu) + nx
        # offsets of u_k and x_k in z (x_0 is not a variable)
        self.u_offset = np.array([0] + [nu + (k - 1) * (nx + nu) + nx for k in range(1, N)])
        self.x_offset = np.array([-1] + [nu + (k - 1) * (nx + nu) for k in range(1, N + 1)])
        self._build_hessian_pattern()
        self._build_constraint_pattern()
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.presolve_enable = False
        self.settings.input_sparse_dropzeros = False
        self.settings.max_iter = max_iter
        for name in ("tol_gap_abs", "tol_gap_rel", "tol_feas"):
            setattr(self.settings, name, tolerance)
        self._solver: clarabel.DefaultSolver | None = None
        self.cones = [clarabel.ZeroConeT(self.n_eq), clarabel.NonnegativeConeT(self.n_ineq)]

    # --- patterns ----------------------------------------------------------------------------------------------
    def _build_hessian_pattern(self) -> None:
        nx, nu, N = S.NX, S.NU, self.N
        blocks = [(0, nu)] + [(self.x_offset[k], nx + nu) for k in range(1, N)] + [(self.x_offset[N], nx)]
        rows, cols = [], []
        for start, size in blocks:
            r, c = np.triu_indices(size)
            rows.append(start + r)
            cols.append(start + c)
        self._hess_blocks = blocks
        self.P_map = SparsityMap(np.concatenate(rows), np.concatenate(cols), (self.nz, self.nz))

    def _build_constraint_pattern(self) -> None:
        nx, nu, N, b = S.NX, S.NU, self.N, self.bounds
        rows, cols, const = [], [], []
        # dynamics rows k*nx..: A_k dx_k + B_k du_k - dx_{k+1}
        self._a_entries = []  # (k, slice into entry array) for A_k, B_k blocks
        count = 0
        for k in range(N):
            r0 = k * nx
            if k >= 1:
                rr, cc = np.meshgrid(np.arange(nx), np.arange(nx), indexing="ij")
                rows.append(r0 + rr.ravel())
                cols.append(self.x_offset[k] + cc.ravel())
                const.append(np.full(nx * nx, np.nan))
                count += nx * nx
            rr, cc = np.meshgrid(np.arange(nx), np.arange(nu), indexing="ij")
            rows.append(r0 + rr.ravel())
            cols.append(self.u_offset[k] + cc.ravel())
            const.append(np.full(nx * nu, np.nan))
            count += nx * nu
            rows.append(r0 + np.arange(nx))
            cols.append(self.x_offset[k + 1] + np.arange(nx))
            const.append(-np.ones(nx))
            count += nx
        self.n_eq = N * nx
        row = self.n_eq
        ineq_rows_u = []
        for k in range(N):
            for i in range(nu):
                for sign in (1.0, -1.0):
                    rows.append(np.array([row]))
                    cols.append(np.array([self.u_offset[k] + i]))
                    const.append(np.array([sign]))
                    ineq_rows_u.append((k, i, sign))
                    row += 1
        ineq_rows_x = []
        for k in range(1, N + 1):
            for j, i in enumerate(b.x_index):
                for sign in (1.0, -1.0):
                    rows.append(np.array([row]))
                    cols.append(np.array([self.x_offset[k] + i]))
                    const.append(np.array([sign]))
                    ineq_rows_x.append((k, j, sign))
                    row += 1
        self.n_ineq = row - self.n_eq
        self.A_entries = np.concatenate(const)
        self._a_free = np.isnan(self.A_entries)
        self.A_map = SparsityMap(np.concatenate(rows), np.concatenate(cols), (row, self.nz))
        self._ineq_u = np.array(ineq_rows_u)
        self._ineq_x = np.array(ineq_rows_x)

    # --- assembly ----------------------------------------------------------------------------------------------
    def assemble(self, lin: dict[str, np.ndarray], xs: np.ndarray, us: np.ndarray):
        """P, q, A, b data of the QP at the linearization ``lin`` around (xs, us)."""
        nx, nu, N = S.NX, S.NU, self.N
        jac = np.concatenate([lin["Jx"], lin["Ju"]], axis=2)  # (N, nr, nx + nu)
        hess = np.einsum("kri,krj->kij", jac, jac)
        grad = np.einsum("kri,kr->ki", jac, lin["r"])
        hess_n = lin["Jx_N"].T @ lin["Jx_N"]
        grad_n = lin["Jx_N"].T @ lin["r_N"]
        p_entries, q = [], np.zeros(self.nz)
        iu, ju = np.triu_indices(nu)
        p_entries.append(hess[0, nx:, nx:][iu, ju])
        q[0:nu] = grad[0, nx:]
        iz, jz = np.triu_indices(nx + nu)
        p_entries.append(hess[1:, iz, jz].ravel())
        for k in range(1, N):
            q[self.x_offset[k]:self.x_offset[k] + nx + nu] = grad[k]
        ix, jx = np.triu_indices(nx)
        p_entries.append(hess_n[ix, jx])
        q[self.x_offset[N]:] = grad_n
        p_values = np.concatenate(p_entries)
        p_values[self._diag_positions()] += HESSIAN_REGULARIZATION
        a_values = self.A_entries.copy()
        blocks = []
        for k in range(N):
            if k >= 1:
                blocks.append(lin["A"][k].ravel())
            blocks.append(lin["B"][k].ravel())
        a_values[self._a_free] = np.concatenate(blocks)
        b = np.empty(self.n_eq + self.n_ineq)
        b[:self.n_eq] = (xs[1:] - lin["x_next"]).ravel()
        bounds = self.bounds
        k, i, sign = self._ineq_u[:, 0].astype(int), self._ineq_u[:, 1].astype(int), self._ineq_u[:, 2]
        current = us[k, i]
        b_u = np.where(sign > 0, bounds.u_high[i] - current, current - bounds.u_low[i])
        k, j, sign = self._ineq_x[:, 0].astype(int), self._ineq_x[:, 1].astype(int), self._ineq_x[:, 2]
        current = xs[k, bounds.x_index[j]]
        b_x = np.where(sign > 0, bounds.x_high[j] - current, current - bounds.x_low[j])
        b[self.n_eq:] = np.concatenate([b_u, b_x])
        return self.P_map.data(p_values), q, self.A_map.data(a_values), b

    def _diag_positions(self) -> np.ndarray:
        if not hasattr(self, "_diag"):
            positions, offset = [], 0
            for _, size in self._hess_blocks:
                r, c = np.triu_indices(size)
                positions.append(offset + np.flatnonzero(r == c))
                offset += r.size
            self._diag = np.concatenate(positions)
        return self._diag

    # --- solve -------------------------------------------------------------------------------------------------
    def solve(self, p_data: np.ndarray, q: np.ndarray, a_data: np.ndarray, b: np.ndarray) -> QpResult:
        """Solve with Clarabel: the first call builds the solver, later calls update its data in place."""
        if self._solver is None:
            self._solver = clarabel.DefaultSolver(self.P_map.matrix_from_data(p_data), q,
                                                  self.A_map.matrix_from_data(a_data), b, self.cones, self.settings)
        else:
            self._solver.update(P=p_data, q=q, A=a_data, b=b)
        solution = self._solver.solve()
        status = str(solution.status)
        solved = status in ("Solved", "AlmostSolved")
        dz = np.asarray(solution.x)
        if not np.all(np.isfinite(dz)):
            solved = False
        return QpResult(dz=dz, y=np.asarray(solution.z), status=status, solved=solved,
                        iterations=int(solution.iterations), solve_time=float(solution.solve_time))

    def split(self, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dxs (N + 1, 20) with dx_0 = 0, dus (N, 5)) of a QP step."""
        nx, nu, N = S.NX, S.NU, self.N
        dxs, dus = np.zeros((N + 1, nx)), np.empty((N, nu))
        for k in range(N):
            dus[k] = dz[self.u_offset[k]:self.u_offset[k] + nu]
        for k in range(1, N + 1):
            dxs[k] = dz[self.x_offset[k]:self.x_offset[k] + nx]
        return dxs, dus
