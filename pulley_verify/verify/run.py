"""`verify`: a recorded run judged by Drake geometry, a replay in Drake, and the cable tension; one JSON report."""

from __future__ import annotations

import time
from pathlib import Path

from pulley_verify.params import PhysicalParams
from pulley_verify.verify.collisions import MAX_DISTANCE, SUBSAMPLES, check_collisions, sample_indices
from pulley_verify.verify.consistency import STEP_DEFECT_TOLERANCE, replay_defects
from pulley_verify.verify.run_dir import load_run
from pulley_verify.verify.tension import tension_along


def verify_run(directory: str | Path, *, params: PhysicalParams | None = None, subsamples: int = SUBSAMPLES,
               defect_tolerance: float = STEP_DEFECT_TOLERANCE, max_distance: float = MAX_DISTANCE,
               progress: bool = False) -> dict:
    """The verification report of a run directory (docs/verification.md, keys in docs/outputs.md); ``passed`` is
    False when a check fails.

    Raises `ConfigError` for a directory that is not a readable run.
    """
    start = time.perf_counter()
    run = load_run(directory, params)
    traj, scenario = run.trajectory, run.scenario
    timing = {}
    clock = time.perf_counter()
    indices = sample_indices(len(traj.t) - 1, run.substeps, subsamples)
    collisions = check_collisions(traj.t_fine, traj.x_fine, indices, scenario, run.params,
                                  max_distance=max_distance, progress=progress)
    timing["collisions"] = time.perf_counter() - clock
    clock = time.perf_counter()
    if scenario.plant.lock_pulley:  # Drake's plant has no locked pulley: no replay
        consistency = None
    else:
        consistency = replay_defects(traj.t, traj.x, traj.u, run.params, tolerance=defect_tolerance,
                                     progress=progress)
    timing["replay"] = time.perf_counter() - clock
    clock = time.perf_counter()
    tension = tension_along(traj.t, traj.x, traj.u, traj.t_fine, traj.x_fine, run.substeps, run.params,
                            locked_pulley=scenario.plant.lock_pulley)
    timing["tension"] = time.perf_counter() - clock
    failures = []
    if not collisions.collision_free:
        failures.append("collision")
    if consistency is not None and not consistency.consistent:
        failures.append("step defect over tolerance")
    if not tension.taut:
        failures.append("slack cable")
    consistency_dict = consistency.to_dict() if consistency is not None else {
        "max_step_defect": None, "step_defect_tolerance": defect_tolerance, "step_consistent": None,
        "replay_skipped": "locked pulley: the Drake plant has no brake on the cable length"}
    timing["total"] = time.perf_counter() - start
    plant = run.summary.get("plant", {"name": scenario.plant.model})
    return {
        "run": str(run.directory), "scenario": run.summary.get("scenario", scenario.name), "plant": plant,
        "status": traj.status,
        "duration_s": float(traj.t[-1] - traj.t[0]), "steps": len(traj.u), "subsamples": subsamples,
        "passed": not failures, "failures": failures,
        **collisions.to_dict(), **consistency_dict, **tension.to_dict(),
        "timing_s": timing,
    }
