"""The Gauss-Newton QP written plainly in cvxpy (with Parameters, solved by Clarabel): the readable reference.

It is built from the linearization itself (the Jacobians A_k, B_k, J_k and residuals), not from the assembled
sparse data, so a test comparing it with `GaussNewtonQp` checks the assembly, the index maps and each backend at
once. It is too slow for the loop (tens of ms per QP) and is not meant for it.

    minimize    1/2 sum_k |Jx_k dx_k + Ju_k du_k + r_k|^2 + 1/2 |Jx_N dx_N + r_N|^2 + eps/2 (|dx|^2 + |du|^2)
    subject to  dx_0 = 0,  dx_{k+1} = A_k dx_k + B_k du_k + (F(x_k, u_k) - x_{k+1}),
                u_low <= u_k + du_k <= u_high,  x_low <= (x_k + dx_k)[bounded] <= x_high   (k = 1..N)
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from pulley_verify import state as S
from pulley_verify.ocp.qp import HESSIAN_REGULARIZATION
from pulley_verify.ocp.transcription import BoundsVectors


class CvxpyReferenceQp:
    """The QP of an N-interval horizon with ``nr`` stage and ``nr_terminal`` terminal residuals, as a cvxpy problem."""

    def __init__(self, N: int, nr: int, nr_terminal: int, bounds: BoundsVectors) -> None:
        nx, nu = S.NX, S.NU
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
        constraints = [dx[0] == 0]
        constraints += [dx[k + 1] == self.A[k] @ dx[k] + self.B[k] @ du[k] + self.gap[k] for k in range(N)]
        u = self.u_current + du
        constraints += [u >= np.tile(bounds.u_low, (N, 1)), u <= np.tile(bounds.u_high, (N, 1))]
        x = self.x_current + dx[1:, bounds.x_index]
        constraints += [x >= np.tile(bounds.x_low, (N, 1)), x <= np.tile(bounds.x_high, (N, 1))]
        self.problem = cp.Problem(cp.Minimize(0.5 * cost), constraints)

    def solve(self, lin: dict[str, np.ndarray], xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step (dxs (N + 1, 20), dus (N, 5)) at the linearization ``lin`` around (xs, us)."""
        for k in range(self.N):
            self.A[k].value, self.B[k].value = lin["A"][k], lin["B"][k]
            self.Jx[k].value, self.Ju[k].value = lin["Jx"][k], lin["Ju"][k]
        self.gap.value = lin["x_next"] - xs[1:]
        self.r.value = lin["r"]
        self.Jx_N.value, self.r_N.value = lin["Jx_N"], lin["r_N"]
        self.u_current.value = us
        self.x_current.value = xs[1:, self.bounds.x_index]
        self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        if self.problem.status != cp.OPTIMAL:
            raise RuntimeError(f"reference QP: cvxpy status {self.problem.status}")
        return self.dx.value, self.du.value
