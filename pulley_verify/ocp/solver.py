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
from pulley_verify.ocp.backends.base import QpResult, StageQp
from pulley_verify.ocp.linearization import Linearization
from pulley_verify.ocp.qp import GaussNewtonQp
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
    kkt_residual: float = float("nan")  #: full SQP: max(|H dz|_inf, |shooting gaps|_inf) at the returned iterate
    converged: bool = True  #: full SQP: the KKT residual fell below its tolerance (RTI: always True, one QP)
    line_search_failed: bool = False  #: full SQP: a backtracking line search found no decrease
    max_slack: float = 0.0  #: largest slack of the soft rows in the last QP (m for geometry, N for tension rows)
    max_geometry_slack: float = 0.0  #: m, the largest among the geometry rows
    worst_tunnel: int = -1  #: the tunnel whose rows have that slack (-1: none)


@dataclass
class Iterate:
    """Primal (node states and inputs) and dual (QP multipliers) iterate of the horizon."""

    xs: np.ndarray  #: (N + 1, 20)
    us: np.ndarray  #: (N, 5)
    y: np.ndarray = field(default_factory=lambda: np.zeros((0, S.NX)))  #: (N, 20) multipliers of the shooting gaps

    def copy(self) -> Iterate:
        return Iterate(self.xs.copy(), self.us.copy(), self.y.copy())


#: SQP iterations allowed for the converged plan the run starts from (`GaussNewtonSqp.prepare`).
PREPARE_MAX_ITER = 200


