"""HPIPM (Frison and Diehl's Riccati-based interior point, bundled with CasADi) as a QP backend.

Our variable order z = [du_0, dx_1, du_1, ..., dx_N] already is HPIPM's stage order [x_0 u_0 x_1 u_1 ... x_N u_N]
with an empty x_0 and an empty u_N, and our equality rows already are its dynamics rows, so no permutation is
needed: the stage sizes are passed as nx = [0, 20, ..., 20], nu = [5, ..., 5, 0], ng = 0 (N + 1 entries each). The
bound rows (each +-1 times one variable) become simple bounds lbx/ubx. The conic is built once; each solve copies
data into fixed buffers by precomputed gathers and evaluates through CasADi's zero-copy `FunctionBuffer`.

Facts about CasADi 3.8's HPIPM interface this relies on (found while building it):
- every variable is boxed; a missing bound becomes +-``inf`` (option, default 1e8) and HPIPM treats it as a real
  constraint: with 1e8 some QPs stall at the iteration limit, with 1e4 none do (|dz| stays below about 10 here);
- H is passed as the full symmetric matrix; the interface halves H and g and doubles the multipliers back;
- the tolerances are res_g_max, res_b_max, res_d_max, res_m_max (no tol_* names); "mode" resets the others;
- only the primal guess reaches HPIPM (dual warm starts are ignored); a primal warm start did not help here;
- the interface lays its per-stage pointer tables over the buffer's result slots, so the input and output
  pointers are bound again before every evaluation (otherwise later calls silently return the first solution).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

from pulley_verify import state as S
from pulley_verify.ocp.qp import GaussNewtonQp, QpData, QpResult

#: HPIPM's return flags (hpipm_common.h).
HPIPM_STATUS = {0: "Solved", 1: "MaxIterations", 2: "MinStep", 3: "NaN", 4: "InconsistentEquality"}
#: Magnitude standing in for an absent bound (see the module docstring).
HPIPM_INF = 1e4


class HpipmBackend:
    """HPIPM on the stage-structured QP of a `GaussNewtonQp`; built once, data copied into fixed buffers."""

    name = "hpipm"

    def __init__(self, qp: GaussNewtonQp, *, mode: str = "balance") -> None:
        nx, nu, N = S.NX, S.NU, qp.N
        if qp.ng:
            raise ValueError(f"CasADi's HPIPM interface has no soft constraints: the QP's {qp.ng} inequality rows "
                             "need the clarabel backend")
        self.qp = qp
        nz, n_eq = qp.nz, qp.n_eq
        # full symmetric Hessian pattern, each entry's source position in P's CSC data
        upper = qp.P_map.matrix_from_data(np.arange(1, qp.P_map.nnz + 1, dtype=float)).tocoo()
        rows, cols, position = upper.row, upper.col, (upper.data - 1).astype(np.int64)
        off = rows != cols
        full = sp.csc_matrix((np.r_[position, position[off]] + 1.0, (np.r_[rows, cols[off]], np.r_[cols, rows[off]])),
                             shape=(nz, nz))
        full.sort_indices()
        self._h_from_p = (full.data - 1).astype(np.int64)
        h_sparsity = ca.Sparsity(nz, nz, full.indptr.tolist(), full.indices.tolist())
        # the equality rows of A, in A's CSC order
        a_rows = qp.A_map.indices
        a_cols = np.repeat(np.arange(nz), np.diff(qp.A_map.indptr))
        equality = a_rows < n_eq
        self._a_from_a = np.flatnonzero(equality)
        counts = np.bincount(a_cols[equality], minlength=nz)
        a_sparsity = ca.Sparsity(n_eq, nz, np.r_[0, np.cumsum(counts)].tolist(), a_rows[equality].tolist())
        # bound rows: +z_j <= b (upper) or -z_j <= b (lower)
        upper_rows = qp.bound_sign > 0
        self._upper_rows, self._lower_rows = np.flatnonzero(upper_rows), np.flatnonzero(~upper_rows)
        self._upper_var, self._lower_var = qp.bound_variable[upper_rows], qp.bound_variable[~upper_rows]
        options = {
            "N": N, "nx": [0] + [nx] * N, "nu": [nu] * N + [0], "ng": [0] * (N + 1), "inf": HPIPM_INF,
            "error_on_fail": False,
            "hpipm": {"mode": mode, "iter_max": qp.max_iter, "res_g_max": qp.tolerance, "res_b_max": qp.tolerance,
                      "res_d_max": qp.tolerance, "res_m_max": qp.tolerance},
        }
        self.solver = ca.conic("gauss_newton_qp", "hpipm", {"h": h_sparsity, "a": a_sparsity}, options)
        self._h, self._g, self._a = np.zeros(h_sparsity.nnz()), np.zeros(nz), np.zeros(a_sparsity.nnz())
        self._lba = np.zeros(n_eq)  # lba = uba: one buffer passed twice
        self._lbx, self._ubx = np.full(nz, -HPIPM_INF), np.full(nz, HPIPM_INF)
        self._x0 = np.zeros(nz)
        self._x, self._lam_a, self._lam_x, self._cost = np.zeros(nz), np.zeros(n_eq), np.zeros(nz), np.zeros(1)
        self._buffer, self._evaluate = self.solver.buffer()
        names_in, names_out = ca.conic_in(), ca.conic_out()
        self._inputs = [(names_in.index(name), memoryview(array)) for name, array in (
            ("h", self._h), ("g", self._g), ("a", self._a), ("lba", self._lba), ("uba", self._lba),
            ("lbx", self._lbx), ("ubx", self._ubx), ("x0", self._x0))]
        self._outputs = [(names_out.index(name), memoryview(array)) for name, array in (
            ("x", self._x), ("cost", self._cost), ("lam_a", self._lam_a), ("lam_x", self._lam_x))]

    def solve(self, data: QpData) -> QpResult:
        qp = self.qp
        np.take(data.P, self._h_from_p, out=self._h)
        self._g[:] = data.q
        np.take(data.A, self._a_from_a, out=self._a)
        self._lba[:] = data.b[:qp.n_eq]
        bounds = data.b[qp.n_eq:]
        self._ubx[self._upper_var] = bounds[self._upper_rows]
        self._lbx[self._lower_var] = -bounds[self._lower_rows]
        for index, view in self._inputs:  # rebound every call (see the module docstring)
            self._buffer.set_arg(index, view)
        for index, view in self._outputs:
            self._buffer.set_res(index, view)
        self._evaluate()
        stats = self._buffer.stats()
        code = int(stats.get("return_status", -1))
        dz = self._x.copy()
        y = np.empty(qp.n_eq + qp.n_ineq)
        y[:qp.n_eq] = self._lam_a  # CasADi's lam_a has Clarabel's sign: H x + g + A' lam_a + lam_x = 0
        y[qp.n_eq:] = np.maximum(self._lam_x[qp.bound_variable] * qp.bound_sign, 0.0)
        solved = code == 0 and bool(np.all(np.isfinite(dz)))
        return QpResult(dz=dz, y=y, status=HPIPM_STATUS.get(code, f"Unknown({code})"), solved=solved,
                        iterations=int(stats.get("iter_count", -1)), solve_time=float(stats.get("t_wall_total", 0.0)))
