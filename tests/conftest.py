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


def _random_state(rng):
    """A state near a hanging pose with every component perturbed (p a unit vector, L > 0.15 m)."""
    import numpy as np

    from pulley_verify import state as S

    x = S.hanging_state(rng.uniform([-1, -1, 0.5], [7, 1, 2]), rng.uniform(0.2, 1.4))
    x += 0.3 * rng.standard_normal(S.NX)
    x[S.P] /= np.linalg.norm(x[S.P])
    x[S.L] = abs(x[S.L]) + 0.15
    return x


@pytest.fixture(scope="session")
def random_state():
    """``random_state(rng)``: a seeded random state (20,) for the twin tests."""
    return _random_state


def _row_margin() -> float:
    """The rows' default margin (m), `[constraints] margin` of ocp/defaults.toml."""
    from pulley_verify.resources import data_dir
    from pulley_verify.scenario import load_scenario

    return load_scenario(data_dir("ocp") / "fig4a.toml").constraints.margin


def _cover_tolerance() -> float:
    """m: the most Drake's capsule cover of the rotor disc exceeds the disc by (proven when the cover is built)."""
    from pulley_verify.multibody.scene import QUADROTOR_TOLERANCE

    return QUADROTOR_TOLERANCE


#: m: what the clearance may lose between the rows' samples (nodes and interval midpoints, dt/2 apart): ten times
#: the largest loss measured at the 1 ms samples, 0.05 mm (docs/obstacles.md, "Margins and where they come from").
BETWEEN_ROW_SAMPLES = 5e-4


def clearance_margin() -> float:
    """Clearance (m) every body must keep from every plate in Drake's signed distance, at every posed sample, in a
    flight without measurement noise whose rows are met: the rows keep the exact geometry `[constraints] margin`
    (1 cm) from each plate at their samples; Drake's rotor disc (a capsule cover) reads at most
    `multibody.scene.QUADROTOR_TOLERANCE` (5 mm, measured up to 4.3 mm) less than the disc, and the clearance loses at
    most `BETWEEN_ROW_SAMPLES` between the samples: 1 cm - 5 mm - 0.5 mm = 4.5 mm. Derived from the design, not
    fitted to a run."""
    return _row_margin() - _cover_tolerance() - BETWEEN_ROW_SAMPLES


@pytest.fixture(scope="session")
def drake_clearance():
    """``drake_clearance(traj, scenario, params)``: the smallest signed distance (m) of any body to any plate in
    Drake's geometry (`pulley_verify.verify.collisions.check_collisions`, as `verify` samples and refines it) along
    a `Trajectory`'s fine samples, and the per-body minima (None without tunnels); ``drake_clearance.margin`` is the
    clearance (m) a passed flight without measurement noise keeps (`clearance_margin`). Tests judge collisions with
    this, never with `pulley_verify.geometry.clearances`, whose sampled rotor disc can read about 1 cm too large."""
    from pulley_verify.verify.collisions import SUBSAMPLES, check_collisions, sample_indices

    def judge(traj, scenario, params) -> tuple[float | None, dict]:
        substeps = round(scenario.horizon.dt / scenario.plant.step)
        indices = sample_indices(len(traj.t) - 1, substeps, SUBSAMPLES)
        report = check_collisions(traj.t_fine, traj.x_fine, indices, scenario, params)
        return report.min_clearance, report.min_per_body()

    judge.margin = clearance_margin()
    return judge
