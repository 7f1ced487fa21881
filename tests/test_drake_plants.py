"""Drake as the closed loop's plant: the continuous plant reproduces the closed-form one, the high-fidelity plant
(rotating pulley, coupler constraint) behaves as exact physics says it must, and `plan --plant` measures both
against the closed-form run."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.dynamics import hover_input, paper_hover_input
from pulley_verify.errors import ConfigError, PlantFailure
from pulley_verify.mpc import run_mpc
from pulley_verify.multibody.drake_plant import DrakePlant, HifiPlant
from pulley_verify.plant import ClosedFormPlant, make_plant
from pulley_verify.scenario import load_scenario
from pulley_verify.verify.closed_loop import plan_with_reference

DT, STEP = 0.06, 0.001
SHORT = """duration = 1.2
[start]
load_position = [0.0, 0.0, 1.0]
cable_length = 1.0
[goal]
load_position = [1.0, 0.0, 1.2]
cable_length = 0.8
[[tunnels]]
x = [2.0, 4.0]
y = [-0.5, 0.5]
z = [1.2, 1.8]
"""


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("scenarios") / "short.toml"
    path.write_text(SHORT, encoding="utf-8")
    return load_scenario(path)


def moving_state():
    x = S.hanging_state([0.0, 0.0, 1.0], 0.8)
    a, b = 0.2, -0.3
    x[S.P] = [np.sin(b), -np.sin(a) * np.cos(b), -np.cos(a) * np.cos(b)]
    x[S.PHI] = [0.1, -0.2, 0.4]
    x[S.V_L] = [0.5, -0.2, 0.3]
    x[S.OMEGA] = np.cross(x[S.P], [0.4, -0.3, 0.2])
    x[S.OMEGA_B] = [0.3, -0.5, 0.2]
    x[S.LDOT] = -0.3
    return x


def test_drake_plant_reproduces_the_closed_form_plant(params):
    x, u = moving_state(), hover_input(params) + np.array([2.0, 0.05, -0.04, 0.02, 0.03])
    closed = ClosedFormPlant(params, DT, STEP).advance(x, u)
    drake_plant = DrakePlant(params, DT, STEP)
    drake = drake_plant.advance(x, u)
    assert drake.shape == closed.shape == (60, S.NX)
    np.testing.assert_allclose(drake, closed, rtol=0, atol=1e-9)
    # the same simulator again, from another state: nothing carried over
    np.testing.assert_allclose(drake_plant.advance(closed[-1], u), ClosedFormPlant(params, DT, STEP).advance(
        closed[-1], u), rtol=0, atol=1e-9)


def test_hifi_plant_hangs_still_with_no_moment_and_pitches_with_the_papers(params):
    plant = HifiPlant(params, DT, STEP)
    x = S.hanging_state([0.0, 0.0, 1.0], 1.0)
    still = plant.advance(x, paper_hover_input(params))  # M = 0: the motor's reaction is internal
    # (SAP's near-rigid coupler lets L' settle by about 3e-6 m/s in the first step after the state is written)
    assert np.abs(still - x).max() < 1e-5
    assert plant.model.coupler_violation(plant.plant_context) < 1e-6
    pitched = plant.advance(x, hover_input(params))  # the paper's equilibrium, M = tau e_p
    # an uncancelled pitch moment tau e_p = -m_L g r e_p: Omega_y' = tau / I_yy (rotor and load barely resist)
    expected = -params.m_L * params.g * params.r / params.I_Q[1, 1] * DT
    assert pitched[-1, S.OMEGA_B.start + 1] == pytest.approx(expected, rel=0.05)


def test_hifi_plant_keeps_the_pulley_tied_to_the_cable(params):
    plant = HifiPlant(params, DT, STEP)
    states = plant.advance(moving_state(), hover_input(params) + np.array([1.0, 0.02, 0.03, -0.01, 0.05]))
    model, context = plant.model, plant.plant_context
    assert model.coupler_violation(context) < 1e-6
    assert model.shaft.get_angular_rate(context) * params.r == pytest.approx(states[-1, S.LDOT], abs=1e-6)
    assert np.all(np.isfinite(states))


def test_make_plant_honours_the_scenario_and_the_mismatch_factors(params, short_scenario):
    scenario = short_scenario.with_plant("drake-hifi", load_mass_factor=1.3, pulley_inertia_factor=2.0)
    plant = make_plant(params, scenario)
    assert plant.name == "drake-hifi" and plant.substeps == 60
    assert plant.params.m_L == pytest.approx(1.3 * params.m_L) and plant.params.I_p == pytest.approx(2 * params.I_p)
    assert make_plant(params, short_scenario).name == "closed_form"
    with pytest.raises(ConfigError, match="--load-mass-factor"):
        short_scenario.with_plant(load_mass_factor=0.0)
    locked = short_scenario.replace(plant=short_scenario.plant.__class__(model="closed_form", step=STEP,
                                                                          lock_pulley=True))
    with pytest.raises(ConfigError, match="locked pulley"):
        locked.with_plant("drake")


@pytest.mark.slow
def test_closed_loops_on_drake_plants_are_measured_against_the_closed_form_run(params, short_scenario):
    _, drake = plan_with_reference(short_scenario.with_plant("drake"), None, params)
    gap = drake.divergence_from_closed_form
    assert gap.samples == 21 and gap.max_state_inf < 1e-8  # same model, same MPC: integration error only
    assert drake.plant["name"] == "drake"
    _, hifi = plan_with_reference(short_scenario.with_plant("drake-hifi"), None, params)
    gap = hifi.divergence_from_closed_form
    # the uncancelled pitch moment m_L g r shows within the first second
    assert gap.max_attitude_rad > 1e-2 and np.isfinite(gap.max_state_inf)


@pytest.mark.slow
def test_plan_cli_on_the_drake_plant_writes_the_divergence(tmp_path, short_scenario):
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "plan", short_scenario.source, "--out", str(out),
                             "--plant", "drake", "--load-mass-factor", "1.2", "--quiet"], capture_output=True,
                            text=True, timeout=600, check=False)
    assert "plant drake vs closed_form" in result.stdout, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plant"]["name"] == "drake" and summary["plant"]["m_L"] == pytest.approx(0.6)
    assert summary["divergence_from_closed_form"]["max_load_position_m"] > 1e-4  # a 20 % heavier load shows
    copy = load_scenario(out / "scenario.toml")
    assert copy.plant.model == "drake" and copy.plant.load_mass_factor == 1.2
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "plan", short_scenario.source, "--out",
                             str(tmp_path / "bad"), "--plant", "bogus"], capture_output=True, text=True, timeout=60,
                            check=False)
    assert result.returncode == 2


@pytest.mark.slow
def test_mpc_as_a_leaf_system_in_one_diagram_flies_the_same_loop(params, short_scenario, tmp_path):
    from pulley_verify.mpc import run_mpc
    from pulley_verify.mpc_diagram import fly_diagram
    from pulley_verify.run_record import load_run, save_run

    recorded, stats = fly_diagram(params, short_scenario)
    interface = run_mpc(params, short_scenario, plant=DrakePlant(params, DT, STEP))
    assert recorded.u.shape == interface.u.shape == (20, S.NU) and len(stats) == 20
    np.testing.assert_allclose(recorded.u, interface.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(recorded.x_fine, interface.x_fine, rtol=0, atol=1e-9)
    run = load_run(save_run(tmp_path / "diagram", recorded, short_scenario, params))  # a run verify can read
    assert run.substeps == 60


@pytest.mark.slow
def test_the_diagram_flies_the_same_loop_with_a_measurement_delay_and_an_input_latency(params, short_scenario):
    """A delay of one MPC step and a 20 ms input latency (the input computed at t_k applied from t_k + 20 ms, by
    the controller's second periodic event): the same inputs and fine states as `run_mpc` on the Drake plant, with
    the delay compensated (on this plant, the MPC's own model, it undoes both to round-off) and without."""
    import dataclasses

    from pulley_verify.mpc import run_mpc
    from pulley_verify.mpc_diagram import fly_diagram

    # 0.72 s: the uncompensated loop's QPs start to fail at 0.78 s (MinStep), after which the two loops part at
    # round-off amplified by a failing flight, not by any difference of the loops
    short = short_scenario.replace(duration=0.72)
    late = short.replace(measurement=dataclasses.replace(short.measurement, delay_steps=1, input_latency=0.02))
    uncompensated = late.replace(estimator=dataclasses.replace(late.estimator, compensate_delay=False))
    undelayed, _ = fly_diagram(params, short)
    for scenario in (late, uncompensated):
        recorded, _ = fly_diagram(params, scenario)
        interface = run_mpc(params, scenario, plant=DrakePlant(params, DT, STEP))
        np.testing.assert_allclose(recorded.u, interface.u, rtol=0, atol=1e-8)
        np.testing.assert_allclose(recorded.x_fine, interface.x_fine, rtol=0, atol=1e-8)
        change = np.max(np.abs(undelayed.u - recorded.u))
        if scenario is late:
            assert change < 1e-6, change  # compensated on the model's own plant
        else:
            assert change > 1e-3, change  # the delay and the latency are there


@pytest.mark.slow
def test_the_diagram_keeps_its_log_in_the_context(params, short_scenario):
    """Two contexts of one Diagram (a clone taken before the run) never share the controller's log."""
    from pydrake.systems.analysis import Simulator

    from pulley_verify.mpc_diagram import build_closed_loop_diagram

    scenario = short_scenario.replace(duration=3 * short_scenario.horizon.dt)
    loop = build_closed_loop_diagram(params, scenario)
    simulator = Simulator(loop.diagram)
    context = simulator.get_mutable_context()
    loop.model.set_state(loop.model.plant.GetMyMutableContextFromRoot(context),
                         S.hanging_state(scenario.start_load_position, scenario.start_cable_length))
    before = context.Clone()
    simulator.Initialize()
    simulator.AdvanceTo(scenario.duration)
    controller = loop.controller
    updates = controller.updates(controller.GetMyContextFromRoot(context))
    assert [round(e.t / scenario.horizon.dt) for e in updates] == [0, 1, 2]  # the update at the end time is not due
    assert controller.updates(controller.GetMyContextFromRoot(before)) == ()


def test_the_diagram_controller_refuses_an_input_latency_of_a_whole_step_or_more():
    from pulley_verify.mpc_diagram import MpcController

    with pytest.raises(ValueError, match=r"input_latency must be in \[0, dt = 0.06\) s, not 0.06"):
        MpcController(None, None, 0.06, np.zeros(S.NU), input_latency=0.06)


class _FailingAt(DrakePlant):
    """The Drake plant, handed a non-finite input from its ``fail_at``-th interval on: Drake's own exception."""

    def __init__(self, *args, fail_at: int, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.fail_at, self.calls = fail_at, 0

    def advance(self, x, u, previous=None, latency_steps=0):
        self.calls += 1
        if self.calls > self.fail_at:
            u = np.full_like(u, np.nan)
        return super().advance(x, u, previous, latency_steps)


def test_a_plant_that_fails_ends_the_flight_as_diverged_and_keeps_what_was_flown(params, short_scenario):
    """Drake's failure to advance is a `PlantFailure`; the closed loop ends there with status "diverged: ..." and a
    run record of the steps flown before it (finite, so verify can read it)."""
    plant = DrakePlant(params, DT, STEP)
    with pytest.raises(PlantFailure, match="drake plant failed"):
        plant.advance(S.hanging_state([0.0, 0.0, 1.0], 0.8), np.full(5, np.nan))
    traj = run_mpc(params, short_scenario, plant=_FailingAt(params, DT, STEP, fail_at=5))
    assert traj.status.startswith("diverged: step 5 (t = 0.30 s): the drake plant failed"), traj.status
    assert traj.u.shape == (5, S.NU) and traj.x.shape == (6, S.NX) and np.all(np.isfinite(traj.x))
    assert traj.t_fine[-1] == pytest.approx(0.30) and len(traj.solve_time) == 5
