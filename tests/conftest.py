"""Shared fixtures: the default parameters and the three model implementations, built once per session."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


def require_tool(found, what: str, how: str):
    """``found`` when a tool is there; else skip, except under CI (``CI`` set, as .ci/run does), where the tool is
    provided and its absence is a failure, never a silent skip."""
    if found:
        return found
    if os.environ.get("CI"):
        pytest.fail(f"CI must provide {what} ({how})")
    pytest.skip(f"{what} is not installed on this machine ({how})")


@pytest.fixture(scope="session")
def tool_required():
    """`require_tool`, for a test that finds its tool itself."""
    return require_tool


@pytest.fixture(scope="session")
def c_compiler():
    """The C compiler codegen uses; the compiled-code tests fail without it under CI."""
    from pulley_verify import codegen

    return require_tool(codegen.find_compiler(), "a C compiler", "$CC, cc or gcc on PATH")


@pytest.fixture(scope="session")
def params():
    from pulley_verify.params import load_params

    return load_params()


@pytest.fixture(scope="session")
def closed_form(params):
    from pulley_verify.dynamics import ClosedFormModel

    return ClosedFormModel(params)


@pytest.fixture(scope="session")
def drake_model(params):
    from pulley_verify.multibody import DrakeModel

    return DrakeModel(params)


@pytest.fixture(scope="session")
def pinocchio_model(params):
    from pulley_verify.multibody import PinocchioModel

    return PinocchioModel(params)


#: Clearance (m) every body must keep from every plate in Drake's signed distance, at every posed sample.
CLEARANCE_MARGIN = 0.005


@pytest.fixture(scope="session")
def drake_clearance():
    """``drake_clearance(traj, scenario, params)``: the smallest signed distance (m) of any body to any plate in
    Drake's geometry (`pulley_verify.verify.collisions.check_collisions`, as `verify` samples and refines it) along
    a `Trajectory`'s fine samples, and the per-body minima (None without tunnels); ``drake_clearance.margin`` is the
    clearance (m) a passed flight keeps. Tests judge collisions with this,
    never with `pulley_verify.geometry.clearances`, whose sampled rotor disc can read about 1 cm too large."""
    from pulley_verify.verify.collisions import SUBSAMPLES, check_collisions, sample_indices

    def judge(traj, scenario, params) -> tuple[float | None, dict]:
        substeps = round(scenario.horizon.dt / scenario.plant.step)
        indices = sample_indices(len(traj.t) - 1, substeps, SUBSAMPLES)
        report = check_collisions(traj.t_fine, traj.x_fine, indices, scenario, params)
        return report.min_clearance, report.min_per_body()

    judge.margin = CLEARANCE_MARGIN
    return judge
