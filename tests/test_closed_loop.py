"""Closed-loop MPC: every paper scenario and our own tunnels passed with one set of default weights, judged by the
geometry of the plant's fine trajectory; the locked pulley fails; `plan` writes a self-describing run directory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.io import read_npz
from pulley_verify.mpc import plan
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario, paper_scenarios
from pulley_verify.verify.tension import tension_along

TESTS = Path(__file__).resolve().parent / "scenarios"
#: Clearance (m) every body must keep from every plate, at every 1 ms plant sample.
CLEARANCE_MARGIN = 0.005
#: Cable tension (N) the closed loop keeps at every 1 ms sample ([cost] min_tension = 2 N is a soft target).
MIN_TENSION = 0.5
CASES = [*paper_scenarios(), TESTS / "offset_tunnel.toml", TESTS / "two_tunnels.toml", TESTS / "free_flight.toml",
         TESTS / "moving_tunnel.toml"]


@pytest.mark.slow
@pytest.mark.parametrize("path", CASES, ids=lambda p: p.stem)
def test_scenario_is_passed_with_the_default_weights(params, path):
    scenario = load_scenario(path)
    traj, summary = plan(scenario, None, params)
    assert summary.status == "completed" and summary.faults == 0
    assert summary.reached, summary.final_error_m
    if scenario.tunnels:
        assert summary.min_clearance_m > CLEARANCE_MARGIN, summary.min_clearance_per_body_m
        if path.parent == data_dir("ocp"):  # the paper's centred tunnels: through, not around, so the pulley works
            assert summary.cable_length_range_m[0] < scenario.tunnels[0].gap
    assert summary.inputs_within_bounds
    low, high = scenario.bounds.cable_length
    assert low - 1e-3 <= traj.x_fine[:, S.L].min() and traj.x_fine[:, S.L].max() <= high + 1e-3
    # the cable stays taut (the model's assumption) at every fine sample, with margin
    substeps = round(scenario.horizon.dt / scenario.plant.step)
    tension = tension_along(traj.t, traj.x, traj.u, traj.t_fine, traj.x_fine, substeps, params).tension
    assert tension.min() > MIN_TENSION, tension.min()


@pytest.mark.slow
def test_locked_pulley_cannot_pass_the_lowest_tunnel(params):
    scenario = load_scenario(data_dir("ocp") / "fig4d.toml")
    locked = scenario.replace(plant=scenario.plant.__class__(model="closed_form", step=scenario.plant.step,
                                                               lock_pulley=True))
    traj, summary = plan(locked, None, params)
    assert np.ptp(traj.x_fine[:, S.L]) < 1e-9  # the cable length never changed
    assert not (summary.reached and summary.collision_free)


@pytest.mark.slow
def test_plan_cli_writes_a_self_describing_run(tmp_path):
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "plan", str(data_dir("ocp") / "fig4a.toml"),
                             "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stderr
    data = read_npz(out / "trajectory.npz")
    steps = len(data["u"])
    assert data["t"].shape == (steps + 1,) and data["x"].shape == (steps + 1, S.NX) and data["u"].shape == (steps, 5)
    assert data["solve_time"].shape == (steps,) and np.all(data["solve_time"] > 0)
    assert data["qp_iterations"].min() > 0 and data["qp_solved"].all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reached"] and summary["collision_free"] and summary["solve_time_ms"]["max"] > 0
    copy = load_scenario(out / "scenario.toml")
    assert copy.to_dict() == load_scenario(data_dir("ocp") / "fig4a.toml").to_dict()
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "plan", str(tmp_path / "missing.toml"),
                             "--out", str(tmp_path / "bad")], capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 2 and "file not found" in result.stderr and not (tmp_path / "bad").exists()
