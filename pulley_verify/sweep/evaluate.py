"""One case of a sweep, as a Dask task: a closed-loop run, its check, and the result row. Never raises."""

from __future__ import annotations

import os
import socket
import tempfile
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from pulley_verify.errors import ConfigError
from pulley_verify.run_record import RunSummary
from pulley_verify.sweep.spec import Case

#: Outcomes of a case, best first.
OUTCOMES = ("passed", "collided", "not_reached", "failed")
#: Longest failure reason kept in the table (characters).
MAX_REASON = 300


@dataclass
class CaseResult:
    """What a worker sends back: the row, and the run directory's files when the sweep keeps the run."""

    row: dict
    files: dict[str, bytes] = field(default_factory=dict)  #: file name -> content (trajectory.npz, ...)


def one_line(text: str, limit: int = MAX_REASON) -> str:
    """``text`` on one line (a table row is one line of the file), at most ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def outcome_of(result: dict, contact: str = "") -> tuple[str, str]:
    """(outcome, reason) of a checked run (its summary and check): a collision first, then a stopped run, then a
    missed goal."""
    clearance = result.get("min_clearance_m")
    if not result["collision_free"]:
        where = contact or f"{result.get('closest_body') or 'a body'} reaches a plate"
        depth = "" if clearance is None else f" (min clearance {clearance * 100:.2f} cm)"
        return "collided", where + depth
    if result["status"] != "completed":
        return "failed", one_line(result["status"])
    if not result["reached"]:
        return "not_reached", f"final error {result['final_error_m']:.3f} m"
    return "passed", ""


def _stats(solve_time_s: np.ndarray, dt: float) -> dict:
    ms = np.asarray(solve_time_s, dtype=float) * 1e3
    if not len(ms):
        return {"solve_ms_mean": None, "solve_ms_median": None, "solve_ms_p95": None, "solve_ms_max": None,
                "over_budget_steps": 0}
    return {"solve_ms_mean": float(ms.mean()), "solve_ms_median": float(np.median(ms)),
            "solve_ms_p95": float(np.percentile(ms, 95)), "solve_ms_max": float(ms.max()),
            "over_budget_steps": int(np.sum(ms > dt * 1e3))}


def through_tunnels(t: np.ndarray, x: np.ndarray, scenario) -> bool | None:
    """Whether the load went through every tunnel: inside each one's footprint at some sample, and between its
    plates at every sample it is inside the footprint (False for a detour around or over a tunnel; None without
    tunnels). ``t`` (T,) s, ``x`` (T, 20) states."""
    from pulley_verify import state as S

    if not scenario.tunnels:
        return None
    p = x[:, S.X_L]
    for tunnel in scenario.tunnels:
        # a moving tunnel is a translation at its velocity (m/s): each interval's bounds at each sample
        (x0, x1), (y0, y1), (z0, z1) = ((np.asarray(getattr(tunnel, axis)) + v * t[:, None]).T
                                        for axis, v in zip("xyz", tunnel.velocity, strict=True))
        inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
        if not inside.any() or not np.all((p[inside, 2] > z0[inside]) & (p[inside, 2] < z1[inside])):
            return False
    return True


def verify_check(run_dir: Path) -> dict:
    """The case's verification by `pulley_verify.verify.verify_run` (Drake geometry, step replay, tension) on its
    run directory, as table columns."""
    from pulley_verify.run_record import verification_path, write_verification
    from pulley_verify.verify.run import verify_run

    report = verify_run(run_dir)
    write_verification(verification_path(run_dir), report)  # as `pulley-verify verify DIR` writes it
    c = report.collisions
    contact, event = c.first_contact, c.first_contact or c.closest
    return {"check": "verify", "collision_free": c.collision_free, "min_clearance_m": c.min_clearance_m,
            "min_clearance_analytic_m": c.min_clearance_analytic_m,
            "closest_body": event.body if event else "",
            "contact": "" if contact is None else (f"{contact.body} / tunnel {contact.tunnel} {contact.plate} "
                                                   f"plate at t = {contact.t_s:.2f} s"),
            "verify_passed": report.passed, "verify_failures": "; ".join(report.failures),
            "max_step_defect": report.replay.max_step_defect, "min_tension_N": report.tension.min_tension_N,
            "taut": report.tension.taut}


def analytic_check(summary: RunSummary) -> dict:
    """The case's check by exact analytic clearances of every body at every plant sample (already in ``summary``,
    `pulley_verify.mpc.summarize`)."""
    finite = {b: v for b, v in summary.min_clearance_per_body_m.items() if v is not None}
    return {"check": "analytic", "collision_free": summary.collision_free,
            "min_clearance_m": summary.min_clearance_m, "min_clearance_analytic_m": summary.min_clearance_m,
            "closest_body": min(finite, key=finite.get) if finite else ""}


def _outcome_fields(summary: RunSummary) -> dict:
    """The summary's fields `outcome_of` judges (the check's columns then take precedence)."""
    return {"status": summary.status, "reached": summary.reached, "final_error_m": summary.final_error_m,
            "collision_free": summary.collision_free, "min_clearance_m": summary.min_clearance_m}


def _check(case: Case, run_dir: Path, summary: RunSummary) -> dict:
    if case.check == "analytic":
        return analytic_check(summary)
    try:
        return verify_check(run_dir)
    except ConfigError as exc:  # a run verify cannot read (a diverged one: non-finite states)
        return {**analytic_check(summary), "check": "analytic", "verify_failures": one_line(f"not verified: {exc}")}


def run_case(case: Case, keep_runs: str = "none") -> CaseResult:
    """Fly ``case`` in closed loop, check it, and return its row; an exception becomes a "failed" row.

    The run is written to a temporary run directory on the worker (what `verify` reads); ``keep_runs`` ("none",
    "failed", "all") decides whether its files travel back with the row.
    """
    from pulley_verify.mpc import plan

    started = time.perf_counter()
    base = {"case_id": case.case_id, "case": case.index, **case.values,
            "worker": f"{socket.gethostname()}:{os.getpid()}"}
    files: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory(prefix="pulley-verify-case-") as tmp:
        run_dir = Path(tmp) / case.case_id
        try:
            trajectory, summary = plan(case.scenario, run_dir, case.params, solver=case.solver)
            check = _check(case, run_dir, summary)
            outcome, reason = outcome_of({**_outcome_fields(summary), **check}, check.get("contact", ""))
            row = {**base, "outcome": outcome, "reason": reason, "reached": summary.reached, **check,
                   "through_tunnels": through_tunnels(trajectory.t_fine, trajectory.x_fine, case.scenario),
                   "final_error_m": summary.final_error_m,
                   "status": one_line(summary.status, 80), "steps": summary.steps, "faults": summary.faults,
                   "qp_fallbacks": summary.qp_fallbacks,
                   "cable_length_min_m": summary.cable_length_range_m[0], "max_tilt_rad": summary.max_tilt_rad,
                   **_stats(trajectory.solve_time, case.scenario.horizon.dt)}
        except Exception as exc:  # any failure of one case is that case's result, never the sweep's
            row = {**base, "outcome": "failed", "reason": one_line(f"{type(exc).__name__}: {exc}"), "check": ""}
        row.pop("contact", None)
        keep = keep_runs == "all" or (keep_runs == "failed" and row["outcome"] != "passed")
        if keep and run_dir.is_dir():
            files = {p.name: p.read_bytes() for p in sorted(run_dir.iterdir()) if p.is_file()}
    row["run_s"] = time.perf_counter() - started
    row["finished_utc"] = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    return CaseResult(row, files)


def failed_row(case: Case, reason: str) -> dict:
    """The row of a case whose task itself failed (its worker died, it could not be unpickled, ...)."""
    return {"case_id": case.case_id, "case": case.index, **case.values, "outcome": "failed",
            "reason": one_line(reason), "check": "", "worker": "",
            "finished_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
