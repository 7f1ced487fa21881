"""The offset-free MPC's estimator and the delay compensation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.dynamics import ModelIntegrator, hover_input
from pulley_verify.errors import ConfigError
from pulley_verify.estimator import DisturbanceEkf, StateEstimator, height_backoff, height_std
from pulley_verify.plant import ClosedFormPlant
from pulley_verify.scenario import load_scenario, load_scenario_data
from pulley_verify.sensor import Sensor


def scenario_with(measurement=None, estimator=None, dynamics="paper"):
    base = load_scenario("ocp/fig4a.toml")
    return base.replace(measurement=dataclasses.replace(base.measurement, **(measurement or {})),
                        estimator=dataclasses.replace(base.estimator, **(estimator or {})),
                        model=dataclasses.replace(base.model, dynamics=dynamics))


SMALL_WOBBLE = np.array([0.3, 0.002, -0.002, 0.001, 0.005])  #: input wobble amplitudes: f N, M N m, tau N m


def fly_open_loop(params, scenario, d_true, steps=40, wobble=SMALL_WOBBLE):
    """The model under a constant ``d_true`` as the true system, flown by its own hover input plus a ``wobble`` for
    ``steps`` MPC intervals; the estimator's last estimate."""
    dt, step = scenario.horizon.dt, scenario.plant.step
    substeps = round(dt / step)
    truth = ModelIntegrator(params, scenario.model.dynamics, step)
    u_hover = hover_input(params, scenario.model.dynamics, d_true)
    estimator = StateEstimator(params, scenario, u_hover)
    x = S.hanging_state([0.0, 0.0, 1.0], 1.0)
    for k in range(steps):
        estimate = estimator.estimate(x)
        u = u_hover + wobble * np.sin(0.7 * k)
        estimator.sent(u)
        x = S.project_cable(truth.advance(x, np.repeat(u[None, :], substeps, axis=0), d_true))
    return estimate.disturbance


@pytest.mark.parametrize("dynamics", ["paper", "exact"])
def test_the_ekf_converges_to_a_constant_disturbance(params, dynamics):
    """External forces and torques (the load's mass and the pulley's inertia known to the estimator: at rest a
    vertical force and a mass act alike): the estimate reaches d within 2.4 s."""
    scenario = scenario_with(dynamics=dynamics, estimator={"initial_parameter_std": (1e-9, 1e-9),
                                                                   "parameter_rate_std": (1e-9, 1e-9)})
    d_true = np.array([0.3, -0.2, -0.9, 0.01, -0.03, 0.005, 0.004, 0.0, 0.0])
    error = fly_open_loop(params, scenario, d_true) - d_true
    assert np.max(np.abs(error[S.D_FORCE])) < 2e-2  # N
    assert np.max(np.abs(error[S.D_MOMENT])) < 2e-3  # N m
    assert abs(error[S.D_TORQUE]) < 1e-3  # N m
    assert np.max(np.abs(error[S.D_PARAMETERS])) < 1e-6


@pytest.mark.parametrize("dynamics", ["paper", "exact"])
@pytest.mark.parametrize("mass, inertia", [(0.6, 1.0), (1.2, 1.0), (1.0, 4.0)])
def test_the_ekf_finds_the_load_mass_and_the_pulley_inertia(params, dynamics, mass, inertia):
    """A load and a pulley of other masses (the estimator at its defaults), the pulley torque wobbling by 0.04 N m
    (the inertia shows only through L''): the estimate's parameter factors reach them within 2.4 s, and the force on
    the load stays near 0."""
    d_true = np.zeros(S.ND)
    d_true[S.D_PARAMETERS] = np.log([mass, inertia])
    wobble = SMALL_WOBBLE.copy()
    wobble[S.TAU] = 0.04
    error = fly_open_loop(params, scenario_with(dynamics=dynamics), d_true, wobble=wobble) - d_true
    assert abs(error[S.D_LOAD_MASS]) < 1e-2
    assert abs(error[S.D_PULLEY_INERTIA]) < 3e-2
    assert np.max(np.abs(error[S.D_FORCE])) < 3e-2  # N
    assert np.max(np.abs(error[S.D_MOMENT])) < 2e-3  # N m


@pytest.mark.parametrize("enabled", [True, False])
def test_the_prediction_through_the_delay_is_the_plants_delayed_state(params, enabled):
    """On the model-exact plant (closed form, the MPC's parameters), with 2 steps of measurement delay and 20 ms of
    input latency, the state the MPC embeds at t_k is the plant's state at t_k + 20 ms, to 1e-9."""
    scenario = scenario_with({"delay_steps": 2, "input_latency": 0.02}, {"enabled": enabled})
    dt, step = scenario.horizon.dt, scenario.plant.step
    plant = ClosedFormPlant(params, dt, step)
    u_previous = hover_input(params)
    estimator, sensor = StateEstimator(params, scenario, u_previous), Sensor(scenario.measurement)
    latency = round(0.02 / step)
    x = S.hanging_state([0.0, 0.0, 1.0], 1.0)
    worst = 0.0
    for k in range(12):
        x0 = estimator.estimate(sensor(x)).x0
        u = hover_input(params) + np.array([1.0, 0.01, -0.02, 0.005, 0.03]) * np.sin(0.9 * k + 0.3)
        estimator.sent(u)
        fine = plant.advance(x, u, u_previous, latency)
        worst = max(worst, float(np.max(np.abs(S.state_difference(x0, fine[latency - 1])))))
        u_previous, x = u, plant.renormalize(fine[-1])
    assert worst < 1e-9


