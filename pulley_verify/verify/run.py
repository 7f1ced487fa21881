"""`verify`: a recorded run judged by Drake geometry, a replay in Drake, and the cable tension; one report.

The run is judged on the plant that flew it (`plant_that_flew`): the step replay runs that plant (with its own
parameters: the load-mass and pulley-inertia factors of ``[plant]``, and the input latency), and the tension is the
one of that plant's physics (the exact rotor model for drake-hifi, whose cable force it is to the plant's
discretization error; the paper's model otherwise), with its parameters. The MPC's model mismatch, a replay against
the model (``[model] dynamics`` or ``model=``) with the model's parameters, is reported beside it and judged by
nothing.
"""

from __future__ import annotations

import time
from pathlib import Path

from pulley_verify.params import PhysicalParams
from pulley_verify.plant import PLANT_DYNAMICS, flight_tension, plant_params
from pulley_verify.resources import portable_path
from pulley_verify.run_record import (
    JudgedOn,
    ModelMismatch,
    ReplaySummary,
    VerificationReport,
    VerificationTiming,
    load_run,
)
from pulley_verify.scenario import Scenario, check_input_latency
from pulley_verify.verify.collisions import check_collisions, sample_indices
from pulley_verify.verify.consistency import replay_defects
from pulley_verify.verify.settings import MAX_DISTANCE, STEP_DEFECT_TOLERANCE, SUBSAMPLES

#: Why a run with a locked pulley has no step replay.
REPLAY_SKIPPED_LOCKED = "locked pulley: the Drake plant has no brake on the cable length"


def plant_that_flew(params: PhysicalParams, scenario: Scenario, dt: float):
    """The Drake plant that replays a run: the continuous plant of the paper's model (closed_form and drake runs) or
    the hifi plant at the run's plant step, each with the plant's parameters (`pulley_verify.plant.plant_params`)."""
    from pulley_verify.multibody.drake_plant import DrakePlant, HifiPlant

    physical = plant_params(params, scenario)
    if scenario.plant.model == "drake-hifi":
        return HifiPlant(physical, dt, scenario.plant.step)
    return DrakePlant(physical, dt, scenario.plant.step)


def model_plant(params: PhysicalParams, dynamics: str, dt: float, step: float):
    """A plant of the MPC's model with the model's parameters: Drake's continuous plant of the paper's model, or the
    exact rotor model by RK4 at ``step`` ("exact", checked against Drake's rotor body by `check-model`)."""
    if dynamics == "paper":
        from pulley_verify.multibody.drake_plant import DrakePlant

        return DrakePlant(params, dt, step)
    from pulley_verify.plant import ClosedFormPlant

    plant = ClosedFormPlant(params, dt, step, dynamics=dynamics)
    plant.name = f"closed_form ({dynamics} model)"
    return plant


def verify_run(directory: str | Path, *, params: PhysicalParams | None = None, subsamples: int = SUBSAMPLES,
               defect_tolerance: float = STEP_DEFECT_TOLERANCE, max_distance: float = MAX_DISTANCE,
               progress: bool = False, model: str | None = None) -> VerificationReport:
    """The verification report of a run directory (docs/verification.md, keys in docs/outputs.md); ``passed`` is
    False when a check fails.

    ``model``: the MPC model the mismatch replay uses (default: the run's ``[model] dynamics``).
    Raises `ConfigError` for a directory that is not a readable run.
    """
    start = time.perf_counter()
    run = load_run(directory, params)
    traj, scenario = run.trajectory, run.scenario
    dynamics = model or scenario.model.dynamics
    physical = plant_params(run.params, scenario)
    latency_steps = check_input_latency(scenario.measurement.input_latency, run.dt, scenario.plant.step,
                                        run.directory / "scenario.toml")
    u_before = traj.u_before if traj.u_before is not None else traj.u[0]
    tension_model = PLANT_DYNAMICS.get(scenario.plant.model, "paper")
    clock = time.perf_counter()
    indices = sample_indices(len(traj.t) - 1, run.substeps, subsamples)
    collisions = check_collisions(traj.t_fine, traj.x_fine, indices, scenario, run.params,
                                  max_distance=max_distance, progress=progress)
    collisions_s = time.perf_counter() - clock
    clock = time.perf_counter()
    mismatch = None
    if scenario.plant.lock_pulley:  # Drake's plant has no locked pulley: no replay
        replay = ReplaySummary(max_step_defect=None, step_defect_tolerance=defect_tolerance, step_consistent=None,
                               replay_skipped=REPLAY_SKIPPED_LOCKED)
    else:
        options = dict(tolerance=defect_tolerance, progress=progress, latency_steps=latency_steps, u_before=u_before)
        replay = replay_defects(traj.t, traj.x, traj.u, physical, plant=plant_that_flew(run.params, scenario, run.dt),
                                **options).summary()
        against_model = replay_defects(traj.t, traj.x, traj.u, run.params,
                                       plant=model_plant(run.params, dynamics, run.dt, scenario.plant.step),
                                       **options).summary()
        mismatch = ModelMismatch(model=dynamics, replay_plant=against_model.replay_plant,
                                 max_step_defect=against_model.max_step_defect,
                                 median_step_defect=against_model.median_step_defect,
                                 step_defect_per_block=against_model.step_defect_per_block,
                                 plant_failures=against_model.plant_failures)
    replay_s = time.perf_counter() - clock
    clock = time.perf_counter()
    tension = flight_tension(traj.t, traj.x, traj.u, traj.t_fine, traj.x_fine, u_before, run.params,
                             scenario).summary()
    tension_s = time.perf_counter() - clock
    failures = []
    if not collisions.collision_free:
        failures.append("collision")
    if replay.plant_failures:
        failures.append("step replay failed")
    if replay.max_step_defect is not None and replay.max_step_defect > replay.step_defect_tolerance:
        failures.append("step defect over tolerance")
    if not tension.taut:
        failures.append("slack cable")
    summary = run.summary
    judged_on = JudgedOn(plant=scenario.plant.model, load_mass_factor=scenario.plant.load_mass_factor,
                         pulley_inertia_factor=scenario.plant.pulley_inertia_factor,
                         input_latency_s=scenario.measurement.input_latency, tension_model=tension_model,
                         m_L=physical.m_L, I_p=physical.I_p)
    return VerificationReport(
        run=portable_path(run.directory), scenario=summary.scenario if summary else scenario.name,
        plant=summary.plant if summary and summary.plant else {"name": scenario.plant.model},
        status=traj.status, duration_s=float(traj.t[-1] - traj.t[0]), steps=len(traj.u), subsamples=subsamples,
        passed=not failures, failures=tuple(failures), collisions=collisions.summary(), replay=replay,
        tension=tension, timing_s=VerificationTiming(collisions=collisions_s, replay=replay_s, tension=tension_s,
                                                     total=time.perf_counter() - start),
        judged_on=judged_on, model_mismatch=mismatch)
