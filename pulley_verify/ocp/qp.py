"""The Gauss-Newton QP of one SQP iteration: a sparsity pattern fixed at set-up, assembled by index gathers.

Variables z = [du_0, dx_1, du_1, ..., dx_{N-1}, du_{N-1}, dx_N] (dx_0 = 0: the measured state is embedded in the
linearization point, so it is not a variable). Objective 1/2 z' P z + q' z with P = blockdiag(J_k' J_k) + eps I and
q = J_k' r_k. Constraints in Clarabel's form A z + s = b: the linearized shooting gaps (zero cone), then the input and
state bounds (nonnegative cone).

The pattern holds only the *structural* nonzeros: those of the CasADi Jacobians (A_k, B_k, J_k) and of J_k' J_k,
so the factorization sees the problem's real sparsity (at N = 24, P has 1.1k entries instead of the 7.7k of dense
stage blocks, and the interior-point step costs about a quarter). Explicit zeros inside the pattern are kept so that
solvers can be updated in place. Assembly is a few array gathers from precomputed index maps: no Python loop over
the horizon.

Backends (`QP_BACKENDS`): Clarabel (the default; sparse LDL of the whole KKT system, updated in place) and HPIPM
(CasADi's bundled Riccati-based interior point, `pulley_verify.ocp.hpipm`). `pulley_verify.ocp.reference` is the same
QP written in cvxpy, against which tests check both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import clarabel
import numpy as np
import scipy.sparse as sp

from pulley_verify import state as S
from pulley_verify.ocp.linearization import Linearization, SoftRowWeights
from pulley_verify.ocp.transcription import BoundsVectors
from pulley_verify.scenario import QP_BACKENDS

#: Levenberg-Marquardt regularization added to the Gauss-Newton Hessian's diagonal.
HESSIAN_REGULARIZATION = 1e-8
#: Clarabel statuses whose solution is used.
CLARABEL_SOLVED = ("Solved", "AlmostSolved")


@dataclass
class QpData:
    """One QP's numbers in the fixed pattern: P (upper triangle) and A as CSC data, q and b dense."""

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    b: np.ndarray

    def __iter__(self):  # (P, q, A, b), as backends take them
        return iter((self.P, self.q, self.A, self.b))


@dataclass
class QpResult:
    """One QP solve: the step, the multipliers, the solver's status and statistics."""

    dz: np.ndarray
    y: np.ndarray  #: multipliers of A z + s = b (Clarabel's convention: stationarity P z + q + A' y = 0)
    status: str
    solved: bool
    iterations: int
    solve_time: float  #: s, the solver's own timer
    slacks: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  #: (N + 1, ng) slacks of the soft rows
    backend: str = ""  #: the backend whose solution this is (the fallback's when the primary failed)


