"""Reliability: every bad input is exit 2 with one line and nothing written; solver faults never crash a run;
Ctrl-C keeps what was done; a moving tunnel is flown by the same built solver."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pulley_verify import obstacles as ob
from pulley_verify import state as S
from pulley_verify.cli import main
from pulley_verify.errors import ConfigError
from pulley_verify.mpc import run_mpc, summarize
from pulley_verify.ocp.solver import FullSqpSolver, RtiSolver
from pulley_verify.params import default_params_path
from pulley_verify.resources import data_dir
from pulley_verify.run_record import Trajectory
from pulley_verify.scenario import load_scenario

TESTS = Path(__file__).resolve().parent / "scenarios"
FIG4A = (data_dir("ocp") / "fig4a.toml").read_text(encoding="utf-8")
PARAMS = default_params_path().read_text(encoding="utf-8")


def _edit(text: str, old: str, new: str) -> str:
    if old not in text:
        raise ValueError(f"test set-up: {old!r} not in the file")
    return text.replace(old, new, 1)


# (name, scenario text or bytes, fragment of the one-line message)
SCENARIO_CASES = [
    ("not UTF-8", FIG4A.encode("utf-8") + b"\n# caf\xe9\n", "not UTF-8"),
    ("not TOML", _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[start\n"), "line 3"),
    ("unknown key", _edit(FIG4A, "duration = 10.0", "duraton = 10.0"), "did you mean 'duration'"),
    ("wrong type", _edit(FIG4A, "duration = 10.0", 'duration = "ten"'), "duration = 'ten': expected a number"),
    ("vector length", _edit(FIG4A, "load_position = [0.0, 0.0, 1.0]", "load_position = [0.0, 1.0]"),
     "start.load_position = [0.0, 1.0]"),
    ("NaN", _edit(FIG4A, "y = [-0.5, 0.5]", "y = [-0.5, nan]"), "tunnels[0].y"),
    ("infinity", _edit(FIG4A, "cable_length = 1.0", "cable_length = inf"), "start.cable_length = inf"),
    ("zero duration", _edit(FIG4A, "duration = 10.0", "duration = 0.0"), "duration = 0.0: must be > 0"),
    ("negative dt", _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[horizon]\ndt = -0.06"), "horizon.dt = -0.06"),
    ("zero horizon", _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[horizon]\nN = 0"), "horizon.N = 0"),
    ("zero plant step", _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[plant]\nstep = 0.0"), "plant.step = 0.0"),
    ("plant step not dividing dt", _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[plant]\nstep = 0.007"),
     r"plant.step = 0.007: must divide horizon.dt = 0.06 into whole steps"),
    ("duration under one MPC step", _edit(FIG4A, "duration = 10.0", "duration = 0.03"),
     r"duration = 0.03: must be at least one MPC step: horizon.dt = 0.06 s"),
    ("zero cable", _edit(FIG4A, "cable_length = 1.0", "cable_length = 0.0"), "start.cable_length = 0.0"),
    ("inverted x", _edit(FIG4A, "x = [2.0, 4.0]", "x = [4.0, 2.0]"), "tunnels[0].x = [4.0, 2.0]"),
    ("inverted y", _edit(FIG4A, "y = [-0.5, 0.5]", "y = [0.5, -0.5]"), "tunnels[0].y = [0.5, -0.5]"),
    ("inverted plates", _edit(FIG4A, "z = [1.2, 1.8]", "z = [1.8, 1.2]"), "tunnels[0].z = [1.8, 1.2]"),
    ("inverted cable bounds",
     _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[bounds]\ncable_length = [1.5, 0.15]"),
     "bounds.cable_length = [1.5, 0.15]"),
    ("start cable outside bounds", _edit(FIG4A, "cable_length = 1.0", "cable_length = 1.7"),
     "start.cable_length = 1.7: outside the cable-length bounds"),
    ("goal cable outside bounds", _edit(FIG4A, "[0.0, 0.0, 1.0]\ncable_length = 1.0\n[goal]\nload_position = "
                                         "[6.0, 0.0, 1.0]\ncable_length = 1.0", "[0.0, 0.0, 1.0]\ncable_length = 1.0"
                                         "\n[goal]\nload_position = [6.0, 0.0, 1.0]\ncable_length = 0.1"),
     "goal.cable_length = 0.1: outside the cable-length bounds"),
    ("start in a plate", _edit(FIG4A, "load_position = [0.0, 0.0, 1.0]", "load_position = [3.0, 0.0, 1.0]"),
     "start.load_position = [3.0, 0.0, 1.0]: the system hanging there"),
    ("zero footprint edge",
     _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[constraints]\nfootprint_edge = 0.0"),
     "constraints.footprint_edge = 0.0: must be > 0"),
    ("negative noise", _edit(FIG4A, "duration = 10.0", "duration = 10.0\n[measurement]\nangle_noise = -0.01"),
     "measurement.angle_noise = -0.01"),
    ("goal in a plate", _edit(FIG4A, "load_position = [6.0, 0.0, 1.0]", "load_position = [3.0, 0.2, 1.25]"),
     "goal.load_position = [3.0, 0.2, 1.25]: the system hanging there"),
]

PARAMS_CASES = [
    ("negative mass", _edit(PARAMS, "mass = 0.5 ", "mass = -0.5 "), "load.mass = -0.5"),
    ("inertia violates the triangle inequality",
     _edit(PARAMS, "[0.0, 0.0, 0.0226]]", "[0.0, 0.0, 0.05]]"),
     "triangle inequality"),
    ("NaN radius", _edit(PARAMS, "radius = 0.02", "radius = nan"), "must be finite"),
]


def _plan_exits_2_with_one_line(capsys, tmp_path, args, fragment):
    out = tmp_path / "run"
    code = main(["plan", *args, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and fragment in err, err
    assert "Traceback" not in err
    assert not out.exists() or not any(out.iterdir()), "bad input must not write to the output directory"
    return err


@pytest.mark.parametrize(("name", "content", "fragment"), SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_bad_scenario_is_exit_2_one_line_nothing_written(capsys, tmp_path, name, content, fragment):
    path = tmp_path / "case.toml"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    err = _plan_exits_2_with_one_line(capsys, tmp_path, [str(path)], fragment)
    assert str(path) in err


@pytest.mark.parametrize(("name", "content", "fragment"), PARAMS_CASES, ids=[c[0] for c in PARAMS_CASES])
def test_bad_parameter_file_is_exit_2_one_line_nothing_written(capsys, tmp_path, name, content, fragment):
    path = tmp_path / "params.toml"
    path.write_text(content, encoding="utf-8")
    err = _plan_exits_2_with_one_line(capsys, tmp_path, [str(data_dir("ocp") / "fig4a.toml"), "--params", str(path)],
                                      fragment)
    assert str(path) in err


def test_missing_files_are_exit_2(capsys, tmp_path):
    _plan_exits_2_with_one_line(capsys, tmp_path, [str(tmp_path / "nope.toml")], "file not found")
    _plan_exits_2_with_one_line(capsys, tmp_path, [str(data_dir("ocp") / "fig4a.toml"), "--params",
                                                   str(tmp_path / "nope.toml")], "file not found")


def test_the_library_raises_a_value_error_carrying_file_key_and_value(tmp_path):
    path = tmp_path / "case.toml"
    path.write_text(_edit(FIG4A, "z = [1.2, 1.8]", "z = [1.8, 1.2]"), encoding="utf-8")
    with pytest.raises(ValueError) as info:
        load_scenario(path)
    assert isinstance(info.value, ConfigError)
    assert info.value.file == str(path) and info.value.key == "tunnels[0].z" and info.value.value == [1.8, 1.2]


def test_a_process_with_bad_input_prints_one_line_and_no_traceback(tmp_path):
    path = tmp_path / "case.toml"
    path.write_text(_edit(FIG4A, "duration = 10.0", "duration = -3.0"), encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "plan", str(path), "--out", str(tmp_path / "r")],
                            capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "duration = -3.0" in result.stderr
    assert not (tmp_path / "r").exists()


# --- solver faults ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_fig4a():
    return load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=20, dt=0.12).replace(duration=3.0)


def test_consecutive_real_qp_failures_stop_the_run_cleanly_with_exit_1(tmp_path):
    # qp_max_iter = 1: every QP ends at its iteration limit; no fallback: every step is a fault
    path = tmp_path / "faulty.toml"
    path.write_text(_edit(FIG4A, "duration = 10.0", "duration = 10.0\n[solver]\nqp_max_iter = 1\n"
                                                    "qp_fallback = \"none\"\nmax_consecutive_faults = 4"),
                    encoding="utf-8")
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "plan", str(path), "--out", str(out), "--quiet"],
                            capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 1, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped: 4 consecutive solver faults" and summary["faults"] == 4
    traj = Trajectory.load(out / "trajectory.npz")
    assert traj.fault.tolist() == [True] * 4 and len(traj.t) == 5 and np.all(np.isfinite(traj.x))
    assert all("MaxIterations" in message for message in traj.fault_messages)


def test_a_non_finite_linearization_is_a_fault_and_the_flight_goes_on(params, short_fig4a):
    solver = RtiSolver(params, short_fig4a)
    original, calls = solver.ocp.linearize, []

    def poisoned(*args):
        lin = original(*args)
        calls.append(1)
        if len(calls) in (5, 6):
            lin.A[3, 2, 7] = np.nan
        return lin

    solver.ocp.linearize = poisoned
    start_plan = solver.start_plan

    def start_then_count(x0):  # the converged start plan's linearizations are not the loop's
        stats = start_plan(x0)
        calls.clear()
        return stats

    solver.start_plan = start_then_count
    traj = run_mpc(params, short_fig4a, solver_object=solver)
    assert traj.status == "completed" and traj.fault.tolist()[4:6] == [True, True] and traj.fault.sum() == 2
    assert all("linearization is not finite (A)" in m for m in traj.fault_messages)
    summary = summarize(traj, params, short_fig4a)
    assert summary.faults == 2 and np.all(np.isfinite(traj.x))


@pytest.mark.parametrize("solver_class", [RtiSolver, FullSqpSolver])
def test_an_exception_that_is_not_a_numerical_fault_surfaces(params, short_fig4a, solver_class):
    """Only a `NumericalFault` becomes a per-step fault; a bug inside a step (here a RuntimeError of the
    linearization, as a failed CasADi call raises) stops the flight with its own exception."""
    solver = solver_class(params, short_fig4a)
    original, calls = solver.ocp.linearize, []

    def broken(*args):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("a bug in the linearization")
        return original(*args)

    solver.ocp.linearize = broken
    with pytest.raises(RuntimeError, match="a bug in the linearization"):
        run_mpc(params, short_fig4a, solver_object=solver)


@pytest.mark.parametrize("backend", ["clarabel", "hpipm"])
def test_an_infeasible_qp_is_a_fault_not_a_crash(params, short_fig4a, backend):
    # a measured cable 0.5 m beyond its bound: no input brings it back within one interval
    scenario = short_fig4a.replace(solver=dataclasses.replace(short_fig4a.solver, qp_backend=backend))
    solver = RtiSolver(params, scenario)
    x = S.hanging_state(np.array([0.0, 0.0, 1.0]), 1.0)
    solver.step(x, 0.0)
    x[S.L] = 2.0
    u, stats = solver.step(x, scenario.horizon.dt)
    assert stats.fault.startswith("QP") and np.all(np.isfinite(u))
    if backend == "clarabel":
        assert "Infeasible" in stats.fault


# --- interruption ----------------------------------------------------------------------------------------------

def test_ctrl_c_during_plan_keeps_a_readable_partial_run(tmp_path):
    path = tmp_path / "long.toml"
    path.write_text(_edit(FIG4A, "duration = 10.0", "duration = 600.0"), encoding="utf-8")
    out = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "pulley_verify", "plan", str(path), "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    chunks: list[str] = []
    reader = threading.Thread(target=lambda: chunks.extend(iter(lambda: process.stderr.read(64), "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 180
        while "step" not in "".join(chunks) and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)  # until the closed loop runs (its progress bar is on stderr)
        time.sleep(2.0)
        process.send_signal(signal.SIGINT)
        process.wait(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    reader.join(timeout=10)
    err = "".join(chunks)
    assert process.returncode == 130, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["steps"] > 0
    traj = Trajectory.load(out / "trajectory.npz")
    assert len(traj.u) == summary["steps"] and np.all(np.isfinite(traj.x))
    assert load_scenario(out / "scenario.toml").duration == 600.0
    assert not list(out.glob("*.tmp*")), "no half-written file"


# --- dynamic environment ---------------------------------------------------------------------------------------

def test_a_moving_tunnel_is_passed_by_the_same_built_solver(params, drake_clearance):
    scenario = load_scenario(TESTS / "moving_tunnel.toml")
    solver = RtiSolver(params, scenario)
    functions = (solver.ocp.dynamics_linearization, solver.ocp.stage_linearization)
    traj = run_mpc(params, scenario, solver_object=solver)
    summary = summarize(traj, params, scenario)
    clearance, per_body = drake_clearance(traj, scenario, params)
    assert summary.reached and clearance > drake_clearance.margin, per_body
    assert (solver.ocp.dynamics_linearization, solver.ocp.stage_linearization) == functions  # nothing rebuilt
    # the tunnel the solver saw moved: node parameters at the start and the end differ by velocity * duration
    tunnel0, tunnel1 = solver.ocp.node_parameters(0.0), solver.ocp.node_parameters(scenario.duration)
    assert not np.array_equal(tunnel0, tunnel1)
    # the vectorized node parameters equal the tunnel moved to each node's time
    ocp, t = solver.ocp, 3.7
    columns = ocp.node_parameters(t)
    for k in (0, 7, ocp.N):
        expected = ob.tunnel_parameters(scenario, params, t + k * ocp.dt)
        np.testing.assert_allclose(columns[S.NX + S.NU:ocp.backoff_slice.start, k], expected, rtol=0, atol=1e-12)


# --- disturbances ----------------------------------------------------------------------------------------------

def test_the_sensor_adds_seeded_noise_keeps_p_unit_and_delays_whole_steps():
    from pulley_verify.scenario import Measurement
    from pulley_verify.sensor import Sensor

    noisy = Measurement(0.01, 0.02, 0.01, 0.02, 0.005, 0.01, delay_steps=0, seed=7)
    x = S.hanging_state(np.array([1.0, 2.0, 3.0]), 0.8)
    a, b = Sensor(noisy)(x), Sensor(noisy)(x)
    assert np.array_equal(a, b) and not np.array_equal(a, x)
    assert abs(np.linalg.norm(a[S.P]) - 1.0) < 1e-12 and abs(a[S.OMEGA] @ a[S.P]) < 1e-12
    delayed = Sensor(Measurement(0, 0, 0, 0, 0, 0, delay_steps=2, seed=0))
    states = [S.hanging_state(np.array([k, 0.0, 1.0]), 1.0) for k in range(5)]
    seen = [delayed(s)[0] for s in states]
    assert seen == [0.0, 0.0, 0.0, 1.0, 2.0]


def test_fig4a_is_passed_with_measurement_noise(params, drake_clearance):
    """Under measurement noise the rows are met at the estimated state, not the true one: the true clearance can be
    less than without noise by the estimate's error, whose std the filter keeps below the measured position's
    (sigma_p = 5 mm). So the flight must keep `drake_clearance.margin` less one sigma_p by Drake (4.5 - 5 mm: the
    requirement is then Drake's verdict itself, collision-free, > 0), and reach the goal."""
    from pulley_verify.scenario import Measurement

    base = load_scenario(data_dir("ocp") / "fig4a.toml")
    # the documented level (docs/reliability.md)
    noise = Measurement(position_noise=0.005, velocity_noise=0.01, angle_noise=0.005, rate_noise=0.01,
                        length_noise=0.002, length_rate_noise=0.005, delay_steps=0, seed=1)
    scenario = base.replace(measurement=noise)
    traj = run_mpc(params, scenario)
    summary = summarize(traj, params, scenario)
    clearance, per_body = drake_clearance(traj, scenario, params)
    required = max(drake_clearance.margin - noise.position_noise, 0.0)
    assert summary.reached and clearance > required, per_body


def test_an_estimate_that_is_not_finite_ends_the_run_as_diverged_with_what_was_flown(params):
    """A plant load a quarter of the model's: the offset-free estimator's load-mass estimate blows up (its exp
    overflows) while the load swings above the vehicle. The flight ends there as "diverged", keeping the steps flown
    (finite), instead of a ValueError that lost the whole run."""
    from pulley_verify.mpc import run_mpc
    from pulley_verify.resources import data_dir
    from pulley_verify.scenario import load_scenario

    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").with_plant(load_mass_factor=0.25).replace(duration=2.0)
    with np.errstate(over="ignore", invalid="ignore"):  # the estimate's overflow, and inf * 0 in its target input
        traj = run_mpc(params, scenario)
    assert traj.status.startswith("diverged: step ") and traj.status.endswith("the estimator's estimate is not finite")
    assert 5 <= len(traj.u) < round(scenario.duration / scenario.horizon.dt)
    assert np.all(np.isfinite(traj.x)) and len(traj.t) == len(traj.u) + 1