def test_an_input_latency_must_be_whole_plant_steps_below_dt():
    data = {"duration": 1.0, "start": {"load_position": [0, 0, 1], "cable_length": 1.0},
            "goal": {"load_position": [1, 0, 1], "cable_length": 1.0}, "tunnels": []}
    for value, words in ((0.0205, "whole number of plant steps"), (0.06, "[0, horizon.dt"), (-0.01, ">= 0")):
        with pytest.raises(ConfigError) as info:
            load_scenario_data({**data, "measurement": {"input_latency": value}}, file="x.toml")
        assert "measurement.input_latency" in str(info.value)
        assert words in str(info.value)


@pytest.mark.slow
def test_offset_free_mpc_removes_the_load_mass_offset(params, tmp_path):
    """A load 40 % heavier than the model's on the closed-form plant: the estimator finds the extra mass, and the
    load reaches the goal (without it, the load settles short)."""
    from pulley_verify.mpc import run_mpc

    base = load_scenario_data({"duration": 4.0, "start": {"load_position": [0, 0, 1], "cable_length": 1.0},
                               "goal": {"load_position": [1.5, 0.5, 1.2], "cable_length": 0.8}, "tunnels": []},
                              file="free.toml").with_plant(load_mass_factor=1.4)
    errors = {}
    for enabled in (True, False):
        scenario = base.replace(estimator=dataclasses.replace(base.estimator, enabled=enabled))
        traj = run_mpc(params, scenario)
        errors[enabled] = float(np.linalg.norm(traj.x[-1, S.X_L] - scenario.goal_load_position))
        if enabled:
            assert traj.disturbance_estimate.shape == (len(traj.u), S.ND)
            d = traj.disturbance_estimate[-1]
            assert np.exp(d[S.D_LOAD_MASS]) == pytest.approx(1.4, rel=5e-2)
            extra_weight = (np.exp(d[S.D_LOAD_MASS]) - 1.0) * params.m_L * params.g - d[S.D_FORCE][2]  # N, at rest
            assert extra_weight == pytest.approx(0.4 * params.m_L * params.g, rel=2e-2)
    assert errors[True] < 0.02 < errors[False]


def test_the_ekf_never_assumes_a_better_sensor_than_the_measurements(params):
    """The EKF's measurement std per block is ``[estimator] measurement_std``, raised to ``[measurement]``'s noise."""
    from pulley_verify.estimator import measurement_std

    quiet = scenario_with()
    assert measurement_std(quiet.estimator, quiet.measurement) == quiet.estimator.measurement_std
    noisy = scenario_with(measurement={"position_noise": 0.015, "rate_noise": 1e-3})
    expected = list(noisy.estimator.measurement_std)
    expected[0] = 0.015
    assert measurement_std(noisy.estimator, noisy.measurement) == tuple(expected)


def test_the_height_std_is_that_of_sampled_states(params, random_state):
    """`height_std` (first order) against the sample standard deviation of z_L and of the quadrotor's height
    z_L - L p_z over 200 000 states drawn from a small seeded covariance."""
    rng = np.random.default_rng(5)
    x = random_state(rng)
    root = 1e-3 * rng.standard_normal((S.NX, S.NX))
    cov = root @ root.T
    samples = rng.multivariate_normal(x, cov, size=200_000)
    heights = np.c_[samples[:, S.X_L][:, 2], S.quadrotor_position(samples)[:, 2]]
    np.testing.assert_allclose(height_std(x, cov), heights.std(axis=0), rtol=0.01)


def test_the_back_off_is_three_sigmas_of_a_noisy_sensor_at_most_the_margin_and_zero_without_noise(params):
    """The plate rows' back-off the estimator gives the MPC: zero with a noise-free sensor (a delay alone included),
    3 `height_std` of the embedded state's covariance with a noisy one, and never above the rows' margin."""
    def backoffs(measurement):
        scenario = scenario_with(measurement)
        estimator = StateEstimator(params, scenario, hover_input(params))
        sensor, x, out = Sensor(scenario.measurement), S.hanging_state([0.0, 0.0, 1.0], 1.0), []
        for _ in range(6):
            out.append(estimator.estimate(sensor(x)).backoff)
            estimator.sent(hover_input(params))
        return np.array(out), scenario

    quiet, _ = backoffs({"delay_steps": 2})
    np.testing.assert_array_equal(quiet, 0.0)
    noisy, scenario = backoffs({"position_noise": 0.002, "seed": 3})
    assert np.all(noisy > 0.0) and np.all(noisy <= scenario.constraints.margin)
    estimator = StateEstimator(params, scenario, hover_input(params))
    sensor = Sensor(scenario.measurement)
    for _ in range(20):  # without a delay the embedded covariance is the filter's
        backoff = estimator.estimate(sensor(S.hanging_state([0.0, 0.0, 1.0], 1.0))).backoff
        estimator.sent(hover_input(params))
    expected = 3.0 * height_std(estimator.ekf.x, estimator.ekf.cov[:S.NX, :S.NX])
    assert np.all(expected < scenario.constraints.margin)
    np.testing.assert_allclose(backoff, expected, rtol=1e-12)
    np.testing.assert_array_equal(height_backoff(3.0, estimator.ekf.x, estimator.ekf.cov[:S.NX, :S.NX],
                                                 scenario.measurement, 0.5 * expected.min()), 0.5 * expected.min())
    large, scenario = backoffs({"position_noise": 0.05, "seed": 3})
    np.testing.assert_array_equal(large, scenario.constraints.margin)