@dataclass(frozen=True)
class StagewiseSolution:
    """A QP solution by stage: primal step, slacks and multipliers (y >= 0 on inequalities; stationarity
    P z + q + A' y = 0 with each row written as ``expression (==, <=) 0``)."""

    dxs: np.ndarray  #: (N + 1, 20), dx_0 = 0
    dus: np.ndarray  #: (N, 5)
    slacks: np.ndarray  #: (N + 1, ng)
    dynamics: np.ndarray  #: (N, 20) multipliers of A_k dx_k + B_k du_k - dx_{k+1} + gap_k = 0
    u_upper: np.ndarray  #: (N, 5) of u_k + du_k <= u_high
    u_lower: np.ndarray  #: (N, 5) of u_k + du_k >= u_low
    x_upper: np.ndarray  #: (N, n_bounded) of the state bounds at nodes 1..N
    x_lower: np.ndarray
    rows: np.ndarray  #: (N + 1, ng) of the soft rows g_k + Gx_k dx_k + Gu_k du_k - s_k <= 0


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

    def matrix_from_data(self, data: np.ndarray) -> sp.csc_matrix:
        """CSC matrix with the pattern's structure (explicit zeros kept) and data in CSC order."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)

    def data(self, entry_values: np.ndarray) -> np.ndarray:
        return entry_values[self.to_csc]


class GaussNewtonQp:
    """Fixed-structure QP of a horizon of N intervals, assembled from a linearization and solved by a backend.

    ``patterns`` holds boolean arrays of the structural nonzeros of the per-interval Jacobians: "A" (20, 20),
    "B" (20, 5), "Jx" (nr, 20), "Ju" (nr, 5), "Jx_N" (nr_N, 20) and of the inequality rows "Gx" (ng, 20), "Gu" (ng, 5)
    (`Transcription.patterns`; without "Gx"/"Gu" there are no rows); dense patterns (all True) are always valid, only
    slower. ``soft`` prices the rows' slacks (`SoftRowWeights`, one entry per row).

    Layout of the stacked problem (what `QpData` and `QpResult.dz`, `QpResult.y` index):
    z = [du_0, dx_1, du_1, ..., dx_{N-1}, du_{N-1}, dx_N, s_0, ..., s_N] (slacks s_k (ng,) last); rows of A z + s = b:
    the N * 20 shooting gaps (zero cone), then the bound rows (`bound_variable`, `bound_sign`), then the (N + 1) ng
    soft rows ``Gx_k dx_k + Gu_k du_k - s_k <= -g_k``, then the (N + 1) ng slack signs ``-s_k <= 0`` (nonnegative cone).
    """

    def __init__(self, N: int, patterns: dict[str, np.ndarray], bounds: BoundsVectors, *,
                 soft: SoftRowWeights | None = None, backend: str = "clarabel", fallback: str = "none",
                 tolerance: float = 1e-7, max_iter: int = 100) -> None:
        nx, nu = S.NX, S.NU
        patterns = {k: np.asarray(v, dtype=bool) for k, v in patterns.items()}
        patterns.setdefault("Gx", np.zeros((0, nx), dtype=bool))
        patterns.setdefault("Gu", np.zeros((0, nu), dtype=bool))
        self.ng = patterns["Gx"].shape[0]
        if patterns["Gx"].shape != (self.ng, nx) or patterns["Gu"].shape != (self.ng, nu):
            raise ValueError(f"row patterns must be (ng, {nx}) and (ng, {nu}), got Gx {patterns['Gx'].shape} and "
                             f"Gu {patterns['Gu'].shape}")
        self.soft = soft if soft is not None else SoftRowWeights.none()
        if self.soft.ng != self.ng:
            raise ValueError(f"{self.soft.ng} soft-row prices for {self.ng} inequality rows")
        self.N, self.bounds, self.patterns = N, bounds, patterns
        self.n_primal = nu + (N - 1) * (nx + nu) + nx
        self.n_slack = (N + 1) * self.ng
        self.nz = self.n_primal + self.n_slack
        # offsets of u_k and x_k in z (x_0 is not a variable), and of the slacks s_k
        self.u_offset = np.array([0] + [nu + (k - 1) * (nx + nu) + nx for k in range(1, N)])
        self.x_offset = np.array([-1] + [nu + (k - 1) * (nx + nu) for k in range(1, N + 1)])
        self.s_offset = self.n_primal + self.ng * np.arange(N + 1)
        self._build_hessian_pattern()
        self._build_constraint_pattern()
        self.tolerance, self.max_iter = tolerance, max_iter
        self.backend_name = backend
        self.backend = make_backend(backend, self)
        self.fallback = None if fallback in ("none", backend) else make_backend(fallback, self)

    # --- patterns ----------------------------------------------------------------------------------------------
    def stage_hessian_pattern(self) -> np.ndarray:
        """(25, 25) structural pattern of J_k' J_k + eps I over [dx_k, du_k]."""
        jac = np.concatenate([self.patterns["Jx"], self.patterns["Ju"]], axis=1).astype(np.int64)
        return ((jac.T @ jac) > 0) | np.eye(S.NX + S.NU, dtype=bool)

    def terminal_hessian_pattern(self) -> np.ndarray:
        jac = self.patterns["Jx_N"].astype(np.int64)
        return ((jac.T @ jac) > 0) | np.eye(S.NX, dtype=bool)

    def _build_hessian_pattern(self) -> None:
        """Upper-triangular entries of P and, for each, its flat index into
        [hess (N,25,25), hess_N (20,20), l2 tiled (N + 1, ng)]."""
        nx, nu, N = S.NX, S.NU, self.N
        stage = np.triu(self.stage_hessian_pattern())
        terminal = np.triu(self.terminal_hessian_pattern())
        block = (nx + nu) ** 2
        rows, cols, source = [], [], []
        for k in range(N):
            local = stage.copy()
            if k == 0:
                local[:nx, :] = False
                local[:, :nx] = False
            i, j = np.nonzero(local)
            offset = np.where(i < nx, self.x_offset[k] + i, self.u_offset[k] + i - nx)
            offset_j = np.where(j < nx, self.x_offset[k] + j, self.u_offset[k] + j - nx)
            rows.append(offset)
            cols.append(offset_j)
            source.append(k * block + i * (nx + nu) + j)
        i, j = np.nonzero(terminal)
        rows.append(self.x_offset[N] + i)
        cols.append(self.x_offset[N] + j)
        source.append(N * block + i * nx + j)
        slack = self.n_primal + np.arange(self.n_slack)
        rows.append(slack)
        cols.append(slack)
        source.append(N * block + nx * nx + np.arange(self.n_slack))
        rows, cols, source = np.concatenate(rows), np.concatenate(cols), np.concatenate(source)
        self.P_map = SparsityMap(rows, cols, (self.nz, self.nz))
        self._p_source = self.P_map.data(source)
        #: the diagonal entries of P in its CSC data
        self.diagonal_mask = (rows == cols)[self.P_map.to_csc]
        self._p_diagonal = ((rows == cols) & (rows < self.n_primal))[self.P_map.to_csc]  # regularized entries
        self._l2_tiled = np.tile(self.soft.l2, N + 1)
        # gradient: q[z index] = grad source, from [grad (N, 25), grad_N (20), l1 tiled (N + 1, ng)]
        q_source = np.empty(self.nz, dtype=np.int64)
        for k in range(N):
            q_source[self.u_offset[k]:self.u_offset[k] + nu] = k * (nx + nu) + nx + np.arange(nu)
            if k >= 1:
                q_source[self.x_offset[k]:self.x_offset[k] + nx] = k * (nx + nu) + np.arange(nx)
        q_source[self.x_offset[N]:self.n_primal] = N * (nx + nu) + np.arange(nx)
        q_source[self.n_primal:] = N * (nx + nu) + nx + np.arange(self.n_slack)
        self._q_source = q_source
        self._l1_tiled = np.tile(self.soft.l1, N + 1)

    def _build_constraint_pattern(self) -> None:
        """Entries of A with their flat index into [A (N,20,20), B (N,20,5), Gx (N+1,ng,20), Gu (N+1,ng,5), -1, +1]."""
        nx, nu, N, ng, b = S.NX, S.NU, self.N, self.ng, self.bounds
        a_pat, b_pat = self.patterns["A"], self.patterns["B"]
        size_a, size_b = N * nx * nx, N * nx * nu
        size_gx, size_gu = (N + 1) * ng * nx, (N + 1) * ng * nu
        minus_one = size_a + size_b + size_gx + size_gu
        plus_one = minus_one + 1
        self._a_variable_size = minus_one
        rows, cols, source = [], [], []
        ia, ja = np.nonzero(a_pat)
        ib, jb = np.nonzero(b_pat)
        for k in range(N):
            r0 = k * nx
            if k >= 1:  # A_k dx_k
                rows.append(r0 + ia)
                cols.append(self.x_offset[k] + ja)
                source.append(k * nx * nx + ia * nx + ja)
            rows.append(r0 + ib)  # B_k du_k
            cols.append(self.u_offset[k] + jb)
            source.append(size_a + k * nx * nu + ib * nu + jb)
            rows.append(r0 + np.arange(nx))  # - dx_{k+1}
            cols.append(self.x_offset[k + 1] + np.arange(nx))
            source.append(np.full(nx, minus_one))
        self.n_eq = N * nx
        # bounds: +-1 rows, ordered (k, i, sign) for inputs, then (k, j, sign) for states
        k_u, i_u, s_u = (a.ravel() for a in np.meshgrid(np.arange(N), np.arange(nu), [1.0, -1.0], indexing="ij"))
        k_x, j_x, s_x = (a.ravel() for a in np.meshgrid(np.arange(1, N + 1), np.arange(b.x_index.size), [1.0, -1.0],
                                                         indexing="ij"))
        n_u, n_x = k_u.size, k_x.size
        rows.append(self.n_eq + np.arange(n_u + n_x))
        #: variable and sign of each bound row (+z_j <= b: upper bound, -z_j <= b: lower bound)
        self.bound_variable = np.concatenate([self.u_offset[k_u] + i_u, self.x_offset[k_x] + b.x_index[j_x]])
        cols.append(self.bound_variable)
        signs = np.concatenate([s_u, s_x])
        self.bound_sign = signs
        source.append(np.where(signs > 0, plus_one, minus_one))
        self.n_bound = n_u + n_x
        # soft rows: Gx_k dx_k (k >= 1) + Gu_k du_k (k < N) - s_k <= -g_k, then -s_k <= 0
        self.soft_row0 = self.n_eq + self.n_bound
        igx, jgx = np.nonzero(self.patterns["Gx"])
        igu, jgu = np.nonzero(self.patterns["Gu"])
        for k in range(N + 1):
            r0 = self.soft_row0 + k * ng
            if k >= 1:
                rows.append(r0 + igx)
                cols.append(self.x_offset[k] + jgx)
                source.append(size_a + size_b + k * ng * nx + igx * nx + jgx)
            if k < N:
                rows.append(r0 + igu)
                cols.append(self.u_offset[k] + jgu)
                source.append(size_a + size_b + size_gx + k * ng * nu + igu * nu + jgu)
        slack_rows = np.arange(self.n_slack)
        rows += [self.soft_row0 + slack_rows, self.soft_row0 + self.n_slack + slack_rows]
        cols += [self.n_primal + slack_rows, self.n_primal + slack_rows]
        source += [np.full(self.n_slack, minus_one), np.full(self.n_slack, minus_one)]
        self.n_ineq = self.n_bound + 2 * self.n_slack
        rows, cols, source = np.concatenate(rows), np.concatenate(cols), np.concatenate(source)
        self.A_map = SparsityMap(rows, cols, (self.n_eq + self.n_ineq, self.nz))
        self._a_source = self.A_map.data(source)
        # b of the bounds: sign > 0: high - current; sign < 0: current - low, i.e. constant - sign * current,
        # with current gathered from [us.ravel(), xs.ravel()]
        self._b_constant = np.concatenate([np.where(s_u > 0, b.u_high[i_u], -b.u_low[i_u]),
                                           np.where(s_x > 0, b.x_high[j_x], -b.x_low[j_x])])
        self._b_sign = signs
        self._b_source = np.concatenate([k_u * nu + i_u, N * nu + k_x * nx + b.x_index[j_x]])
        self._b_slack_signs = np.zeros(self.n_slack)

    # --- assembly ----------------------------------------------------------------------------------------------
    def assemble(self, lin: Linearization, xs: np.ndarray, us: np.ndarray) -> QpData:
        """P, q, A, b of the QP at the linearization ``lin`` around (xs (N + 1, 20), us (N, 5))."""
        if lin.ng != self.ng:
            raise ValueError(f"the linearization has {lin.ng} inequality rows per node, the QP {self.ng}")
        jac = np.concatenate([lin.Jx, lin.Ju], axis=2)  # (N, nr, 25)
        jac_t = jac.transpose(0, 2, 1)
        hess = jac_t @ jac
        grad = (jac_t @ lin.r[:, :, None])[:, :, 0]
        jac_n = lin.Jx_N
        p_source = np.concatenate([hess.ravel(), (jac_n.T @ jac_n).ravel(), self._l2_tiled])
        p_data = p_source[self._p_source]
        p_data[self._p_diagonal] += HESSIAN_REGULARIZATION
        q = np.concatenate([grad.ravel(), jac_n.T @ lin.r_N, self._l1_tiled])[self._q_source]
        a_source = np.concatenate([lin.A.ravel(), lin.B.ravel(), lin.Gx.ravel(), lin.Gu.ravel(), (-1.0, 1.0)])
        a_data = a_source[self._a_source]
        current = np.concatenate([us.ravel(), xs.ravel()])[self._b_source]
        b = np.concatenate([(xs[1:] - lin.x_next).ravel(), self._b_constant - self._b_sign * current,
                            -lin.g.ravel(), self._b_slack_signs])
        return QpData(p_data, q, a_data, b)

    # --- solve -------------------------------------------------------------------------------------------------
    def solve(self, data: QpData) -> QpResult:
        """Solve one QP with this QP's backend; if it fails and a fallback backend is set, with the fallback."""
        result = self.backend.solve(data)
        result.backend = self.backend.name
        if result.solved or self.fallback is None:
            return result
        second = self.fallback.solve(data)
        second.backend = self.fallback.name
        second.status = f"{self.backend.name} {result.status}; {self.fallback.name} {second.status}"
        second.iterations += result.iterations
        return second

    def split(self, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dxs (N + 1, 20) with dx_0 = 0, dus (N, 5)) of a QP step."""
        nx, nu, N = S.NX, S.NU, self.N
        dxs, dus = np.zeros((N + 1, nx)), np.empty((N, nu))
        dus[0] = dz[:nu]
        stages = dz[nu:nu + (N - 1) * (nx + nu)].reshape(N - 1, nx + nu)
        dxs[1:N] = stages[:, :nx]
        dus[1:] = stages[:, nx:]
        dxs[N] = dz[self.x_offset[N]:self.n_primal]
        return dxs, dus

    def slacks(self, dz: np.ndarray) -> np.ndarray:
        """The slacks (N + 1, ng) of the soft rows in a solution z."""
        return dz[self.n_primal:].reshape(self.N + 1, self.ng)

    def row_multipliers(self, y: np.ndarray) -> np.ndarray:
        """Multipliers (N + 1, ng) >= 0 of the soft rows in the stacked multipliers y."""
        return y[self.soft_row0:self.soft_row0 + self.n_slack].reshape(self.N + 1, self.ng)

    def stagewise(self, result: QpResult) -> StagewiseSolution:
        """``result`` (stacked z and y) by stage."""
        N, nu, nxb = self.N, S.NU, self.bounds.x_index.size
        dxs, dus = self.split(result.dz)
        y = result.y
        n_u = 2 * N * nu
        u_bounds = y[self.n_eq:self.n_eq + n_u].reshape(N, nu, 2)
        x_bounds = y[self.n_eq + n_u:self.n_eq + self.n_bound].reshape(N, nxb, 2)
        return StagewiseSolution(dxs=dxs, dus=dus, slacks=self.slacks(result.dz),
                                 dynamics=y[:self.n_eq].reshape(N, S.NX), u_upper=u_bounds[:, :, 0],
                                 u_lower=u_bounds[:, :, 1], x_upper=x_bounds[:, :, 0], x_lower=x_bounds[:, :, 1],
                                 rows=self.row_multipliers(y))

    def hessian(self, data: QpData) -> sp.csc_matrix:
        """The full symmetric P of ``data`` (for checks, not for the loop)."""
        upper = self.P_map.matrix_from_data(data.P)
        return (upper + sp.triu(upper, k=1).T).tocsc()


class ClarabelBackend:
    """Clarabel on the whole sparse KKT system; built at the first solve, then updated in place.

    Settings: presolve and the dropping of explicit zeros are off (required for in-place updates of a fixed
    pattern); iterative refinement is off, which at these tolerances changes the solution by less than the tolerance
    and saves about a quarter of the time.
    """

    name = "clarabel"

    def __init__(self, qp: GaussNewtonQp) -> None:
        self.qp = qp
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        settings.input_sparse_dropzeros = False
        settings.iterative_refinement_enable = False
        settings.max_iter = qp.max_iter
        for name in ("tol_gap_abs", "tol_gap_rel", "tol_feas"):
            setattr(settings, name, qp.tolerance)
        self.settings = settings
        self.cones = [clarabel.ZeroConeT(qp.n_eq), clarabel.NonnegativeConeT(qp.n_ineq)]
        # built now, on placeholder numbers in the final pattern (identity P, the constant +-1 entries of A), so
        # the ordering and symbolic factorization happen at set-up, not in the first MPC step
        placeholder = QpData(P=qp.diagonal_mask.astype(float), q=np.zeros(qp.nz),
                             A=np.concatenate([np.zeros(qp._a_variable_size), (-1.0, 1.0)])[qp._a_source],
                             b=np.zeros(qp.n_eq + qp.n_ineq))
        self._solver = clarabel.DefaultSolver(qp.P_map.matrix_from_data(placeholder.P), placeholder.q,
                                              qp.A_map.matrix_from_data(placeholder.A), placeholder.b, self.cones,
                                              settings)

    def solve(self, data: QpData) -> QpResult:
        # Python lists cross into Clarabel faster than numpy arrays (0.3 vs 0.56 ms for P and A at N = 24)
        self._solver.update(P=data.P.tolist(), q=data.q, A=data.A.tolist(), b=data.b)
        solution = self._solver.solve()
        status = str(solution.status)
        dz = np.asarray(solution.x)
        solved = status in CLARABEL_SOLVED and bool(np.all(np.isfinite(dz)))
        return QpResult(dz=dz, y=np.asarray(solution.z), status=status, solved=solved,
                        iterations=int(solution.iterations), solve_time=float(solution.solve_time),
                        slacks=self.qp.slacks(dz))


def make_backend(name: str, qp: GaussNewtonQp):
    """The QP backend called ``name`` for ``qp`` (see `QP_BACKENDS`)."""
    if name == "clarabel":
        return ClarabelBackend(qp)
    if name == "hpipm":
        from pulley_verify.ocp.hpipm import HpipmBackend  # imports qp: a cycle if imported at the top

        return HpipmBackend(qp)
    raise ValueError(f"unknown QP backend {name!r}; choose one of {QP_BACKENDS}")

