"""The Gauss-Newton QP written plainly in cvxpy (with Parameters, solved by Clarabel): the readable reference.

It is built from the linearization itself (the Jacobians A_k, B_k, J_k, the rows G_k and the residuals), not from
the assembled sparse data, so a test comparing it with `GaussNewtonQp` checks the assembly, the index maps and each
backend at once. It is too slow for the loop (tens of ms per QP) and is not meant for it.

    minimize    1/2 sum_k |Jx_k dx_k + Ju_k du_k + r_k|^2 + 1/2 |Jx_N dx_N + r_N|^2 + eps/2 (|dx|^2 + |du|^2)
                + sum_k (l1 . s_k + 1/2 l2 . s_k^2)
    subject to  dx_0 = x0,  A_k dx_k + B_k du_k - dx_{k+1} + (F(x_k, u_k) - x_{k+1}) = 0,
                u_low <= u_k + du_k <= u_high,  x_low <= (x_k + dx_k)[bounded] <= x_high   (k = 1..N),
                g_k + Gx_k dx_k + Gu_k du_k - s_k <= 0,  s_k >= 0   (k = 0..N; du_N absent)

Each constraint is written as ``expression (==, <=) 0`` with the expression of the stacked QP's row, so the
multipliers have the stacked QP's convention (stationarity P z + q + A' y = 0, y >= 0 on inequalities).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from pulley_verify import state as S
from pulley_verify.ocp.backends.base import StagewiseSolution
from pulley_verify.ocp.linearization import Linearization, SoftRowWeights
from pulley_verify.ocp.qp import HESSIAN_REGULARIZATION
from pulley_verify.ocp.transcription import BoundsVectors


class CvxpyReferenceQp:
    """The QP of an N-interval horizon with ``nr`` stage and ``nr_terminal`` terminal residuals and the soft rows
    priced by ``soft``, as a cvxpy problem."""

    def __init__(self, N: int, nr: int, nr_terminal: int, bounds: BoundsVectors,
                 soft: SoftRowWeights | None = None) -> None:
        nx, nu = S.NX, S.NU
        soft = soft if soft is not None else SoftRowWeights.none()
        ng = self.ng = soft.ng
        self.N, self.bounds = N, bounds
        self.dx, self.du = cp.Variable((N + 1, nx)), cp.Variable((N, nu))
        self.A = [cp.Parameter((nx, nx)) for _ in range(N)]
        self.B = [cp.Parameter((nx, nu)) for _ in range(N)]
        self.gap = cp.Parameter((N, nx))
        self.Jx = [cp.Parameter((nr, nx)) for _ in range(N)]
        self.Ju = [cp.Parameter((nr, nu)) for _ in range(N)]
        self.r = cp.Parameter((N, nr))
        self.Jx_N, self.r_N = cp.Parameter((nr_terminal, nx)), cp.Parameter(nr_terminal)
        self.u_current, self.x_current = cp.Parameter((N, nu)), cp.Parameter((N, bounds.x_index.size))
        dx, du = self.dx, self.du
        cost = sum(cp.sum_squares(self.Jx[k] @ dx[k] + self.Ju[k] @ du[k] + self.r[k]) for k in range(N))
        cost += cp.sum_squares(self.Jx_N @ dx[N] + self.r_N)
        cost += HESSIAN_REGULARIZATION * (cp.sum_squares(dx[1:]) + cp.sum_squares(du))
        self.x0 = cp.Parameter(nx)
        self.initial = dx[0] == self.x0
        self.dynamics = [self.A[k] @ dx[k] + self.B[k] @ du[k] - dx[k + 1] + self.gap[k] == 0 for k in range(N)]
        u = self.u_current + du
        self.u_upper = u - np.tile(bounds.u_high, (N, 1)) <= 0
        self.u_lower = np.tile(bounds.u_low, (N, 1)) - u <= 0
        x = self.x_current + dx[1:, bounds.x_index]
        self.x_upper = x - np.tile(bounds.x_high, (N, 1)) <= 0
        self.x_lower = np.tile(bounds.x_low, (N, 1)) - x <= 0
        constraints = [self.initial, *self.dynamics, self.u_upper, self.u_lower, self.x_upper, self.x_lower]
        self.rows = []
        if ng:
            self.s = cp.Variable((N + 1, ng))
            self.g = cp.Parameter((N + 1, ng))
            self.Gx = [cp.Parameter((ng, nx)) for _ in range(N + 1)]
            self.Gu = [cp.Parameter((ng, nu)) for _ in range(N)]
            for k in range(N + 1):
                expression = self.g[k] + self.Gx[k] @ dx[k] - self.s[k]
                if k < N:
                    expression = expression + self.Gu[k] @ du[k]
                self.rows.append(expression <= 0)
            constraints += [*self.rows, self.s >= 0]
            cost += 2.0 * cp.sum(self.s @ soft.l1) + cp.sum(cp.multiply(np.tile(soft.l2, (N + 1, 1)),
                                                                        cp.square(self.s)))
        self.problem = cp.Problem(cp.Minimize(0.5 * cost), constraints)

    def solve(self, lin: Linearization, xs: np.ndarray, us: np.ndarray,
              x0: np.ndarray | None = None) -> StagewiseSolution:
        """The step, slacks and multipliers at the linearization ``lin`` around (xs, us), dx_0 = ``x0`` (default 0)."""
        N = self.N
        self.x0.value = np.zeros(S.NX) if x0 is None else x0
        for k in range(N):
            self.A[k].value, self.B[k].value = lin.A[k], lin.B[k]
            self.Jx[k].value, self.Ju[k].value = lin.Jx[k], lin.Ju[k]
        self.gap.value = lin.x_next - xs[1:]
        self.r.value = lin.r
        self.Jx_N.value, self.r_N.value = lin.Jx_N, lin.r_N
        self.u_current.value = us
        self.x_current.value = xs[1:, self.bounds.x_index]
        if self.ng:
            self.g.value = lin.g
            for k in range(N + 1):
                self.Gx[k].value = lin.Gx[k]
                if k < N:
                    self.Gu[k].value = lin.Gu[k]
        self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-13, tol_gap_rel=1e-13, tol_feas=1e-13)
        if self.problem.status != cp.OPTIMAL:
            raise RuntimeError(f"reference QP: cvxpy status {self.problem.status}")
        slacks = self.s.value if self.ng else np.zeros((N + 1, 0))
        rows = np.array([c.dual_value for c in self.rows]).reshape(N + 1, self.ng)
        return StagewiseSolution(
            dxs=self.dx.value, dus=self.du.value, slacks=slacks,
            dynamics=np.array([c.dual_value for c in self.dynamics]),
            u_upper=self.u_upper.dual_value, u_lower=self.u_lower.dual_value,
            x_upper=self.x_upper.dual_value, x_lower=self.x_lower.dual_value, rows=rows)