def test_a_run_records_the_back_off_it_flew_with(params, tmp_path):
    """`trajectory.npz`'s ``plate_backoff``: each step's back-off as the estimator gave it to the MPC, through
    `write_run` and `load_run`; zeros with a noise-free sensor."""
    from pulley_verify.mpc import run_mpc, summarize
    from pulley_verify.run_record import load_run, write_run

    for noise in (0.0, 0.002):
        scenario = scenario_with({"position_noise": noise, "seed": 3}).replace(duration=0.6)
        traj = run_mpc(params, scenario)
        loaded = load_run(write_run(tmp_path / f"noise_{noise}", scenario, traj, summarize(traj, params, scenario)))
        backoff = loaded.trajectory.plate_backoff
        assert backoff.shape == (len(traj.u), 2)
        np.testing.assert_array_equal(backoff, traj.plate_backoff)
        if noise:
            assert np.all(backoff > 0.0) and np.all(backoff <= scenario.constraints.margin)
        else:
            np.testing.assert_array_equal(backoff, 0.0)


def test_one_pass_of_the_iterated_update_is_the_ekfs_predict_and_update(params):
    """`DisturbanceEkf.predict_update` with one linearization equals `predict` then `update`."""
    scenario = scenario_with(estimator={"update_iterations": 1})
    rng = np.random.default_rng(9)
    integrator = ModelIntegrator(params, "paper", scenario.plant.step)
    filters = [DisturbanceEkf(params, scenario, integrator) for _ in range(2)]
    x = S.hanging_state([0.0, 0.0, 1.0], 1.0)
    inputs = np.repeat((hover_input(params) + 0.05 * rng.standard_normal(S.NU))[None, :], 60, axis=0)
    y = S.project_cable(integrator.advance(x, inputs) + 1e-3 * rng.standard_normal(S.NX))
    for ekf in filters:
        ekf.start(x)
    filters[0].predict(inputs)
    filters[0].update(y)
    filters[1].predict_update(inputs, y)
    np.testing.assert_allclose(filters[1].z, filters[0].z, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(filters[1].cov, filters[0].cov, rtol=1e-10, atol=1e-14)


def reel_in_estimates(params, iterations, mass=0.55, inertia=5.7, steps=5):
    """The [mu, nu] estimates and their standard deviations after each of the first updates, on the model with a
    load of ``mass`` and a pulley of ``inertia`` times the model's as the true system, reeled in hard from rest
    under the model's hover thrust (the start of a light-load flight: its first measurements carry the whole
    parameter error)."""
    scenario = scenario_with(estimator={"update_iterations": iterations})
    dt, step = scenario.horizon.dt, scenario.plant.step
    d_true = np.zeros(S.ND)
    d_true[S.D_PARAMETERS] = np.log(mass), np.log(inertia)
    truth = ModelIntegrator(params, "paper", step)
    u = hover_input(params)
    u[S.TAU] -= 0.15  # reel in
    estimator = StateEstimator(params, scenario, u)
    x = S.hanging_state([0.0, 0.0, 1.0], 1.0)
    out = []
    for _ in range(steps):
        estimate = estimator.estimate(x)
        std = np.sqrt(np.diag(estimator.ekf.cov)[S.NX + S.D_LOAD_MASS:])
        out.append((estimate.disturbance[S.D_PARAMETERS] - d_true[S.D_PARAMETERS]) / std)
        estimator.sent(u)
        x = S.project_cable(truth.advance(x, np.repeat(u[None, :], round(dt / step), axis=0), d_true))
    return np.array(out[1:])  # after each update (the first step only starts the filter)


def test_the_iterated_update_keeps_the_parameters_within_their_own_uncertainty(params):
    """At the start of a light-load flight (0.55x load, 5.7x pulley: both parameters far out in their prior), the
    iterated EKF's [mu, nu] stay within 3 of their own standard deviations of the truth after every update; the
    plain EKF (one linearization) puts them further out (the slack cables of the robustness sweep's cases 16 and
    48, docs/real-vehicle.md)."""
    assert np.max(np.abs(reel_in_estimates(params, 3))) < 3.0
    assert np.max(np.abs(reel_in_estimates(params, 1))) > 3.0
