"""`verify`: a recorded run judged by Drake geometry, a replay in Drake, and the cable tension; one report."""

from __future__ import annotations

import time
from pathlib import Path

from pulley_verify.params import PhysicalParams
from pulley_verify.resources import portable_path
from pulley_verify.run_record import ReplaySummary, VerificationReport, VerificationTiming, load_run
from pulley_verify.verify.collisions import check_collisions, sample_indices
from pulley_verify.verify.consistency import replay_defects
from pulley_verify.verify.settings import MAX_DISTANCE, STEP_DEFECT_TOLERANCE, SUBSAMPLES
from pulley_verify.verify.tension import tension_along

#: Why a run with a locked pulley has no step replay.
REPLAY_SKIPPED_LOCKED = "locked pulley: the Drake plant has no brake on the cable length"


def verify_run(directory: str | Path, *, params: PhysicalParams | None = None, subsamples: int = SUBSAMPLES,
               defect_tolerance: float = STEP_DEFECT_TOLERANCE, max_distance: float = MAX_DISTANCE,
               progress: bool = False) -> VerificationReport:
    """The verification report of a run directory (docs/verification.md, keys in docs/outputs.md); ``passed`` is
    False when a check fails.

    Raises `ConfigError` for a directory that is not a readable run.
    """
    start = time.perf_counter()
    run = load_run(directory, params)
    traj, scenario = run.trajectory, run.scenario
    clock = time.perf_counter()
    indices = sample_indices(len(traj.t) - 1, run.substeps, subsamples)
    collisions = check_collisions(traj.t_fine, traj.x_fine, indices, scenario, run.params,
                                  max_distance=max_distance, progress=progress)
    collisions_s = time.perf_counter() - clock
    clock = time.perf_counter()
    if scenario.plant.lock_pulley:  # Drake's plant has no locked pulley: no replay
        replay = ReplaySummary(max_step_defect=None, step_defect_tolerance=defect_tolerance, step_consistent=None,
                               replay_skipped=REPLAY_SKIPPED_LOCKED)
    else:
        replay = replay_defects(traj.t, traj.x, traj.u, run.params, tolerance=defect_tolerance,
                                progress=progress).summary()
    replay_s = time.perf_counter() - clock
    clock = time.perf_counter()
    tension = tension_along(traj.t, traj.x, traj.u, traj.t_fine, traj.x_fine, run.substeps, run.params,
                            locked_pulley=scenario.plant.lock_pulley).summary()
    tension_s = time.perf_counter() - clock
    failures = []
    if not collisions.collision_free:
        failures.append("collision")
    if replay.step_consistent is False:
        failures.append("step defect over tolerance")
    if not tension.taut:
        failures.append("slack cable")
    summary = run.summary
    return VerificationReport(
        run=portable_path(run.directory), scenario=summary.scenario if summary else scenario.name,
        plant=summary.plant if summary and summary.plant else {"name": scenario.plant.model},
        status=traj.status, duration_s=float(traj.t[-1] - traj.t[0]), steps=len(traj.u), subsamples=subsamples,
        passed=not failures, failures=tuple(failures), collisions=collisions.summary(), replay=replay,
        tension=tension, timing_s=VerificationTiming(collisions=collisions_s, replay=replay_s, tension=tension_s,
                                                     total=time.perf_counter() - start))
