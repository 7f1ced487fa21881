"""Timing benchmark: closed-loop runs of one scenario with the RTI solver (each QP backend) and the full SQP.

Each step's time is split into the RTI's two phases: the preparation (linearize, assemble and, with HPIPM, solve the
QP at the predicted state, before the measurement) and the feedback (the latency from the measurement to u_0: one
sensitivity solve, or the QP solved when the active set changed).

Every run flies the same scenario on the same plant. Per-step times count from the first MPC step (it is part of a
real flight); building the solver (CasADi functions, code generation and compilation, the QP's pattern and the QP
solver's set-up) happens before and is reported separately as ``build_s``.
"""

from __future__ import annotations

import os
import platform
import resource
import time
from dataclasses import replace

import numpy as np

from pulley_verify.mpc import run_mpc, summarize
from pulley_verify.names import QP_BACKENDS
from pulley_verify.ocp.solver import SOLVERS
from pulley_verify.params import PhysicalParams
from pulley_verify.run_record import Trajectory
from pulley_verify.scenario import Scenario

#: The paper's Table 3 (MATMPC, compiled C, qpOASES on a condensed QP, Intel i7-1165G7), ms per MPC step.
PAPER_TABLE_3 = {"rti": {"mean_ms": 18.30, "max_ms": 68.91}, "full_sqp": {"mean_ms": 177.1, "max_ms": 3347.0}}


def step_statistics(traj: Trajectory) -> dict:
    """Per-step solve-time statistics (ms) and the RTI split and QP iterations of one run."""
    ms = traj.solve_time * 1e3
    return {
        "steps": int(ms.size),
        "mean_ms": float(np.mean(ms)),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(np.max(ms)),
        "first_step_ms": float(ms[0]),
        "linearize_ms": float(np.mean(traj.linearize_time) * 1e3),
        "assemble_ms": float(np.mean(traj.assemble_time) * 1e3),
        "qp_ms": float(np.mean(traj.qp_time) * 1e3),
        **phase_statistics(traj),
        "qp_iterations_mean": float(np.mean(traj.qp_iterations)),
        "qp_iterations_max": int(np.max(traj.qp_iterations)),
        "sqp_iterations_mean": float(np.mean(traj.sqp_iterations)),
        "sqp_iterations_max": int(np.max(traj.sqp_iterations)),
        "faults": int(np.sum(traj.fault)),
        "qp_fallbacks": int(np.sum(traj.qp_fallbacks)),
    }


def phase_statistics(traj: Trajectory) -> dict:
    """The RTI's two phases (ms): the preparation (before the measurement) and the feedback (the latency from the
    measurement to u_0), and the feedback's share of the whole step."""
    preparation, feedback = traj.preparation_time * 1e3, traj.feedback_time * 1e3
    if feedback.size == 0:
        return {}
    return {
        "preparation_mean_ms": float(np.mean(preparation)), "feedback_mean_ms": float(np.mean(feedback)),
        "feedback_median_ms": float(np.median(feedback)), "feedback_p99_ms": float(np.percentile(feedback, 99)),
        "feedback_max_ms": float(np.max(feedback)),
        "feedback_share_of_step": float(np.mean(feedback) / max(np.mean(traj.solve_time) * 1e3, 1e-12)),
        **feedback_paths(traj),
    }


def feedback_paths(traj: Trajectory) -> dict:
    """How many feedbacks took the sensitivity of the QP solved in the preparation, and how many solved the QP."""
    if traj.feedback_sensitivity is None:
        return {}
    by_sensitivity = int(np.sum(traj.feedback_sensitivity))
    return {"feedback_sensitivity_steps": by_sensitivity,
            "feedback_solved_steps": int(traj.feedback_sensitivity.size - by_sensitivity)}