class GaussNewtonSqp:
    """Shared machinery: the transcription, the fixed-structure QP, and one SQP iteration."""

    def __init__(self, params: PhysicalParams, scenario: Scenario, transcription: Transcription | None = None):
        self.params, self.scenario = params, scenario
        self.ocp = transcription or Transcription(params, scenario)
        self.N = self.ocp.N
        sv = scenario.solver
        self.qp = GaussNewtonQp(self.N, self.ocp.patterns, self.ocp.bounds, soft=self.ocp.soft_rows,
                                backend=sv.qp_backend, fallback=sv.qp_fallback, tolerance=sv.qp_tolerance,
                                max_iter=sv.qp_max_iter)
        self.iterate: Iterate | None = None  #: the shifted plan the next step starts from
        self.solution: Iterate | None = None  #: the plan of the last successful step
        self.last_qp_data: StageQp | None = None  #: the last QP assembled

    def initial_iterate(self, x_hat: np.ndarray) -> Iterate:
        """All nodes at the measured state, inputs at the hover input."""
        return Iterate(np.tile(x_hat, (self.N + 1, 1)), np.tile(self.ocp.u_des(), (self.N, 1)),
                       np.zeros((self.N, S.NX)))

    def sqp_iteration(self, it: Iterate, ps: np.ndarray, stats: StepStats) -> tuple[QpResult, np.ndarray,
                                                                                     Linearization]:
        """Linearize at ``it``, assemble and solve the QP; returns the QP result, windows and linearization."""
        t0 = time.perf_counter()
        ws = self.ocp.windows(it.xs, ps)
        lin = self.ocp.linearize(it.xs, it.us, ps, ws)
        t1 = time.perf_counter()
        stats.linearize += t1 - t0
        bad = lin.non_finite()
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
        if result.solved and lin.ng:
            slack = result.slacks
            stats.max_slack = float(np.max(slack))
            per_tunnel = self.ocp.geometry_slack_per_tunnel(slack)
            if per_tunnel.size:
                stats.worst_tunnel = int(np.argmax(per_tunnel))
                stats.max_geometry_slack = float(per_tunnel[stats.worst_tunnel])
        self.last_qp_data = data
        return result, ws, lin

    def apply(self, it: Iterate, result: QpResult, alpha: float = 1.0) -> Iterate:
        return Iterate(it.xs + alpha * result.dxs, it.us + alpha * result.dus, result.solution.dynamics.copy())

    def shift(self, it: Iterate) -> Iterate:
        """Shift the primal and dual iterate by one interval (the last node repeated)."""
        xs = np.vstack([it.xs[1:], it.xs[-1:]])
        us = np.vstack([it.us[1:], it.us[-1:]])
        y = np.vstack([it.y[1:], it.y[-1:]]) if it.y.size else it.y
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


    def merit(self, it: Iterate, ps: np.ndarray, ws: np.ndarray, mu: float) -> float:
        """l1 merit: the soft-constrained objective plus mu |shooting gaps|_1."""
        return self.ocp.cost(it.xs, it.us, ps, ws) + mu * float(np.sum(np.abs(self.ocp.defects(it.xs, it.us))))

    def kkt_residual(self, lin: Linearization, it: Iterate, result: QpResult) -> float:
        """max(|H dz|_inf, |gaps|_inf) of the QP at ``it``: with the QP's multipliers, H dz (the Gauss-Newton
        Hessian times the primal step, stage by stage) is minus the gradient of the NLP's Lagrangian at the iterate
        (the QP's stationarity H dz + grad + constraint terms = 0), and the gaps are its primal infeasibility."""
        d, dxs, dus = self.last_qp_data, result.dxs, result.dus
        hx = np.einsum("kij,kj->ki", d.Q, dxs)
        hx[:-1] += np.einsum("kji,kj->ki", d.S, dus)
        hu = np.einsum("kij,kj->ki", d.S, dxs[:-1]) + np.einsum("kij,kj->ki", d.R, dus)
        hx[0] = 0.0  # dx_0 is fixed: no stationarity condition there
        gaps = lin.x_next - it.xs[1:]
        return float(max(np.max(np.abs(hx)), np.max(np.abs(hu)), np.max(np.abs(gaps))))

    def solve_nlp(self, it: Iterate, t: float, stats: StepStats, *, max_iter: int) -> Iterate:
        """Gauss-Newton SQP from ``it`` (node 0 the measured state) until the KKT residual is below
        ``[solver] kkt_tolerance``, with a backtracking line search on the l1 merit; sets ``stats.kkt_residual``,
        ``converged`` and ``line_search_failed``. Raises `NumericalFault` when a QP fails."""
        ps = self.ocp.node_parameters(t)
        tol = self.scenario.solver.kkt_tolerance
        mu = 1.0
        stats.converged = False
        for _ in range(max_iter):
            result, ws, lin = self.sqp_iteration(it, ps, stats)
            if not result.solved:
                raise NumericalFault(f"QP {result.status}")
            stats.kkt_residual = self.kkt_residual(lin, it, result)
            if stats.kkt_residual < tol:
                stats.converged = True
                return self.apply(it, result)
            mu = max(mu, 1.1 * float(np.max(np.abs(result.solution.dynamics), initial=0.0)))
            gaps = np.sum(np.abs(lin.x_next - it.xs[1:]))
            slope = self.last_qp_data.linear_cost(result.solution, self.qp.soft) - mu * gaps
            phi0 = self.merit(it, ps, ws, mu)
            alpha = 1.0
            while True:
                trial = self.apply(it, result, alpha)
                phi = self.merit(trial, ps, ws, mu)
                # Armijo, with the merit's round-off (1e-12 relative) forgiven near convergence
                if np.isfinite(phi) and phi <= phi0 + 1e-4 * alpha * min(slope, 0.0) + 1e-12 * abs(phi0):
                    break
                alpha *= 0.5
                if alpha < 1e-6:
                    stats.line_search_failed = True
                    return it
            it = trial
        return it

    def start_plan(self, x0: np.ndarray) -> StepStats | None:
        """The plan a run starts from at the (known) start state ``x0``: in "extended" mode the OCP solved to
        convergence (`prepare`), before the clock starts; "strict" is the paper's method as it was first reproduced,
        from the all-hover guess (None)."""
        return self.prepare(x0) if self.scenario.cost.mode == "extended" else None

    def prepare(self, x_hat: np.ndarray, t: float = 0.0) -> StepStats:
        """Solve the OCP at ``x_hat`` to convergence (from all nodes at ``x_hat``, inputs at hover) and keep it as the
        iterate: the run starts from a converged plan, not from an all-hover guess. Before the clock starts."""
        stats = StepStats()
        start = time.perf_counter()
        self.iterate = None
        try:
            self.iterate = self.solve_nlp(self.embed(x_hat), t, stats, max_iter=PREPARE_MAX_ITER)
        except NumericalFault as exc:  # the loop then starts from hover, and says so
            self.iterate = None
            stats.fault = f"converged start plan failed: {exc}"
        stats.total = time.perf_counter() - start
        return stats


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
            if result.step_size < tol:
                return it
        raise RuntimeError(f"RTI did not converge in {max_iter} iterations")


class FullSqpSolver(GaussNewtonSqp):
    """The NLP solved to convergence at every MPC step (the paper's "without RTI"), with an l1-merit line search.

    A step whose KKT residual did not fall below ``[solver] kkt_tolerance`` within ``max_iter`` SQP iterations, or
    whose line search found no decrease, is flagged in its `StepStats` (``converged``, ``line_search_failed``) and
    counted in the run's summary; its iterate is still flown (it is the best the solver has)."""

    name = "full_sqp"

    def __init__(self, params, scenario, transcription=None, *, max_iter: int = 100) -> None:
        super().__init__(params, scenario, transcription)
        self.max_iter = max_iter

    def step(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        stats = StepStats()
        start = time.perf_counter()
        if not self.check_measurement(x_hat, stats):
            return self.fallback(stats, stats.fault), stats
        try:
            solution = self.solve_nlp(self.embed(x_hat), t, stats, max_iter=self.max_iter)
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
