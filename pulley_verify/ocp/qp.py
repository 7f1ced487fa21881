"""The Gauss-Newton QP of one SQP iteration: stage blocks assembled from a `Linearization`, solved by a backend.

The QP is in the variables of a step (dx_k, du_k) from the linearization point (xs, us), with the slacks s_k of the
soft inequality rows; its form, and the sign convention of its multipliers, are in `pulley_verify.ocp.backends.base`.
The objective is the Gauss-Newton model of J = sum 1/2 |r_k|^2 + 1/2 |r_N|^2: Q_k = Jx_k' Jx_k + eps I,
S_k = Ju_k' Jx_k, R_k = Ju_k' Ju_k + eps I, q_k = Jx_k' r_k, r_k = Ju_k' r_k. Assembly is a few batched matrix
products (no Python loop over the horizon).

dx_0 is a variable fixed to ``x0``: 0 when the QP is linearized at the measured state (the one-shot RTI), and
x_meas - x_0 when it was prepared at a predicted state before the measurement (the two-phase RTI,
`pulley_verify.ocp.solver`): the measurement then changes only those 20 numbers (`with_initial_state`).

Backends (`pulley_verify.ocp.backends`, names in `pulley_verify.names.QP_BACKENDS`): HPIPM through its C API
(the default) and Clarabel; `pulley_verify.ocp.reference` is the same QP written in cvxpy, against which the tests
check both.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pulley_verify import state as S
from pulley_verify.ocp.backends import make_backend
from pulley_verify.ocp.backends.base import QpResult, QpStructure, StageQp
from pulley_verify.ocp.linearization import Linearization, SoftRowWeights
from pulley_verify.ocp.transcription import BoundsVectors

#: Levenberg-Marquardt regularization added to the Gauss-Newton Hessian's diagonal.
HESSIAN_REGULARIZATION = 1e-8


def hessian_patterns(jacobian_patterns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Structural nonzeros of Q, S, R, Q_N from those of the residual Jacobians "Jx", "Ju", "Jx_N"."""
    jx, ju, jn = (jacobian_patterns[name].astype(np.int64) for name in ("Jx", "Ju", "Jx_N"))
    return {"Q": ((jx.T @ jx) > 0) | np.eye(S.NX, dtype=bool), "S": (ju.T @ jx) > 0,
            "R": ((ju.T @ ju) > 0) | np.eye(S.NU, dtype=bool), "Q_N": ((jn.T @ jn) > 0) | np.eye(S.NX, dtype=bool)}


def _convex_part(blocks: np.ndarray) -> np.ndarray:
    """Each symmetrized block of ``blocks`` (k, n, n) projected onto the positive semidefinite cone."""
    values, vectors = np.linalg.eigh(0.5 * (blocks + blocks.transpose(0, 2, 1)))
    return (vectors * np.maximum(values, 0.0)[:, None, :]) @ vectors.transpose(0, 2, 1)


