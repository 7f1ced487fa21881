"""Closed loops with obstacles as constraints, judged by `verify` (Drake geometry, step replay, tension at every
1 ms sample): tunnels approached against +x and along y are passed through; a tunnel whose gap is below the
system's smallest vertical extent is not entered: the vehicle stops clear of it and `plan` says "blocked" (exit 1);
rows that cannot be met block their tunnel during the run, tried once more from rest at the stop point. (Two
tunnels at different heights and a moving tunnel: `test_closed_loop.py`, ``two_tunnels`` and ``moving_tunnel``.)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.geometry import smallest_vertical_extent
from pulley_verify.mpc import at_rest_at_stop_point, block_if_stop_is_clear, plan, retry_passage_from_rest
from pulley_verify.ocp.solver import RtiSolver
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario
from pulley_verify.verify import verify_run
from pulley_verify.verify.tunnels import tunnel_passages

TESTS = Path(__file__).resolve().parent / "scenarios"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["reverse_tunnel", "tunnel_along_y"])
def test_a_tunnel_from_another_side_is_passed_through(params, tmp_path, name):
    scenario = load_scenario(TESTS / f"{name}.toml")
    traj, summary = plan(scenario, tmp_path, params)
    report = verify_run(tmp_path, params=params)
    assert report.passed, report.failures
    assert summary.reached and summary.taut and summary.status == "completed"
    # through, not around or over: the product's own judgement
    passages = tunnel_passages(traj.t_fine, traj.x_fine, scenario.tunnels)
    assert all(p.through for p in passages), passages


@pytest.mark.slow
def test_a_gap_below_the_systems_extent_is_blocked_a_safe_stop(params, tmp_path):
    path = TESTS / "blocked_tunnel.toml"
    scenario = load_scenario(path)
    extent = smallest_vertical_extent(params, scenario.bounds)
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "plan", str(path), "--out", str(out), "--quiet"],
                            capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 1, result.stderr  # the goal was not reached, though nothing collided
    margin = scenario.constraints.margin
    expected = f"blocked: tunnel 0 gap 0.25 m below the system's {extent:.3g} m extent plus 2 x {margin:.3g} m margin"
    assert expected in result.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == expected and not summary["reached"] and summary["taut"]
    report = verify_run(out, params=params)
    assert report.passed and report.collisions.collision_free, report.failures
    # stopped in front: every body stays on the start's side of the plates, the load near the stop point
    tunnel = scenario.tunnels[0]
    data = np.load(out / "trajectory.npz")
    quad = S.quadrotor_position(data["x_fine"])
    radius = params.geometry.quadrotor_radius
    assert np.all(quad[:, 0] + radius < tunnel.x[0]) and np.all(data["x_fine"][:, 0] < tunnel.x[0])
    stop_x = tunnel.x[0] - radius - 2 * scenario.constraints.stop_distance
    assert abs(data["x"][-1, 0] - stop_x) < scenario.solver.goal_tolerance


@pytest.mark.slow
def test_rows_that_cannot_be_met_block_the_tunnel_during_the_run(params, tmp_path):
    """Two overlapping tunnels leave 0.15 m, though each gap alone is wide enough: the slacks persist at the
    entrance, the tunnel is blocked during the run, and the vehicle stops clear of the plates."""
    scenario = load_scenario(TESTS / "overlapping_tunnels.toml")
    traj, summary = plan(scenario, tmp_path, params)
    assert summary.status.startswith("blocked: tunnel ") and "constraints not met" in summary.status
    assert not summary.reached and summary.taut
    report = verify_run(tmp_path, params=params)
    assert report.passed and report.collisions.min_clearance_m > 0.05, report.failures
    assert np.all(traj.x_fine[:, 0] < scenario.tunnels[0].x[0])  # the load never went under a plate


@pytest.mark.slow
def test_a_tunnel_is_blocked_during_the_run_only_when_the_stop_in_front_is_clear(params):
    """Inside a tunnel (or too fast to stop short of it) the keep-out half-space cannot be met: the stop plan misses
    its rows, so the block is undone and the tunnel stays a passage. At rest in front of it the stop is clear, and
    the tunnel is blocked."""
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml")
    tunnel = scenario.tunnels[0]
    mpc = RtiSolver(params, scenario)
    inside = S.hanging_state(np.array([0.5 * sum(tunnel.x), 0.0, tunnel.z[0] + 0.15]), 0.17)
    inside[S.V_L] = (2.0, 0.0, 0.0)
    mpc.replan(inside, 1.0)
    plan_before = mpc.iterate.xs.copy()
    said = block_if_stop_is_clear(mpc, scenario, params, 0, inside, 1.0, scenario.constraints.stuck_steps)
    assert said.startswith("kept as a passage") and not mpc.ocp.passages[0].blocked, said
    assert not mpc.ocp.blocked
    np.testing.assert_array_equal(mpc.iterate.xs, plan_before)  # the previous plan flies on
    in_front = S.hanging_state(np.array([tunnel.x[0] - 1.5, 0.0, 1.0]), 1.0)
    mpc.replan(in_front, 1.0)
    said = block_if_stop_is_clear(mpc, scenario, params, 0, in_front, 1.0, scenario.constraints.stuck_steps)
    assert said.startswith("blocked: constraints not met") and mpc.ocp.passages[0].blocked, said


@pytest.mark.slow
@pytest.mark.parametrize("name, passable", [("fig4a", True), ("overlapping_tunnels", False)])
def test_a_tunnel_blocked_during_the_run_is_tried_again_from_rest(params, name, passable):
    """A block during the run can come from the approach, not the geometry (too fast to change height before the
    tunnel): at rest at its stop point the tunnel is tried once more, and is a passage again when the plan converged
    from rest meets its rows (fig4a's 0.6 m gap); where it cannot (two overlapping tunnels leaving 0.15 m), the block
    stays."""
    path = data_dir("ocp") / "fig4a.toml" if name == "fig4a" else TESTS / f"{name}.toml"
    scenario = load_scenario(path)
    mpc = RtiSolver(params, scenario)
    passage = mpc.ocp.passages
    mpc.ocp.block(0, scenario.start_load_position, 0.0, "constraints not met (a test)")
    stop = S.hanging_state(mpc.ocp.goal_position, scenario.goal_cable_length)
    assert at_rest_at_stop_point(mpc, scenario, stop)
    moving = stop.copy()
    moving[S.V_L] = (0.5, 0.0, 0.0)
    assert not at_rest_at_stop_point(mpc, scenario, moving)
    said = retry_passage_from_rest(mpc, scenario, passage, stop, 1.0)
    if passable:
        assert said.endswith("a passage again (the plan from rest meets its rows)"), said
        assert not mpc.ocp.blocked and mpc.ocp.passages == passage
    else:
        assert "still blocked" in said and mpc.ocp.passages[0].blocked, said
        assert mpc.ocp.blocked[0].why == "constraints not met (a test)"


@pytest.mark.slow
def test_strict_mode_is_the_papers_cost_and_still_collides(params):
    """`mode = "strict"` (the paper's (12), no rows, the hover start) reproduces the paper's failure: the cable
    passes through a plate."""
    import dataclasses

    from pulley_verify.resources import data_dir

    base = load_scenario(data_dir("ocp") / "fig4a.toml")
    strict = base.replace(cost=dataclasses.replace(base.cost, mode="strict"), duration=5.0)
    _, summary = plan(strict, None, params)
    assert summary.min_clearance_m < -0.01 and not summary.collision_free
