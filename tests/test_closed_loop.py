"""Closed-loop MPC: every paper scenario and our own tunnels passed with one set of default weights, judged by
`verify` (Drake geometry, step replay, tension at every 1 ms sample) and `through_tunnels` on the plant's fine
trajectory; the locked pulley fails; `plan` writes a self-describing run directory."""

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
from pulley_verify.run_record import Trajectory, VerificationReport
from pulley_verify.scenario import load_scenario, paper_scenarios
from pulley_verify.verify import verify_run
from pulley_verify.verify.tunnels import tunnel_passages

TESTS = Path(__file__).resolve().parent / "scenarios"
#: Cable tension (N) the closed loop keeps at every 1 ms sample ([constraints] min_tension = 2 N is a soft row).
MIN_TENSION = 0.5
#: Flights the planner fails by `verify` and `through_tunnels`; strict: when the planner passes one, the mark must go.
#: (Round 1's offset_tunnel and two_tunnels failures are gone with the obstacle rows: docs/obstacles.md.)
KNOWN_FAILURES: dict[str, str] = {}
CASES = [pytest.param(path, id=path.stem, marks=[pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[path.stem])]
                      if path.stem in KNOWN_FAILURES else [])
         for path in [*paper_scenarios(), TESTS / "offset_tunnel.toml", TESTS / "two_tunnels.toml",
                      TESTS / "free_flight.toml", TESTS / "moving_tunnel.toml"]]


def judge(run_dir: Path, traj: Trajectory, scenario, margin: float) -> VerificationReport:
    """`verify`'s report of a planned run directory, asserted passed: no collision in Drake's geometry with
    ``margin`` (m) to spare, steps consistent with Drake's replay, tension above `MIN_TENSION` at every 1 ms
    sample; and every tunnel passed through between its plates (`through_tunnels`)."""
    report = verify_run(run_dir)
    assert report.passed, report.failures
    if scenario.tunnels:
        assert report.collisions.min_clearance_m > margin, report.collisions.min_clearance_per_body_m
        passages = tunnel_passages(traj.t_fine, traj.x_fine, scenario.tunnels)
        assert all(p.through for p in passages), passages
    assert report.tension.min_tension_N > MIN_TENSION, report.tension.min_tension_N
    return report


@pytest.mark.slow
@pytest.mark.parametrize("path", CASES)
def test_scenario_is_passed_with_the_default_weights(params, path, tmp_path, drake_clearance):
    scenario = load_scenario(path)
    traj, summary = plan(scenario, tmp_path / "run", params)
    assert summary.status == "completed" and summary.faults == 0
    assert summary.reached, summary.final_error_m
    judge(tmp_path / "run", traj, scenario, drake_clearance.margin)
    assert summary.inputs_within_bounds
    low, high = scenario.bounds.cable_length
    assert low - 1e-3 <= traj.x_fine[:, S.L].min() and traj.x_fine[:, S.L].max() <= high + 1e-3


@pytest.mark.slow
def test_the_lowest_gap_is_passed_with_its_goal_further_out(params, tmp_path, drake_clearance):
    """The result does not depend on where the goal is (issue 12): fig4d, the lowest gap the method passes, with its
    goal moved from x = 6 m to 9 m and 15 s, reached through its tunnel between the plates, judged by `verify`.
    (The other six paper scenarios at 9 m are measured in docs/obstacles.md; one run keeps the suite's time.)"""
    base = load_scenario(data_dir("ocp") / "fig4d.toml")
    goal = base.goal_load_position.copy()
    goal[0] = 9.0
    scenario = base.replace(goal_load_position=goal, duration=15.0)
    traj, summary = plan(scenario, tmp_path / "run", params)
    assert summary.status == "completed" and summary.reached and summary.taut, summary.final_error_m
    judge(tmp_path / "run", traj, scenario, drake_clearance.margin)


@pytest.mark.slow
def test_locked_pulley_cannot_pass_the_lowest_tunnel(params, tmp_path):
    """With the cable length locked the vehicle cannot pass through fig4d's gap (the lowest): a flight whose load
    enters the space between the plates does not pass `verify`. The plates are finite (1 m wide), so the MPC may also
    stop in front of them or fly around them (it did, and once reached the goal that way: the outcome moves with the
    fallback backend's QP solutions in front of the tunnel)."""
    scenario = load_scenario(data_dir("ocp") / "fig4d.toml")
    locked = scenario.replace(plant=scenario.plant.__class__(model="closed_form", step=scenario.plant.step,
                                                               lock_pulley=True))
    traj, _summary = plan(locked, tmp_path / "locked", params)
    assert np.ptp(traj.x_fine[:, S.L]) < 1e-9  # the cable length never changed
    (tunnel,) = scenario.tunnels
    load = traj.x_fine[:, S.X_L]
    in_gap = np.all([(load[:, axis] > low) & (load[:, axis] < high)
                     for axis, (low, high) in enumerate((tunnel.x, tunnel.y, tunnel.z))], axis=0)
    assert not (in_gap.any() and verify_run(tmp_path / "locked").passed)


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