class GaussNewtonQp:
    """Fixed-structure QP of a horizon of N intervals, assembled from a linearization and solved by a backend.

    ``patterns`` holds boolean arrays of the structural nonzeros of the per-interval Jacobians: "A" (20, 20),
    "B" (20, 5), "Jx" (nr, 20), "Ju" (nr, 5), "Jx_N" (nr_N, 20) and of the inequality rows "Gx" (ng, 20), "Gu" (ng, 5)
    (`Transcription.patterns`; without "Gx"/"Gu" there are no rows); dense patterns (all True) are always valid, only
    slower. ``soft`` prices the rows' slacks (`SoftRowWeights`, one entry per row). If the backend fails on a QP and
    ``fallback`` names another backend, that one solves it. ``curvature_patterns`` ("Q", "S", "R") adds structural
    nonzeros to the Hessian blocks, for a Hessian with more than the Gauss-Newton terms (`add_curvature`).
    """

    def __init__(self, N: int, patterns: dict[str, np.ndarray], bounds: BoundsVectors, *,
                 soft: SoftRowWeights | None = None, backend: str = "clarabel", fallback: str = "none",
                 tolerance: float = 1e-7, max_iter: int = 100, backend_options: dict | None = None,
                 curvature_patterns: dict[str, np.ndarray] | None = None) -> None:
        nx, nu = S.NX, S.NU
        patterns = {k: np.asarray(v, dtype=bool) for k, v in patterns.items()}
        patterns.setdefault("Gx", np.zeros((0, nx), dtype=bool))
        patterns.setdefault("Gu", np.zeros((0, nu), dtype=bool))
        ng = patterns["Gx"].shape[0]
        if patterns["Gx"].shape != (ng, nx) or patterns["Gu"].shape != (ng, nu):
            raise ValueError(f"row patterns must be (ng, {nx}) and (ng, {nu}), got Gx {patterns['Gx'].shape} and "
                             f"Gu {patterns['Gu'].shape}")
        soft = soft if soft is not None else SoftRowWeights.none()
        if soft.ng != ng:
            raise ValueError(f"{soft.ng} soft-row prices for {ng} inequality rows")
        self.N, self.ng, self.bounds, self.patterns = N, ng, bounds, patterns
        hessian = hessian_patterns(patterns)
        for name, extra in (curvature_patterns or {}).items():
            for block in ((name, "Q_N") if name == "Q" else (name,)):
                hessian[block] = hessian[block] | np.asarray(extra, dtype=bool)
        self.structure = QpStructure(
            N=N, nx=nx, nu=nu, x_bounded=np.asarray(bounds.x_index), soft=soft,
            patterns={**hessian, **{name: patterns[name] for name in ("A", "B", "Gx", "Gu")}})
        self.tolerance, self.max_iter = tolerance, max_iter
        self.backend_name = backend
        self.backend = make_backend(backend, self.structure, tolerance=tolerance, max_iter=max_iter,
                                    **(backend_options or {}))
        self.fallback = None if fallback in ("none", backend) else make_backend(
            fallback, self.structure, tolerance=tolerance, max_iter=max_iter)
        self._loaded: StageQp | None = None

    @property
    def soft(self) -> SoftRowWeights:
        return self.structure.soft

    def assemble(self, lin: Linearization, xs: np.ndarray, us: np.ndarray, x0: np.ndarray | None = None) -> StageQp:
        """The stage blocks of the QP at the linearization ``lin`` around (xs (N + 1, 20), us (N, 5)), with dx_0
        fixed to ``x0`` (default 0)."""
        if lin.ng != self.ng:
            raise ValueError(f"the linearization has {lin.ng} inequality rows per node, the QP {self.ng}")
        N, b = self.N, self.bounds
        jx, ju = lin.Jx, lin.Ju
        jx_t, ju_t = jx.transpose(0, 2, 1), ju.transpose(0, 2, 1)
        Q = np.empty((N + 1, S.NX, S.NX))
        np.matmul(jx_t, jx, out=Q[:N])
        Q[N] = lin.Jx_N.T @ lin.Jx_N
        R = ju_t @ ju
        diagonal = np.arange(S.NX)
        Q[:, diagonal, diagonal] += HESSIAN_REGULARIZATION
        R[:, diagonal[:S.NU], diagonal[:S.NU]] += HESSIAN_REGULARIZATION
        q = np.empty((N + 1, S.NX))
        q[:N] = (jx_t @ lin.r[:, :, None])[:, :, 0]
        q[N] = lin.Jx_N.T @ lin.r_N
        x_now = np.ascontiguousarray(xs[1:, b.x_index])
        return StageQp(
            Q=Q, S=ju_t @ jx, R=R, q=q, r=(ju_t @ lin.r[:, :, None])[:, :, 0],
            A=np.ascontiguousarray(lin.A), B=np.ascontiguousarray(lin.B), b=lin.x_next - xs[1:],
            x0=np.zeros(S.NX) if x0 is None else np.ascontiguousarray(x0, dtype=float),
            u_low=b.u_low - us, u_high=b.u_high - us, x_low=b.x_low - x_now, x_high=b.x_high - x_now,
            g=np.ascontiguousarray(lin.g), Gx=np.ascontiguousarray(lin.Gx), Gu=np.ascontiguousarray(lin.Gu[:N]))

    def add_curvature(self, data: StageQp, stage: np.ndarray, terminal: np.ndarray) -> StageQp:
        """``data`` with the convex part of extra Hessian terms added: ``stage`` (N, 25, 25) in (dx_k, du_k) and
        ``terminal`` (20, 20) in dx_N, each block projected onto the positive semidefinite cone (its negative
        eigenvalues set to zero), so the QP stays convex. The terms must lie in this QP's ``curvature_patterns``."""
        nx = S.NX
        convex, convex_n = _convex_part(stage), _convex_part(terminal[None])[0]
        Q = data.Q.copy()
        Q[:-1] += convex[:, :nx, :nx]
        Q[-1] += convex_n
        return dataclasses.replace(data, Q=Q, S=data.S + convex[:, nx:, :nx], R=data.R + convex[:, nx:, nx:])

    @staticmethod
    def with_initial_state(data: StageQp, x0: np.ndarray) -> StageQp:
        """``data`` with dx_0 fixed to ``x0`` instead (the embedding of a measurement: 20 numbers, nothing else)."""
        return dataclasses.replace(data, x0=np.ascontiguousarray(x0, dtype=float))

    def solve(self, data: StageQp) -> QpResult:
        """Solve one QP with this QP's backend; if it fails and a fallback backend is set, with the fallback."""
        return self._with_fallback(self.backend.solve(data), lambda: data)

    def load(self, data: StageQp) -> None:
        """Hand ``data`` to the backend ahead of `solve_loaded` (the preparation phase)."""
        self.backend.load(data)
        self._loaded = data

    def solve_loaded(self, x0: np.ndarray) -> QpResult:
        """Solve the loaded QP with dx_0 fixed to ``x0`` (the feedback phase); the fallback, if needed, solves it
        whole."""
        return self._with_fallback(self.backend.solve_loaded(x0), lambda: self.with_initial_state(self._loaded, x0))

    @property
    def has_sensitivity(self) -> bool:
        """The backend can take the feedback by one sensitivity solve (`QpBackend.sensitivity_feedback`)."""
        return self.backend.has_sensitivity

    def solve_prepared(self) -> QpResult:
        """Solve the loaded QP at its own dx_0 with the backend (the preparation of a sensitivity feedback; a failure
        leaves the feedback to `solve_loaded`)."""
        result = self.backend.solve_prepared()
        result.backend = self.backend.name
        return result

    def sensitivity_feedback(self, x0: np.ndarray) -> QpResult | None:
        """The loaded QP's solution with dx_0 = ``x0`` from the prepared one by one sensitivity solve; None when it
        is not a solution (then `solve_loaded`)."""
        result = self.backend.sensitivity_feedback(x0)
        if result is not None:
            result.backend = self.backend.name
        return result

    def _with_fallback(self, result: QpResult, data) -> QpResult:
        result.backend = self.backend.name
        if result.solved or self.fallback is None:
            return result
        second = self.fallback.solve(data())
        second.backend = self.fallback.name
        second.status = f"{self.backend.name} {result.status}; {self.fallback.name} {second.status}"
        second.iterations += result.iterations
        return second
