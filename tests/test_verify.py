"""`pulley-verify verify`: a planned paper run passes; explicit negative cases fail for the right reason: the run
moved 0.35 m down into the lower plate collides, its thrust scaled by 1.2 is inconsistent, a constructed
trajectory with a pushing cable is slack; bad input exits 2 with one line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.dynamics import build_tension, hover_input
from pulley_verify.io import read_npz, write_npz
from pulley_verify.mpc import plan
from pulley_verify.plant import ClosedFormPlant
from pulley_verify.resources import data_dir
from pulley_verify.run_record import Trajectory, save_run
from pulley_verify.scenario import load_scenario
from pulley_verify.verify.consistency import STEP_DEFECT_TOLERANCE
from pulley_verify.verify.run import verify_run

#: Step defect of a run flown on the closed-form plant (RK4, 1 ms): measured about 1e-10 on every paper scenario.
INTEGRATION_ERROR = 1e-8


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pulley_verify", *args], capture_output=True, text=True,
                          timeout=600, check=False)


@pytest.fixture(scope="module")
def fig4a_run(tmp_path_factory, params):
    out = tmp_path_factory.mktemp("runs") / "fig4a"
    plan(load_scenario(data_dir("ocp") / "fig4a.toml"), out, params)
    return out


def altered_copy(run, destination, change):
    """A copy of a run directory with ``change(arrays)`` applied to its trajectory.npz."""
    shutil.copytree(run, destination)
    arrays = read_npz(destination / "trajectory.npz")
    change(arrays)
    write_npz(destination / "trajectory.npz", **arrays)
    return destination


def test_paper_run_passes_every_check(fig4a_run):
    result = run_cli("verify", str(fig4a_run), "--quiet")
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((fig4a_run / "verify.json").read_text())
    assert report["passed"] and report["collision_free"] and report["taut"] and report["step_consistent"]
    assert report["max_step_defect"] < INTEGRATION_ERROR  # the replay reproduces the plant to its integration error
    assert report["min_tension_N"] > 0.0 and report["first_contact"] is None
    # Drake's clearance: load and cable exact, the rotor disc's cover at most 5 mm conservative
    analytic = report["min_clearance_analytic_per_body_m"]
    drake = report["min_clearance_per_body_m"]
    for body in ("load", "cable"):
        assert drake[body] == pytest.approx(analytic[body], abs=2e-4)
    assert analytic["quadrotor"] - report["quadrotor_tolerance_m"] - 2e-4 <= drake["quadrotor"] \
        <= analytic["quadrotor"] + 2e-4
    assert 0.0 < report["clearance_lower_bound_m"] <= report["min_clearance_m"]
    assert report["samples"] >= 6 * report["steps"]  # every recorded state and 5 fine samples between


def test_run_moved_into_the_lower_plate_collides(fig4a_run, tmp_path):
    def down(arrays):
        arrays["x"][:, 2] -= 0.35
        arrays["x_fine"][:, 2] -= 0.35

    moved = altered_copy(fig4a_run, tmp_path / "moved", down)
    result = run_cli("verify", str(moved), "--quiet")
    assert result.returncode == 1 and "COLLISION" in result.stdout
    report = json.loads((moved / "verify.json").read_text())
    assert not report["collision_free"] and report["failures"] == ["collision"]
    contact = report["first_contact"]
    assert contact["tunnel"] == 0 and contact["plate"] == "lower" and contact["distance_m"] <= 0.0
    assert report["min_clearance_m"] < -0.01
    assert report["step_consistent"]  # the dynamics do not depend on where the tunnel is


def test_run_with_thrust_scaled_is_inconsistent(fig4a_run, tmp_path):
    def stronger(arrays):
        arrays["u"][:, S.THRUST] *= 1.2

    altered = altered_copy(fig4a_run, tmp_path / "thrust", stronger)
    result = run_cli("verify", str(altered), "--quiet")
    assert result.returncode == 1 and "INCONSISTENT" in result.stdout
    report = json.loads((altered / "verify.json").read_text())
    assert report["failures"] == ["step defect over tolerance"] and not report["step_consistent"]
    # about 0.2 f / (m_Q + m_L) dt = 0.12 m/s of load velocity per interval: five orders over the tolerance
    assert report["max_step_defect"] > 1e4 * STEP_DEFECT_TOLERANCE
    assert report["inconsistent_steps"] == report["steps"]
    assert report["collision_free"]


FREE = """duration = 0.6
tunnels = []
[start]
load_position = [0.0, 0.0, 1.0]
cable_length = 1.0
[goal]
load_position = [0.0, 0.0, 1.0]
cable_length = 1.0
"""


def constructed_run(tmp_path, params, inputs):
    """A run flown open loop on the closed-form plant from hanging still under ``inputs`` (one per interval)."""
    path = tmp_path / "free.toml"
    path.write_text(FREE, encoding="utf-8")
    scenario = load_scenario(path)
    dt = scenario.horizon.dt
    plant = ClosedFormPlant(params, dt, scenario.plant.step)
    x = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    xs, fine = [x], [x[None, :]]
    for u in inputs:
        states = plant.advance(x, u)
        x = plant.renormalize(states[-1])
        xs.append(x)
        fine.append(states)
    t = dt * np.arange(len(xs))
    t_fine = np.concatenate([[0.0], *[k * dt + plant.step * np.arange(1, plant.substeps + 1)
                                      for k in range(len(inputs))]])
    recorded = Trajectory(t=t, x=np.array(xs), u=np.array(inputs), t_fine=t_fine, x_fine=np.concatenate(fine))
    return save_run(tmp_path / "run", recorded, scenario, params)


def test_pushing_cable_is_reported_slack(params, tmp_path):
    hover = hover_input(params)
    push = np.zeros(S.NU)
    push[S.TAU] = 0.05  # no thrust, the pulley unreeling: (6) then needs a cable that pushes (T < 0)
    inputs = [hover] * 4 + [push] * 2 + [hover] * 4
    run = constructed_run(tmp_path, params, inputs)
    tension = build_tension(params)
    assert float(tension(S.hanging_state([0, 0, 1], 1.0), push)) < 0.0  # the case is what it claims
    report = verify_run(run)
    assert not report.tension.taut and report.failures == ("slack cable",)
    assert report.tension.min_tension_N < 0.0 and report.replay.step_consistent and report.collisions.collision_free
    (start, end), = report.tension.slack_intervals_s
    assert start == pytest.approx(0.24, abs=1e-9) and end == pytest.approx(0.36, abs=1e-9)
    result = run_cli("verify", str(run), "--quiet")
    assert result.returncode == 1 and "SLACK" in result.stdout


def test_hover_is_taut_and_consistent(params, tmp_path):
    report = verify_run(constructed_run(tmp_path, params, [hover_input(params)] * 5))
    assert report.passed and report.tension.min_tension_N == pytest.approx(params.m_L * params.g, rel=1e-9)
    assert report.replay.max_step_defect < 1e-12 and report.collisions.min_clearance_m is None


def test_bad_input_exits_2_with_one_line(fig4a_run, tmp_path):
    result = run_cli("verify", str(tmp_path / "nothing"))
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert "nothing" in result.stderr and "Traceback" not in result.stderr

    def truncate(arrays):
        arrays["u"] = arrays["u"][:-1]

    broken = altered_copy(fig4a_run, tmp_path / "broken", truncate)
    result = run_cli("verify", str(broken))
    assert result.returncode == 2 and "trajectory.npz: u = " in result.stderr and "Traceback" not in result.stderr
    (broken / "scenario.toml").write_text("duration = -1\n", encoding="utf-8")
    (broken / "trajectory.npz").unlink()
    shutil.copy(fig4a_run / "trajectory.npz", broken / "trajectory.npz")
    result = run_cli("verify", str(broken))
    assert result.returncode == 2 and "scenario.toml" in result.stderr and "duration" in result.stderr
    result = run_cli("verify", str(fig4a_run), "--subsamples", "2")
    assert result.returncode == 2 and "--subsamples = 2" in result.stderr


def test_an_interval_drake_cannot_integrate_fails_the_replay_with_a_verdict(params):
    """Two recorded intervals of a failed flight (a 4.2 kg vehicle's cable swung past the body's -x axis, the Drake
    cable joint's singularity): the first replays, the second the plant cannot integrate. The replay counts it,
    keeps the plant's message, goes on, and is not consistent; the error control stops at MINIMUM_STEP instead of
    shrinking its step to Drake's 1e-14 s (minutes for one interval)."""
    import dataclasses

    from pulley_verify.multibody.drake_plant import MINIMUM_STEP, DrakePlant
    from pulley_verify.verify.consistency import replay_defects

    recorded = read_npz(Path(__file__).resolve().parent / "data" / "singular_cable_interval.npz")
    vehicle = dataclasses.replace(params, m_Q=3.0, I_Q=2.0 * params.I_Q, m_L=1.2)
    plant = DrakePlant(vehicle, 0.06, 0.001)
    assert plant.simulator.get_integrator().get_requested_minimum_step_size() == MINIMUM_STEP
    report = replay_defects(recorded["t"], recorded["x"], recorded["u"], vehicle, plant=plant)
    assert report.failed.tolist() == [False, True] and report.plant_failures == 1
    assert np.isfinite(report.defects[0]) and np.isnan(report.defects[1])
    assert not report.consistent
    summary = report.summary()
    assert summary.step_consistent is False and summary.plant_failures == 1 and summary.inconsistent_steps >= 1
    assert summary.first_plant_failure.startswith("interval at t = 0.060 s: the drake plant failed at")
    assert summary.max_step_defect == report.defects[0] and summary.worst_step.k == 0


def test_plans_tension_is_verifys_on_a_mismatched_plant(params, tmp_path):
    """A plant load 1.5x the model's: `plan`'s summary reports the tension the plant had (its load mass), the same
    number `verify` judges (with the model's load mass it read 3.03 N against verify's 3.12 N on the 10 s flight)."""
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").with_plant(load_mass_factor=1.5).replace(duration=2.0)
    _, summary = plan(scenario, tmp_path / "heavy", params)
    report = verify_run(tmp_path / "heavy")
    assert summary.min_tension_N == report.tension.min_tension_N and summary.taut == report.tension.taut
