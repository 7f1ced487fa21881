"""Closed loops on other plants (`plan --plant drake | drake-hifi`, parametric mismatch), measured against the
closed-form-plant run of the same scenario."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pulley_verify.mpc import plan
from pulley_verify.ocp.solver import DEFAULT_SOLVER
from pulley_verify.params import PhysicalParams
from pulley_verify.run_record import RunSummary, Trajectory, write_summary
from pulley_verify.scenario import CLOSED_FORM, Scenario
from pulley_verify.verify.divergence import divergence


def is_reference(scenario: Scenario) -> bool:
    """Whether ``scenario`` flies the closed-form plant with the model's own parameters."""
    p = scenario.plant
    return p.model == CLOSED_FORM and p.load_mass_factor == 1.0 and p.pulley_inertia_factor == 1.0


def plan_with_reference(scenario: Scenario, out: str | Path | None, params: PhysicalParams, *,
                        solver: str = DEFAULT_SOLVER,
                        progress: bool = False, reference: bool = True) -> tuple[Trajectory, RunSummary]:
    """`plan` on the scenario's plant; unless it is the closed-form plant with the model's parameters (or
    ``reference`` is False) also the closed-form run, and their `divergence` in the summary
    (``divergence_from_closed_form``, also written to out/summary.json)."""
    traj, summary = plan(scenario, out, params, solver=solver, progress=progress)
    if reference and not is_reference(scenario):
        base = scenario.replace(plant=dataclasses.replace(scenario.plant, model=CLOSED_FORM, load_mass_factor=1.0,
                                                          pulley_inertia_factor=1.0))
        ref, ref_summary = plan(base, None, params, solver=solver, progress=progress)
        gap = dataclasses.replace(divergence(traj.t, traj.x, ref.t, ref.x),
                                  reference_min_clearance_m=ref_summary.min_clearance_m,
                                  reference_final_error_m=ref_summary.final_error_m)
        summary = dataclasses.replace(summary, divergence_from_closed_form=gap)
        if out is not None:
            write_summary(Path(out), summary)
    return traj, summary
