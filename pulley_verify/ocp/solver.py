"""Gauss-Newton SQP on the multiple-shooting NLP: the real-time iteration (RTI) and a full SQP with line search.

RTI (Diehl et al. 2002, the paper's Sec. 3.3) in its two phases, as acados runs it:
- *preparation* (`RtiSolver.prepare`, before the measurement): linearize all intervals at once at the shifted plan,
  whose node 0 is the predicted state, and assemble the QP; with a backend that has a sensitivity (HPIPM), solve it
  there (dx_0 = 0);
- *feedback* (`RtiSolver.feedback`, when the measurement arrives): fix dx_0 = x_meas - x_0 (20 numbers of the QP);
  take the QP's solution as the prepared one plus its sensitivity along dx_0 (one solve, the advanced step of
  Zavala and Biegler's asNMPC, acados' AS-RTI), or solve the QP when that is not its solution (the active set
  changed) or the backend has no sensitivity; u_0 is then known. The full step and the shift of the plan by one
  interval for the next preparation follow (`StepStats.after_feedback`).
`RtiSolver.step` is both phases at once. The closed loop (`pulley_verify.mpc.run_mpc`) calls ``feedback`` at each
step and ``prepare`` for the next step right after it, so the latency from measurement to u_0 is the feedback phase.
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
    total: float = 0.0  #: the whole step: preparation + feedback + after_feedback
    #: the preparation phase, before the measurement: linearize, assemble and (with a sensitivity backend) solve the
    #: QP at the predicted state
    preparation: float = 0.0
    feedback: float = 0.0  #: the feedback phase: from the measurement to u_0
    after_feedback: float = 0.0  #: the rest of the step once u_0 is known: the full step, the shift, the checks
    #: how the feedback found u_0: "sensitivity" (the prepared solution plus one sensitivity solve), "solve" (the
    #: QP solved), "" (no QP: a fault)
    feedback_path: str = ""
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
    #: (N + 1, ng) multipliers of the soft rows (empty before a QP has been solved)
    y_rows: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def copy(self) -> Iterate:
        return Iterate(self.xs.copy(), self.us.copy(), self.y.copy(), self.y_rows.copy())


#: SQP iterations allowed for the converged plan the run starts from (`GaussNewtonSqp.start_plan`).
PREPARE_MAX_ITER = 200
#: The converged SQP's QP is solved to this fraction of ``[solver] kkt_tolerance`` (or to ``qp_tolerance`` when that
#: is finer): its KKT residual is read off the QP's step, so the QP's own error must lie well below the SQP's
#: stopping test (docs/obstacles.md, "Full SQP convergence").
NLP_QP_TOLERANCE_FRACTION = 1e-3
#: ... but never finer than this, which HPIPM's interior point reaches in double precision on these QPs.
NLP_QP_TOLERANCE_FLOOR = 1e-10


#: s: a preparation serves the feedback at a time this close to its own
PREPARED_TIME_TOLERANCE = 1e-9
#: After n refused sensitivities in a row the next min(2^(n-1), this) preparations leave the QP to the feedback
#: (`RtiSolver.prepare`). Only speed depends on it (the feedback's QP solution is the same either way).
MAX_PREPARATIONS_SKIPPED = 8
#: A step whose last QP took at most this many interior-point iterations leaves the next QP to its feedback
#: (`RtiSolver.prepare`): the advanced step's own cost, the refactorization at the solution, the sensitivity solve and
#: its check (0.3 ms at N = 40, measured on fig4a's QPs after its tunnel, where they take 2-3 iterations), is that of
#: about three such iterations, so preparing such a QP adds as much to the step as it takes from the feedback (docs/
#: performance.md). Only speed and where the time is spent depend on it.
CHEAP_QP_ITERATIONS = 3


@dataclass(frozen=True)
class RecordedQp:
    """One QP as assembled in a closed loop, with the linearization point it came from (see `record_qps`)."""

    lin: Linearization
    xs: np.ndarray  #: (N + 1, 20)
    us: np.ndarray  #: (N, 5)
    data: StageQp  #: dx_0 = 0


@dataclass
class PreparedStep:
    """What the preparation phase leaves for the feedback phase of the step at time ``t``."""

    t: float  #: s
    iterate: Iterate  #: the plan linearized (node 0 at the predicted state)
    data: StageQp | None  #: the QP assembled at it, dx_0 = 0 (None when the preparation failed)
    stats: StepStats  #: the preparation's timings
    fault: str = ""  #: why the preparation failed (empty when it did not)
    sensitivity: bool = False  #: the QP was solved at the predicted state: the feedback may take its sensitivity


class GaussNewtonSqp:
    """Shared machinery: the transcription, the fixed-structure QP, and one SQP iteration."""

    def __init__(self, params: PhysicalParams, scenario: Scenario, transcription: Transcription | None = None):
        self.params, self.scenario = params, scenario
        self.ocp = transcription or Transcription(params, scenario)
        self.N = self.ocp.N
        self.qp = self._new_qp()
        self.iterate: Iterate | None = None  #: the shifted plan the next step starts from
        self.solution: Iterate | None = None  #: the horizon of the last step that solved (None before one has)
        self.last_qp_data: StageQp | None = None  #: the last QP assembled
        self._nlp_qp: GaussNewtonQp | None = None  #: the converged SQP's QP (`nlp_qp`), built on first use
        self.recorded: list[RecordedQp] | None = None  #: every QP assembled, once `record_qps` is called

    def record_qps(self) -> list[RecordedQp]:
        """From now on, keep every QP assembled (for tests and benchmarks that re-solve the QPs of a real loop)."""
        self.recorded = []
        return self.recorded

    def initial_iterate(self, x_hat: np.ndarray) -> Iterate:
        """All nodes at the measured state, inputs at the hover input."""
        return Iterate(np.tile(x_hat, (self.N + 1, 1)), np.tile(self.ocp.u_des(), (self.N, 1)),
                       np.zeros((self.N, S.NX)))

    def sqp_iteration(self, it: Iterate, ps: np.ndarray, stats: StepStats) -> tuple[QpResult, np.ndarray,
                                                                                     Linearization]:
        """Linearize at ``it``, assemble and solve the QP; returns the QP result, windows and linearization."""
        data, ws, lin = self.linearize_and_assemble(it, ps, stats)
        return self.solve_qp(data, stats), ws, lin

    @property
    def nlp_qp(self) -> GaussNewtonQp:
        """The QP of the converged SQP (`solve_nlp`): the Gauss-Newton Hessian plus the convex part of the rows'
        curvature, sum y_i d2 g_i with the multipliers of the last QP, solved to `NLP_QP_TOLERANCE_FRACTION` of the
        KKT tolerance. Built once, on first use.

        The QP's tolerance: the KKT residual max(|H dz|, |gaps|) is read off the QP's step, so an error of the QP's
        solution is an error of the residual. At ``qp_tolerance`` = 1e-7 with HPIPM's row screening (the screened QP
        stops nearer its tolerance) fig4a's second step (margin 1.2 cm) cycled between three iterates 3.3e-5 apart,
        KKT 1.3e-6 to 6.0e-5, and stopped at the iteration limit; solved to 1e-8 or finer it converged in 37.

        Gauss-Newton leaves the rows' curvature out. Where a curved row is active, the steps can then alternate
        between two points: with the first disc row (the smoothed norm R sqrt(R31^2 + R32^2 + eps^2), since replaced)
        fig4d's converged start plan did, 2.5e-4 KKT after 200 iterations; with the curvature it converged in 41."""
        if self._nlp_qp is None:
            sv = self.scenario.solver
            tolerance = min(sv.qp_tolerance, max(NLP_QP_TOLERANCE_FRACTION * sv.kkt_tolerance,
                                                 NLP_QP_TOLERANCE_FLOOR))
            patterns = self.ocp.row_curvature_patterns() if self.ocp.ng else None
            self._nlp_qp = self._new_qp(patterns, tolerance=tolerance)
        return self._nlp_qp

    def _new_qp(self, curvature_patterns: dict[str, np.ndarray] | None = None, *,
                tolerance: float | None = None) -> GaussNewtonQp:
        """A QP of this transcription's structure with the scenario's backend settings (its tolerance
        ``qp_tolerance`` unless ``tolerance`` is given)."""
        sv = self.scenario.solver
        return GaussNewtonQp(self.N, self.ocp.patterns, self.ocp.bounds, soft=self.ocp.soft_rows,
                             backend=sv.qp_backend, fallback=sv.qp_fallback,
                             tolerance=sv.qp_tolerance if tolerance is None else tolerance,
                             max_iter=sv.qp_max_iter, curvature_patterns=curvature_patterns,
                             backend_options={"build": sv.hpipm_build} if sv.qp_backend == "hpipm" else None)

    def nlp_iteration(self, it: Iterate, ps: np.ndarray, stats: StepStats,
                      ws: np.ndarray) -> tuple[QpResult, Linearization]:
        """One iteration of the converged SQP at ``it`` (`nlp_qp`), with the rows' curvature at the multipliers
        ``it.y_rows`` when it has them; the result's row multipliers are those of the next iteration."""
        data, _, lin = self.linearize_and_assemble(it, ps, stats, ws)
        if self.ocp.ng and it.y_rows.size:
            t0 = time.perf_counter()
            stage, terminal = self.ocp.row_curvature(it.xs, it.us, ps, ws, it.y_rows)
            data = self.nlp_qp.add_curvature(data, stage, terminal)
            self.last_qp_data = data
            stats.assemble += time.perf_counter() - t0
        return self._counted(lambda: self.nlp_qp.solve(data), stats), lin

    def linearize_and_assemble(self, it: Iterate, ps: np.ndarray, stats: StepStats,
                               ws: np.ndarray | None = None) -> tuple[StageQp, np.ndarray, Linearization]:
        """The QP at ``it`` (dx_0 = 0), its windows and linearization; raises NumericalFault if not finite. The
        footprint weights ``ws`` are those at ``it`` unless given (frozen by the caller)."""
        t0 = time.perf_counter()
        if ws is None:
            ws = self.ocp.windows(it.xs, ps)
        lin = self.ocp.linearize(it.xs, it.us, ps, ws)
        t1 = time.perf_counter()
        stats.linearize += t1 - t0
        bad = lin.non_finite()
        if bad or not np.all(np.isfinite(ws)):
            raise NumericalFault(f"linearization is not finite ({', '.join(bad) or 'windows'})")
        data = self.qp.assemble(lin, it.xs, it.us)
        stats.assemble += time.perf_counter() - t1
        self.last_qp_data = data
        if self.recorded is not None:
            self.recorded.append(RecordedQp(lin, it.xs.copy(), it.us.copy(), data))
        return data, ws, lin

    def solve_qp(self, data: StageQp, stats: StepStats) -> QpResult:
        """Solve one assembled QP, counting its time, iterations and fallbacks into ``stats``."""
        return self._counted(lambda: self.qp.solve(data), stats)

    def solve_loaded_qp(self, x0: np.ndarray, stats: StepStats) -> QpResult:
        """Solve the QP the preparation handed over, with dx_0 = ``x0``, counting it into ``stats``."""
        return self._counted(lambda: self.qp.solve_loaded(x0), stats)

    def _counted(self, solve, stats: StepStats) -> QpResult | None:
        t2 = time.perf_counter()
        result = solve()
        stats.qp += time.perf_counter() - t2
        if result is None:  # a sensitivity feedback that was not a solution
            return None
        stats.qp_iterations += result.iterations
        stats.sqp_iterations += 1
        stats.qp_status = result.status
        if result.backend != self.qp.backend_name:
            stats.qp_fallbacks += 1
        if result.solved and self.ocp.ng:
            slack = result.slacks
            stats.max_slack = float(np.max(slack))
            per_tunnel = self.ocp.geometry_slack_per_tunnel(slack)
            if per_tunnel.size:
                stats.worst_tunnel = int(np.argmax(per_tunnel))
                stats.max_geometry_slack = float(per_tunnel[stats.worst_tunnel])
        return result

    def apply(self, it: Iterate, result: QpResult, alpha: float = 1.0) -> Iterate:
        return Iterate(it.xs + alpha * result.dxs, it.us + alpha * result.dus, result.solution.dynamics.copy(),
                       result.solution.rows.copy())

    def shift(self, it: Iterate) -> Iterate:
        """Shift the primal and dual iterate by one interval (the last node repeated)."""
        xs = np.vstack([it.xs[1:], it.xs[-1:]])
        us = np.vstack([it.us[1:], it.us[-1:]])
        y = np.vstack([it.y[1:], it.y[-1:]]) if it.y.size else it.y
        y_rows = np.vstack([it.y_rows[1:], it.y_rows[-1:]]) if it.y_rows.size else it.y_rows
        return Iterate(xs, us, y, y_rows)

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

    def prepare(self, t: float) -> None:
        """The preparation phase of the step at time ``t`` (s), before its measurement; nothing to prepare here."""

    def feedback(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        """Input u_0 for the measured state ``x_hat`` at time ``t``: the whole step (this solver has one phase)."""
        return self.step(x_hat, t)

    def step(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        raise NotImplementedError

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
        return self.ocp.cost(it.xs, it.us, ps, ws) + mu * float(np.sum(np.abs(self.ocp.defects(it.xs, it.us, ps))))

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
        """SQP from ``it`` (node 0 the measured state) until the KKT residual is below ``[solver] kkt_tolerance``,
        with a backtracking line search on the l1 merit, in at most ``max_iter`` QPs (`nlp_qp`: the Gauss-Newton
        Hessian plus the rows' curvature); sets ``stats.kkt_residual``, ``converged`` and ``line_search_failed``.
        Raises `NumericalFault` when a QP fails.

        The footprint weights are evaluated at each iterate, as the RTI's are at its linearization point, so a
        converged solution is a fixed point of the RTI too."""
        ps = self.ocp.node_parameters(t)
        tol = self.scenario.solver.kkt_tolerance
        mu = 1.0
        stats.converged = False
        for _ in range(max_iter):
            ws = self.ocp.windows(it.xs, ps)
            result, lin = self.nlp_iteration(it, ps, stats, ws)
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

    def restore_plan(self, plan: Iterate | None) -> None:
        """Fly on ``plan`` (a copy of an earlier `iterate`) again, after a `replan` that was not taken."""
        self.iterate = plan

    def replan(self, x: np.ndarray, t: float) -> StepStats:
        """Drop the plan (and any preparation) and solve the OCP to convergence at ``x`` for time ``t`` (s): after the
        problem changed under the loop (a tunnel blocked during the run)."""
        return self._converged_start(x, t)

    def start_plan(self, x0: np.ndarray) -> StepStats | None:
        """The plan a run starts from at the (known) start state ``x0``: in "extended" mode the OCP solved to
        convergence (`prepare`), before the clock starts; "strict" is the paper's method as it was first reproduced,
        from the all-hover guess (None)."""
        return self._converged_start(x0) if self.scenario.cost.mode == "extended" else None

    def _converged_start(self, x_hat: np.ndarray, t: float = 0.0) -> StepStats:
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

    def __init__(self, params: PhysicalParams, scenario: Scenario, transcription: Transcription | None = None):
        super().__init__(params, scenario, transcription)
        self.prepared: PreparedStep | None = None  #: the output of the last preparation phase, until its feedback
        self.refused_in_a_row = 0  #: sensitivities refused in a row (`prepare`)
        self.preparations_to_skip = 0  #: preparations left that leave the QP to the feedback
        self.last_qp_iterations: int | None = None  #: of the QP that gave the last step's solution (None: none yet)

    def replan(self, x: np.ndarray, t: float) -> StepStats:
        self.prepared = None  # prepared for the old problem
        return super().replan(x, t)

    def prepare(self, t: float) -> None:
        """Preparation phase of the step at time ``t`` (s): linearize and assemble at the shifted plan (node 0 at the
        predicted state), before the measurement. A failure is kept and reported by the feedback phase."""
        start = time.perf_counter()
        stats = StepStats()
        if self.iterate is None:  # no plan yet: the first feedback prepares at its measurement
            self.prepared = None
            return
        it = self.iterate
        data, fault, sensitivity = None, "", False
        try:
            data, _, _ = self.linearize_and_assemble(it, self.ocp.node_parameters(t), stats)
            loading = time.perf_counter()
            self.qp.load(data)  # every number handed to the QP solver now: the feedback changes only dx_0
            stats.assemble += time.perf_counter() - loading
        except NumericalFault as exc:
            fault = f"linearization failed: {exc}"
        # the QP at the predicted state, dx_0 = 0 (advanced step), unless it is cheap: when the last QP took at
        # most CHEAP_QP_ITERATIONS, solving this one in the feedback costs the step less than preparing it. A
        # refused sensitivity means the active set is changing (in front of a tunnel, for up to a second): that
        # step's prepared solve was work thrown away. So after n refusals in a row the next
        # min(2^(n-1), MAX_PREPARATIONS_SKIPPED) steps solve only in their feedback (one after the first refusal,
        # then two, four, ...), and the step after them tries again
        skip = self.preparations_to_skip > 0
        self.preparations_to_skip -= skip
        cheap = self.last_qp_iterations is not None and self.last_qp_iterations <= CHEAP_QP_ITERATIONS
        if not fault and self.qp.has_sensitivity and not skip and not cheap:
            solving = time.perf_counter()
            result = self.qp.solve_prepared()
            stats.qp += time.perf_counter() - solving
            stats.qp_iterations += result.iterations
            sensitivity = result.solved
            self.last_qp_iterations = result.iterations
        stats.preparation = time.perf_counter() - start
        self.prepared = PreparedStep(t=t, iterate=it, data=data, stats=stats, fault=fault, sensitivity=sensitivity)

    def feedback(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        """Feedback phase: input u_0 (5,) for the measured state ``x_hat`` at time ``t`` (s), and the step's
        statistics (its preparation included). Without a preparation for ``t``, it first prepares at ``x_hat``."""
        if self.prepared is None or abs(self.prepared.t - t) > PREPARED_TIME_TOLERANCE:
            if self.iterate is None:
                self.iterate = self.initial_iterate(x_hat)
            self.prepare(t)
        prepared, self.prepared = self.prepared, None
        start = time.perf_counter()
        stats = prepared.stats
        u0 = self._feedback(prepared, x_hat, stats, start)
        elapsed = time.perf_counter() - start
        if not stats.feedback:  # no u_0 from the QP (a fault): all of it was latency
            stats.feedback = elapsed
        stats.after_feedback = elapsed - stats.feedback
        stats.total = stats.preparation + stats.feedback + stats.after_feedback
        return u0, stats

    def _feedback(self, prepared: PreparedStep, x_hat: np.ndarray, stats: StepStats, start: float) -> np.ndarray:
        """u_0 for ``x_hat``: the prepared solution plus its sensitivity when that solves the QP with the new dx_0,
        else the QP solved; ``stats.feedback`` is set when u_0 is known, before the rest of the step."""
        if not self.check_measurement(x_hat, stats):
            return self.fallback(stats, stats.fault)
        if prepared.fault:
            return self.fallback(stats, prepared.fault)
        it = prepared.iterate
        x0 = x_hat - it.xs[0]
        result = self._counted(lambda: self.qp.sensitivity_feedback(x0), stats) if prepared.sensitivity else None
        stats.feedback_path = "sensitivity"
        if prepared.sensitivity:
            self.refused_in_a_row = 0 if result is not None else self.refused_in_a_row + 1
            if result is None:
                self.preparations_to_skip = min(2 ** (self.refused_in_a_row - 1), MAX_PREPARATIONS_SKIPPED)
        if result is None:
            result = self.solve_loaded_qp(x0, stats)
            stats.feedback_path = "solve"
            self.last_qp_iterations = result.iterations
        if not result.solved:
            self.last_qp_data = self.qp.with_initial_state(prepared.data, x0)
            return self.fallback(stats, f"QP {result.status}")
        u0 = it.us[0] + result.dus[0]
        if np.all(np.isfinite(u0)):
            stats.feedback = time.perf_counter() - start  # u_0 is known: the latency ends here
        self.last_qp_data = self.qp.with_initial_state(prepared.data, x0)
        new = self.apply(it, result)
        new.xs[0] = x_hat  # the plan starts at the measurement (the QP holds dx_0 to its feasibility tolerance)
        if not (np.all(np.isfinite(new.xs)) and np.all(np.isfinite(new.us))):
            return self.fallback(stats, "step is not finite")
        self.solution = new
        self.iterate = self.shift(new)
        return new.us[0].copy()

    def step(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        """Both phases at once: prepare at the predicted state, then embed ``x_hat`` and solve."""
        self.prepare(t)
        return self.feedback(x_hat, t)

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
            stats.total = stats.feedback = time.perf_counter() - start
            return self.fallback(stats, str(exc)), stats
        if not (np.all(np.isfinite(solution.xs)) and np.all(np.isfinite(solution.us))):
            stats.total = stats.feedback = time.perf_counter() - start
            return self.fallback(stats, "step is not finite"), stats
        self.solution = solution
        self.iterate = self.shift(solution)
        stats.total = stats.feedback = time.perf_counter() - start  # one phase: all of it is latency
        return solution.us[0].copy(), stats


#: The MPC solvers by name (`plan --solver`, a sweep's ``solver``).
SOLVERS = {RtiSolver.name: RtiSolver, FullSqpSolver.name: FullSqpSolver}
#: The solver of the paper's real-time MPC.
DEFAULT_SOLVER = RtiSolver.name
