"""Gauss-Newton SQP on the multiple-shooting NLP: the real-time iteration (RTI) and a full SQP with line search.

RTI (Diehl et al. 2002, the paper's Sec. 3.3): each MPC step embeds the measured state, linearizes all intervals at
once, solves one QP and takes the full step, then shifts the iterate by one interval for the next step.
Full SQP ("without RTI"): the same QP iterated to convergence from the shifted iterate, globalized by a backtracking
line search on the l1 merit function J + mu |gaps|_1.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pulley_verify import state as S
from pulley_verify.errors import NumericalFault
from pulley_verify.ocp.qp import GaussNewtonQp, QpResult
from pulley_verify.ocp.transcription import Transcription
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Scenario


@dataclass
class StepStats:
    """Timing (s) and QP statistics of one MPC step."""

    linearize: float = 0.0
    assemble: float = 0.0
    qp: float = 0.0
    total: float = 0.0
    qp_iterations: int = 0
    sqp_iterations: int = 0
    qp_status: str = ""
    qp_fallbacks: int = 0  #: QPs of this step solved by the fallback backend after the primary failed
    fault: str = ""  #: empty when the step produced a usable solution
    kkt_residual: float = float("nan")


@dataclass
class Iterate:
    """Primal (node states and inputs) and dual (QP multipliers) iterate of the horizon."""

    xs: np.ndarray  #: (N + 1, 20)
    us: np.ndarray  #: (N, 5)
    y: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def copy(self) -> Iterate:
        return Iterate(self.xs.copy(), self.us.copy(), self.y.copy())


class GaussNewtonSqp:
    """Shared machinery: the transcription, the fixed-structure QP, and one SQP iteration."""

    def __init__(self, params: PhysicalParams, scenario: Scenario, transcription: Transcription | None = None):
        self.params, self.scenario = params, scenario
        self.ocp = transcription or Transcription(params, scenario)
        self.N = self.ocp.N
        sv = scenario.solver
        self.qp = GaussNewtonQp(self.N, self.ocp.patterns, self.ocp.bounds, backend=sv.qp_backend,
                                fallback=sv.qp_fallback, tolerance=sv.qp_tolerance, max_iter=sv.qp_max_iter)
        self.iterate: Iterate | None = None  #: the shifted iterate the next step starts from
        self.solution: Iterate | None = None  #: the horizon of the last step that solved (None before one has)
        self.last_qp_data = None  #: the QP of the last SQP iteration (its gradient prices the line search)

    def initial_iterate(self, x_hat: np.ndarray) -> Iterate:
        """All nodes at the measured state, inputs at the hover input."""
        return Iterate(np.tile(x_hat, (self.N + 1, 1)), np.tile(self.ocp.u_des(), (self.N, 1)),
                       np.zeros(self.qp.n_eq + self.qp.n_ineq))

    def sqp_iteration(self, it: Iterate, ps: np.ndarray, stats: StepStats) -> tuple[QpResult, np.ndarray, dict]:
        """Linearize at ``it``, assemble and solve the QP; returns the QP result, windows and linearization."""
        t0 = time.perf_counter()
        ws = self.ocp.windows(it.xs, ps)
        lin = self.ocp.linearize(it.xs, it.us, ps, ws)
        t1 = time.perf_counter()
        stats.linearize += t1 - t0
        bad = [name for name, value in lin.items() if not np.all(np.isfinite(value))]
        if bad or not np.all(np.isfinite(ws)):
            raise NumericalFault(f"linearization is not finite ({', '.join(bad) or 'windows'})")
        data = self.qp.assemble(lin, it.xs, it.us)
        t2 = time.perf_counter()
        result = self.qp.solve(data)
        t3 = time.perf_counter()
        stats.assemble += t2 - t1
        stats.qp += t3 - t2
        stats.qp_iterations += result.iterations
        stats.sqp_iterations += 1
        stats.qp_status = result.status
        if result.backend != self.qp.backend_name:
            stats.qp_fallbacks += 1
        self.last_qp_data = data
        return result, ws, lin

    def apply(self, it: Iterate, result: QpResult, alpha: float = 1.0) -> Iterate:
        dxs, dus = self.qp.split(result.dz)
        new = Iterate(it.xs + alpha * dxs, it.us + alpha * dus, result.y.copy())
        return new

    def shift(self, it: Iterate) -> Iterate:
        """Shift the primal and dual iterate by one interval (the last node repeated)."""
        xs = np.vstack([it.xs[1:], it.xs[-1:]])
        us = np.vstack([it.us[1:], it.us[-1:]])
        y = it.y
        if y.size:
            nx = S.NX
            eq = y[:self.qp.n_eq].reshape(self.N, nx)
            y = np.concatenate([np.vstack([eq[1:], eq[-1:]]).ravel(), y[self.qp.n_eq:]])
        return Iterate(xs, us, y)

    def embed(self, x_hat: np.ndarray) -> Iterate:
        if self.iterate is None:
            self.iterate = self.initial_iterate(x_hat)
        it = self.iterate.copy()
        it.xs[0] = x_hat
        return it

    def check_measurement(self, x_hat: np.ndarray, stats: StepStats) -> bool:
        if not np.all(np.isfinite(x_hat)):
            stats.fault = "measured state is not finite"
            return False
        return True

    def fallback(self, stats: StepStats, reason: str) -> np.ndarray:
        """Keep flying on the shifted previous solution."""
        stats.fault = reason
        if self.iterate is None:
            return self.ocp.u_des()
        u0 = self.iterate.us[0].copy()
        self.iterate = self.shift(self.iterate)
        return u0


class RtiSolver(GaussNewtonSqp):
    """Real-time iteration: one Gauss-Newton QP and a full step per MPC step."""

    name = "rti"

    def step(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        """Input u_0 (5,) for the measured state ``x_hat`` at time ``t`` (s), and the step's statistics."""
        stats = StepStats()
        start = time.perf_counter()
        if not self.check_measurement(x_hat, stats):
            return self.fallback(stats, stats.fault), stats
        it = self.embed(x_hat)
        ps = self.ocp.node_parameters(t)
        try:
            result, _, _ = self.sqp_iteration(it, ps, stats)
        except NumericalFault as exc:
            stats.total = time.perf_counter() - start
            return self.fallback(stats, f"linearization failed: {exc}"), stats
        if not result.solved:
            stats.total = time.perf_counter() - start
            return self.fallback(stats, f"QP {result.status}"), stats
        new = self.apply(it, result)
        if not (np.all(np.isfinite(new.xs)) and np.all(np.isfinite(new.us))):
            stats.total = time.perf_counter() - start
            return self.fallback(stats, "step is not finite"), stats
        u0 = new.us[0].copy()
        self.solution = new
        self.iterate = self.shift(new)
        stats.total = time.perf_counter() - start
        return u0, stats

    def converge(self, x_hat: np.ndarray, t: float, tol: float = 1e-10, max_iter: int = 200) -> Iterate:
        """RTI iterated to convergence at a fixed measured state (no shift): full steps until |dz| < tol."""
        it = self.embed(x_hat)
        ps = self.ocp.node_parameters(t)
        for _ in range(max_iter):
            stats = StepStats()
            result, _, _ = self.sqp_iteration(it, ps, stats)
            if not result.solved:
                raise NumericalFault(f"QP {result.status} while iterating RTI to convergence")
            it = self.apply(it, result)
            if np.max(np.abs(result.dz)) < tol:
                return it
        raise RuntimeError(f"RTI did not converge in {max_iter} iterations")