def hpipm_build(kind: str = "generic") -> dict:
    """Which HPIPM build the hpipm backend loads here for ``[solver] hpipm_build = kind`` (no machine paths), and
    the notice of what the generic one leaves on the table."""
    from pulley_verify.ocp.backends.optimized import build_notice, select_library

    return {**select_library(kind).summary(), "notice": build_notice(kind)}


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> dict:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            names = [line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")]
        if names:
            cpu = names[0]
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    def of(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    return {name: of(name) for name in ("casadi", "clarabel", "numpy", "drake", "pin", "cvxpy-base", "scipy")}


def timed_run(params: PhysicalParams, scenario: Scenario, solver: str, *, progress: bool = False) -> dict:
    """Build the solver (timed apart), fly the scenario, return its statistics and outcome."""
    t0 = time.perf_counter()
    mpc = SOLVERS[solver](params, scenario)
    build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    traj = run_mpc(params, scenario, solver_object=mpc, progress=progress)
    run_s = time.perf_counter() - t1
    summary = summarize(traj, params, scenario)
    return {
        "solver": solver, "qp_backend": scenario.solver.qp_backend, **step_statistics(traj),
        "build_s": build_s, "codegen": mpc.ocp.build_report(), "compiled": mpc.ocp.compiled,
        "run_wall_s": run_s, "reached": summary.reached, "collision_free": summary.collision_free,
        "min_clearance_m": summary.min_clearance_m, "peak_memory_mb": peak_memory_mb(),
    }


def bench(params: PhysicalParams, scenario: Scenario, *, backends: tuple[str, ...] = QP_BACKENDS,
          full_sqp: bool = True, progress: bool = False) -> dict:
    """RTI with each QP backend, then the full SQP with the scenario's backend, in one process (ratios comparable)."""
    default_backend = scenario.solver.qp_backend
    runs = {}
    for backend in backends:
        variant = scenario.replace(solver=replace(scenario.solver, qp_backend=backend))
        runs[backend] = timed_run(params, variant, "rti", progress=progress)
    rti = runs.get(default_backend) or timed_run(params, scenario, "rti", progress=progress)
    report = {
        "scenario": scenario.name, "N": scenario.horizon.N, "dt": scenario.horizon.dt,
        "duration_s": scenario.duration, "default_qp_backend": default_backend,
        "rti": rti, "rti_by_backend": runs,
        "paper_table_3": PAPER_TABLE_3, "machine": machine(), "versions": versions(),
        "hpipm_build": hpipm_build(scenario.solver.hpipm_build),
    }
    if full_sqp:
        sqp = timed_run(params, scenario, "full_sqp", progress=progress)
        report["full_sqp"] = sqp
        report["full_sqp_over_rti_mean"] = sqp["mean_ms"] / rti["mean_ms"]
    report["peak_memory_mb"] = peak_memory_mb()
    return report


def format_table(report: dict) -> str:
    """The benchmark as a text table beside the paper's Table 3."""
    lines = [f"{report['scenario']}: N = {report['N']}, dt = {report['dt']} s, {report['duration_s']} s closed loop; "
             f"{report['machine']['cpu']} ({report['machine']['cores']} cores)",
             f"{'run':22s} {'mean':>8s} {'median':>8s} {'p99':>8s} {'max':>8s} {'first':>8s} {'lin':>6s} "
             f"{'asm':>6s} {'qp':>6s} {'fb':>6s} {'fb p99':>7s} {'QP its':>7s} {'build s':>8s}  outcome"]

    def row(name, r):
        outcome = ("reached" if r["reached"] else "NOT reached") + (", collision-free" if r["collision_free"]
                                                                     else ", COLLISION")
        return (f"{name:22s} {r['mean_ms']:8.2f} {r['median_ms']:8.2f} {r['p99_ms']:8.2f} {r['max_ms']:8.2f} "
                f"{r['first_step_ms']:8.2f} {r['linearize_ms']:6.2f} {r['assemble_ms']:6.2f} {r['qp_ms']:6.2f} "
                f"{r.get('feedback_mean_ms', float('nan')):6.2f} {r.get('feedback_p99_ms', float('nan')):7.2f} "
                f"{r['qp_iterations_mean']:7.1f} {r['build_s']:8.2f}  {outcome}")

    for backend, r in report["rti_by_backend"].items():
        lines.append(row(f"rti ({backend})", r))
    for backend, r in report["rti_by_backend"].items():
        if "feedback_sensitivity_steps" in r:
            lines.append(f"rti ({backend}) feedback: {r['feedback_share_of_step']:.0%} of the step; "
                         f"{r['feedback_sensitivity_steps']} steps by sensitivity, {r['feedback_solved_steps']} "
                         f"solved the QP")
    if "full_sqp" in report:
        lines.append(row(f"full_sqp ({report['default_qp_backend']})", report["full_sqp"]))
        lines.append(f"full SQP / RTI mean: {report['full_sqp_over_rti_mean']:.1f}x (paper: "
                     f"{PAPER_TABLE_3['full_sqp']['mean_ms'] / PAPER_TABLE_3['rti']['mean_ms']:.1f}x)")
    lines.append(f"paper Table 3 (i7-1165G7, MATMPC + qpOASES): RTI {PAPER_TABLE_3['rti']['mean_ms']} / "
                 f"{PAPER_TABLE_3['rti']['max_ms']} ms, without RTI {PAPER_TABLE_3['full_sqp']['mean_ms']} / "
                 f"{PAPER_TABLE_3['full_sqp']['max_ms']} ms (mean / max)")
    lines.append(f"columns: ms per MPC step (lin / asm / qp: mean of the RTI split, qp both "
                 f"phases' QP work; fb: the feedback phase, from the measurement to u_0, mean and p99); build in s; peak memory {report['peak_memory_mb']:.0f} MB")
    build = report["hpipm_build"]
    lines.append(f"HPIPM: {build['build']} build (BLASFEO {build['blasfeo']})"
                 + (f"; note: {build['notice']}" if build["notice"] else ""))
    return "\n".join(lines)
