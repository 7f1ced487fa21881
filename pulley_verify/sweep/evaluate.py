"""One case of a sweep, as a Dask task: a closed-loop run, its check, and the result row. Never raises."""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

from pulley_verify.sweep.spec import Case

#: Outcomes of a case, best first.
OUTCOMES = ("passed", "collided", "not_reached", "failed")
#: How a case's collisions and clearances were judged.
CHECK_NAME = "geometry"
#: Longest failure reason kept in the table (characters).
MAX_REASON = 300


@dataclass
class CaseResult:
    """What a worker sends back: the row, and the run itself when the sweep keeps it."""

    row: dict
    trajectory: object | None = None  #: a `pulley_verify.mpc.Trajectory`
    summary: dict | None = None


def one_line(text: str, limit: int = MAX_REASON) -> str:
    """``text`` on one line (a table row is one line of the file), at most ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def outcome_of(summary: dict) -> tuple[str, str]:
    """(outcome, reason) of a run's summary: a collision first, then a stopped run, then a missed goal."""
    clearance = summary.get("min_clearance_m")
    if not summary["collision_free"]:
        per_body = summary.get("min_clearance_per_body_m") or {}
        body = min((b for b, v in per_body.items() if v is not None), key=lambda b: per_body[b], default="?")
        return "collided", f"{body} reaches a plate (min clearance {clearance * 100:.2f} cm)"
    if summary["status"] != "completed":
        return "failed", one_line(summary["status"])
    if not summary["reached"]:
        return "not_reached", f"final error {summary['final_error_m']:.3f} m"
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


def check_run(trajectory, summary: dict, case: Case) -> dict:
    """The case's verification: exact analytic clearances of every body at every plant sample
    (`pulley_verify.mpc.summarize`, already in ``summary``)."""
    per_body = summary.get("min_clearance_per_body_m") or {}
    finite = {b: v for b, v in per_body.items() if v is not None}
    return {"check": CHECK_NAME, "collision_free": summary["collision_free"],
            "min_clearance_m": summary["min_clearance_m"],
            "closest_body": min(finite, key=finite.get) if finite else ""}


def run_case(case: Case, keep_runs: str = "none") -> CaseResult:
    """Fly ``case`` in closed loop, check it, and return its row; an exception becomes a "failed" row.

    ``keep_runs`` ("none", "failed", "all") decides whether the trajectory and summary travel back too.
    """
    from pulley_verify.mpc import plan

    started = time.perf_counter()
    base = {"case_id": case.case_id, "case": case.index, **case.values,
            "worker": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        trajectory, summary = plan(case.scenario, None, case.params, solver=case.solver)
        check = check_run(trajectory, summary, case)
        summary = {**summary, "collision_free": check["collision_free"], "min_clearance_m": check["min_clearance_m"]}
        outcome, reason = outcome_of(summary)
        row = {**base, "outcome": outcome, "reason": reason, "reached": summary["reached"],
               "collision_free": check["collision_free"], "min_clearance_m": check["min_clearance_m"],
               "closest_body": check["closest_body"],
               "through_tunnels": through_tunnels(trajectory.t_fine, trajectory.x_fine, case.scenario),
               "final_error_m": summary["final_error_m"],
               "status": one_line(summary["status"], 80), "steps": summary["steps"], "faults": summary["faults"],
               "qp_fallbacks": summary["qp_fallbacks"],
               "cable_length_min_m": summary["cable_length_range_m"][0], "max_tilt_rad": summary["max_tilt_rad"],
               **_stats(trajectory.solve_time, case.scenario.horizon.dt), "check": check["check"]}
    except Exception as exc:  # any failure of one case is that case's result, never the sweep's
        trajectory = summary = None
        row = {**base, "outcome": "failed", "reason": one_line(f"{type(exc).__name__}: {exc}"), "check": ""}
    row["run_s"] = time.perf_counter() - started
    row["finished_utc"] = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    keep = keep_runs == "all" or (keep_runs == "failed" and row["outcome"] != "passed")
    return CaseResult(row, trajectory if keep else None, summary if keep else None)


def failed_row(case: Case, reason: str) -> dict:
    """The row of a case whose task itself failed (its worker died, it could not be unpickled, ...)."""
    return {"case_id": case.case_id, "case": case.index, **case.values, "outcome": "failed",
            "reason": one_line(reason), "check": "", "worker": "",
            "finished_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