class FullSqpSolver(GaussNewtonSqp):
    """The NLP solved to convergence at every MPC step (the paper's "without RTI"), with an l1-merit line search."""

    name = "full_sqp"

    def __init__(self, params, scenario, transcription=None, *, tol: float = 1e-8, max_iter: int = 100) -> None:
        super().__init__(params, scenario, transcription)
        self.tol, self.max_iter = tol, max_iter

    def merit(self, it: Iterate, ps: np.ndarray, ws: np.ndarray, mu: float) -> float:
        return self.ocp.cost(it.xs, it.us, ps, ws) + mu * float(np.sum(np.abs(self.ocp.defects(it.xs, it.us))))

    def solve_nlp(self, x_hat: np.ndarray, t: float, stats: StepStats) -> Iterate:
        it = self.embed(x_hat)
        ps = self.ocp.node_parameters(t)
        mu = 1.0
        for _ in range(self.max_iter):
            result, ws, lin = self.sqp_iteration(it, ps, stats)
            if not result.solved:
                raise NumericalFault(f"QP {result.status}")
            step = float(np.max(np.abs(result.dz)))
            if step < self.tol:
                return self.apply(it, result)
            mu = max(mu, 1.1 * float(np.max(np.abs(result.y[:self.qp.n_eq]), initial=0.0)))
            gaps = np.sum(np.abs(lin["x_next"] - it.xs[1:]))
            slope = float(self.last_qp_data.q @ result.dz) - mu * gaps
            phi0 = self.merit(it, ps, ws, mu)
            alpha = 1.0
            while alpha > 1e-6:
                trial = self.apply(it, result, alpha)
                phi = self.merit(trial, ps, ws, mu)
                if np.isfinite(phi) and phi <= phi0 + 1e-4 * alpha * min(slope, 0.0):
                    break
                alpha *= 0.5
            it = trial
            if alpha * step < self.tol:
                return it
        return it

    def step(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        stats = StepStats()
        start = time.perf_counter()
        if not self.check_measurement(x_hat, stats):
            return self.fallback(stats, stats.fault), stats
        try:
            solution = self.solve_nlp(x_hat, t, stats)
        except NumericalFault as exc:
            stats.total = time.perf_counter() - start
            return self.fallback(stats, str(exc)), stats
        if not (np.all(np.isfinite(solution.xs)) and np.all(np.isfinite(solution.us))):
            stats.total = time.perf_counter() - start
            return self.fallback(stats, "step is not finite"), stats
        self.solution = solution
        self.iterate = self.shift(solution)
        stats.total = time.perf_counter() - start
        return solution.us[0].copy(), stats


#: The MPC solvers by name (`plan --solver`, a sweep's ``solver``).
SOLVERS = {RtiSolver.name: RtiSolver, FullSqpSolver.name: FullSqpSolver}
#: The solver of the paper's real-time MPC.
DEFAULT_SOLVER = RtiSolver.name
