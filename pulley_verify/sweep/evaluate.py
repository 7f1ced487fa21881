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
from pulley_verify.sweep.outcomes import one_line, outcome_of, plant_is_model
from pulley_verify.sweep.spec import Case
from pulley_verify.verify.tunnels import through_tunnels, through_tunnels_in_the_way


@dataclass
class CaseResult:
    """What a worker sends back: the row, and the run directory's files when the sweep keeps the run."""

    row: dict
    files: dict[str, bytes] = field(default_factory=dict)  #: file name -> content (trajectory.npz, ...)


def _stats(solve_time_s: np.ndarray, dt: float) -> dict:
    ms = np.asarray(solve_time_s, dtype=float) * 1e3
    if not len(ms):
        return {"solve_ms_mean": None, "solve_ms_median": None, "solve_ms_p95": None, "solve_ms_max": None,
                "over_budget_steps": 0}
    return {"solve_ms_mean": float(ms.mean()), "solve_ms_median": float(np.median(ms)),
            "solve_ms_p95": float(np.percentile(ms, 95)), "solve_ms_max": float(ms.max()),
            "over_budget_steps": int(np.sum(ms > dt * 1e3))}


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
            "max_step_defect": report.replay.max_step_defect, "step_consistent": report.replay.step_consistent,
            "min_tension_N": report.tension.min_tension_N, "taut": report.tension.taut}


def analytic_check(summary: RunSummary) -> dict:
    """The case's check without Drake, from ``summary``: the clearances of `pulley_verify.geometry.clearances` at
    every plant sample (load and cable exact, the rotor disc sampled, so it can read up to about 1 cm too large),
    ``collision_free`` also needing the certified bound of the verifier's disc cover positive
    (`pulley_verify.geometry.disc_cover_clearance_bound`), and the cable tension at every plant sample as the plant
    had it (`pulley_verify.plant.flight_tension`); no replay."""
    finite = {b: v for b, v in summary.min_clearance_per_body_m.items() if v is not None}
    check = {"check": "analytic", "collision_free": summary.collision_free,
             "min_clearance_m": summary.min_clearance_m, "min_clearance_analytic_m": summary.min_clearance_m,
             "closest_body": min(finite, key=finite.get) if finite else "",
             "min_tension_N": summary.min_tension_N, "taut": summary.taut}
    bound = summary.quadrotor_cover_clearance_bound_m
    if not summary.collision_free and summary.min_clearance_m is not None and summary.min_clearance_m > 0:
        check["contact"] = f"the rotor disc is not certified clear of the plates (cover bound {bound * 100:.2f} cm)"
    return check


def _outcome_fields(summary: RunSummary, case: Case) -> dict:
    """The summary's fields `outcome_of` judges (the check's columns then take precedence)."""
    return {"status": summary.status, "reached": summary.reached, "final_error_m": summary.final_error_m,
            "collision_free": summary.collision_free, "min_clearance_m": summary.min_clearance_m,
            "plant_is_model": plant_is_model(case.scenario.plant)}


def _check(case: Case, run_dir: Path, summary: RunSummary, trajectory) -> dict:
    if case.check == "analytic":
        return analytic_check(summary)
    try:
        return verify_check(run_dir)
    except ConfigError as exc:  # a run verify cannot read (a diverged one: non-finite states)
        return {**analytic_check(summary), "check": "analytic", "verify_error": one_line(str(exc)),
                "verify_failures": one_line(f"not verified: {exc}")}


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
            check = _check(case, run_dir, summary, trajectory)
            outcome, reason = outcome_of({**_outcome_fields(summary, case), **check}, check.get("contact", ""))
            row = {**base, "outcome": outcome, "reason": reason, "reached": summary.reached, **check,
                   "through_tunnels": through_tunnels(trajectory.t_fine, trajectory.x_fine, case.scenario.tunnels),
                   "through_tunnels_in_the_way": through_tunnels_in_the_way(
                       trajectory.t_fine, trajectory.x_fine, case.scenario.tunnels,
                       case.scenario.start_load_position, case.scenario.goal_load_position),
                   "final_error_m": summary.final_error_m,
                   "status": one_line(summary.status, 80), "steps": summary.steps, "faults": summary.faults,
                   "qp_fallbacks": summary.qp_fallbacks,
                   "cable_length_min_m": summary.cable_length_range_m[0], "max_tilt_rad": summary.max_tilt_rad,
                   **_stats(trajectory.solve_time, case.scenario.horizon.dt)}
        except Exception as exc:  # any failure of one case is that case's result, never the sweep's
            row = {**base, "outcome": "failed", "reason": one_line(f"{type(exc).__name__}: {exc}"), "check": ""}
        row.pop("contact", None)
        row.pop("verify_error", None)  # in verify_failures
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
