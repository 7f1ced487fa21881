"""What the MPC knows of the plant: an EKF of the state and a disturbance, and the prediction through the delay.

Offset-free MPC (Pannocchia and Rawlings 2003; Maeder, Borrelli and Morari 2009): the model ``f(x, u, d)`` of
`pulley_verify.dynamics.build_model_dynamics` with a disturbance ``d = [F_L, M_d, tau_d, mu, nu]`` (force on the load
N, moment on the body N m, torque on the pulley N m, and the logs mu and nu of the load-mass and pulley-inertia
factors: what is wrong when the load or the pulley is not the model's), modelled as a random walk. An extended
Kalman filter on the augmented state ``[x, d]`` (29) estimates it from the measured states and the inputs the plant
applied:

- prediction: the mean through the model at the plant's step (RK4, the inputs exactly as the plant applied them,
  with the input latency), the covariance through the Jacobians [[A, B_d], [0, I]] of one MPC interval of the
  MPC's own RK4 step (CasADi, built once); process noise ``process_std`` on x, ``disturbance_rate_std^2 dt`` and
  ``parameter_rate_std^2 dt`` on d;
- update: the whole state is measured (std ``measurement_std``, or the ``[measurement]`` noise where that is larger:
  `measurement_std`), Euler angles wrapped; Joseph form.

Delay compensation: the measurement at step k is the state of step k - delay_steps, and the plant applies u_k
``input_latency`` late. `StateEstimator.estimate` therefore predicts the estimate forward through the inputs already
sent to t_k + input_latency, where the new input starts to act, with the model and the disturbance estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from pulley_verify import state as S
from pulley_verify.dynamics import ModelIntegrator, build_model_dynamics, rk4_step_function
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import EstimatorSettings, Measurement, Scenario, check_input_latency, plant_substeps

NZ = S.NX + S.ND  #: the EKF's augmented state [x, d]

#: State entries of each of the six noise blocks of ``measurement_std`` and ``process_std``.
_NOISE_BLOCKS = (
    (S.X_L,),  # position, m
    (S.V_L,),  # velocity, m/s
    (S.P, S.PHI),  # angles, rad
    (S.OMEGA, S.OMEGA_B),  # rates, rad/s
    (slice(S.L, S.L + 1),),  # length, m
    (slice(S.LDOT, S.LDOT + 1),),  # length rate, m/s
)


def state_std(blocks: tuple[float, ...]) -> np.ndarray:
    """The per-entry standard deviations (20,) of six per-block ones (position, velocity, angle, rate, length,
    length rate)."""
    out = np.empty(S.NX)
    for value, slices in zip(blocks, _NOISE_BLOCKS, strict=True):
        for sl in slices:
            out[sl] = value
    return out


def measurement_std(settings: EstimatorSettings, measurement: Measurement) -> tuple[float, ...]:
    """The EKF's measurement standard deviations per block (position, velocity, angle, rate, length, length rate):
    ``[estimator] measurement_std``, but never below the ``[measurement]`` noise of the same block (the sensor's
    specification, known to the MPC like its delay)."""
    noise = (measurement.position_noise, measurement.velocity_noise, measurement.angle_noise, measurement.rate_noise,
             measurement.length_noise, measurement.length_rate_noise)
    return tuple(max(assumed, actual) for assumed, actual in zip(settings.measurement_std, noise, strict=True))


def disturbance_std(blocks: tuple[float, ...], parameters: tuple[float, ...]) -> np.ndarray:
    """Per-entry standard deviations (9,) of [force, moment, torque] ones and of the log parameter factors [mu, nu]."""
    return np.r_[[blocks[0]] * 3, [blocks[1]] * 3, blocks[2], parameters]


def height_std(x: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Standard deviations (m, (2,)) of the load's height z_L and of the quadrotor's z_Q = z_L - L p_z at the state
    ``x`` (20,) whose covariance is ``cov`` (20, 20), to first order."""
    z = S.X_L.start + 2
    j_load = np.zeros(S.NX)
    j_load[z] = 1.0
    j_quad = j_load.copy()
    j_quad[S.L] = -x[S.P][2]
    j_quad[S.P.start + 2] = -x[S.L]
    jac = np.vstack([j_load, j_quad])
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", jac, cov, jac), 0.0))


def height_backoff(sigmas: float, x: np.ndarray, cov: np.ndarray, measurement: Measurement,
                   limit: float) -> np.ndarray:
    """The plate rows' back-off (m, (2,)) of the load and the quadrotor: ``sigmas`` standard deviations of their
    estimated heights (`height_std`), the chance-constraint tightening of a Gaussian estimate (3 sigmas: a plate row
    met by the estimate is met by the truth with about 99.9 % probability, one-sided), at most ``limit`` (m; the
    rows' margin: the tightening at most doubles it, so a tunnel the planner can pass keeps rows it can meet). Zero
    when the sensor has no noise: the uncertainty is then the filter's assumption (``measurement_std``), not the
    sensor's."""
    if measurement.noiseless:
        return np.zeros(2)
    return np.minimum(sigmas * height_std(x, cov), limit)


@dataclass(frozen=True)
class EstimateStep:
    """What `StateEstimator.estimate` gives the MPC at one step."""

    x0: np.ndarray  #: (20,) the state to embed: the estimate predicted to t_k + input_latency
    disturbance: np.ndarray  #: (9,) the disturbance estimate
    backoff: np.ndarray  #: (2,) m: the plate rows' back-off of the load and the quadrotor (`height_backoff`)


class DisturbanceEkf:
    """EKF on [x, d] with a random-walk d, one predict-update per measured interval (see the module docstring)."""

    def __init__(self, params: PhysicalParams, scenario: Scenario, integrator: ModelIntegrator) -> None:
        settings, dt = scenario.estimator, scenario.horizon.dt
        self.integrator = integrator
        f = build_model_dynamics(params, scenario.model.dynamics, locked_pulley=scenario.plant.lock_pulley)
        coarse = rk4_step_function(f, dt, scenario.horizon.rk4_steps)
        x, u, d = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU), ca.SX.sym("d", S.ND)
        x_next = coarse(x, u, d)
        self._jacobians = ca.Function("ekf_jacobians", [x, u, d],
                                      [ca.jacobian(x_next, x), ca.jacobian(x_next, d)])
        self.r = np.diag(state_std(measurement_std(settings, scenario.measurement)) ** 2)
        self.q = np.diag(np.r_[state_std(settings.process_std) ** 2,
                               disturbance_std(settings.disturbance_rate_std, settings.parameter_rate_std) ** 2
                               * dt])
        self.p0_d = np.diag(disturbance_std(settings.initial_disturbance_std, settings.initial_parameter_std) ** 2)
        self.iterations = settings.update_iterations
        self.z: np.ndarray | None = None
        self.cov: np.ndarray | None = None

    def start(self, y: np.ndarray) -> None:
        """The filter at its first measurement: x = y, d = 0."""
        self.z = np.r_[np.asarray(y, dtype=float), np.zeros(S.ND)]
        self.cov = np.zeros((NZ, NZ))
        self.cov[:S.NX, :S.NX] = self.r
        self.cov[S.NX:, S.NX:] = self.p0_d

    def _transition(self, z: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``z`` (29,) one MPC interval on with per-plant-step ``inputs`` (substeps, 5), and the transition's Jacobian
        [[A, B_d], [0, I]] (29, 29) there."""
        x, d = z[:S.NX], z[S.NX:]
        a, b_d = (np.asarray(m) for m in self._jacobians(x, inputs[-1], d))
        phi = np.eye(NZ)
        phi[:S.NX, :S.NX], phi[:S.NX, S.NX:] = a, b_d
        return np.r_[S.project_cable(self.integrator.advance(x, inputs, d)), d], phi

    def propagate(self, z: np.ndarray, cov: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mean (29,) and covariance (29, 29) of ``z``, ``cov`` one MPC interval on, with per-plant-step
        ``inputs`` (substeps, 5)."""
        z_next, phi = self._transition(z, inputs)
        return z_next, phi @ cov @ phi.T + self.q

    def predict(self, inputs: np.ndarray) -> None:
        """Through one MPC interval with per-plant-step ``inputs`` (substeps, 5)."""
        self.z, self.cov = self.propagate(self.z, self.cov, inputs)

    def predict_update(self, inputs: np.ndarray, y: np.ndarray) -> None:
        """Through one MPC interval with ``inputs`` (substeps, 5), then the update with the measured state ``y`` (20,)
        at its end, as an iterated EKF (Bell and Cathey 1993, here with the prediction relinearized): each of the
        ``update_iterations`` passes linearizes the interval at the start that the previous pass's update implies (a
        one-step Rauch-Tung-Striebel smoothing), so the result is Gauss-Newton's on the most probable start and end
        of the interval. One pass is `predict` then `update`. At the first measurements the parameters [mu, nu] are
        far from their prior's mean and the interval is far from linear in them; one pass then put nu at 6 sigmas
        of its own posterior (docs/real-vehicle.md)."""
        m, p = self.z.copy(), self.cov.copy()
        linearized_at = m
        for i in range(self.iterations):
            z_next, phi = self._transition(linearized_at, inputs)
            offset = m - linearized_at
            offset[:S.NX] = S.state_difference(m[:S.NX], linearized_at[:S.NX])
            prior = z_next + phi @ offset
            prior[:S.NX] = S.project_cable(prior[:S.NX])
            prior_cov = phi @ p @ phi.T + self.q
            self.z, self.cov = prior, prior_cov
            self.update(y)
            if i + 1 < self.iterations:  # the start smoothed by the measurement: the next linearization point
                change = np.r_[S.state_difference(self.z[:S.NX], prior[:S.NX]), self.z[S.NX:] - prior[S.NX:]]
                linearized_at = m + np.linalg.solve(prior_cov, phi @ p).T @ change
                linearized_at[:S.NX] = S.project_cable(linearized_at[:S.NX])

    def update(self, y: np.ndarray) -> None:
        """With the measured state ``y`` (20,)."""
        innovation = S.state_difference(y, self.z[:S.NX])
        p_zx = self.cov[:, :S.NX]
        gain = np.linalg.solve(self.cov[:S.NX, :S.NX] + self.r, p_zx.T).T
        self.z = self.z + gain @ innovation
        self.z[:S.NX] = S.project_cable(self.z[:S.NX])
        keep = np.eye(NZ)
        keep[:, :S.NX] -= gain
        self.cov = keep @ self.cov @ keep.T + gain @ self.r @ gain.T

    @property
    def x(self) -> np.ndarray:
        return self.z[:S.NX].copy()

    @property
    def d(self) -> np.ndarray:
        return self.z[S.NX:].copy()


class StateEstimator:
    """The MPC's state and disturbance at each step, from the measurements and the inputs sent (call order:
    `estimate` then `sent`, once per MPC step)."""

    def __init__(self, params: PhysicalParams, scenario: Scenario, u_initial: np.ndarray) -> None:
        settings, m = scenario.estimator, scenario.measurement
        self.dt, self.step = scenario.horizon.dt, scenario.plant.step
        self.substeps = plant_substeps(self.dt, self.step, scenario.source)
        self.latency_steps = check_input_latency(m.input_latency, self.dt, self.step, scenario.source)
        self.delay_steps = m.delay_steps
        self.compensate = settings.compensate_delay and (self.delay_steps > 0 or self.latency_steps > 0)
        self.enabled = settings.enabled
        self.measurement, self.backoff_sigmas = m, scenario.constraints.backoff_sigmas
        self.backoff_limit = scenario.constraints.margin
        needed = self.enabled or self.compensate
        self.integrator = ModelIntegrator(params, scenario.model.dynamics, self.step,
                                          locked_pulley=scenario.plant.lock_pulley) if needed else None
        self.ekf = DisturbanceEkf(params, scenario, self.integrator) if self.enabled else None
        self.sent_inputs = [np.asarray(u_initial, dtype=float).copy()]  #: u_{-1} (held before step 0), u_0, ...
        self._k = 0
        self._measured = -1  #: the step whose state the filter holds

    def interval_inputs(self, i: int) -> np.ndarray:
        """The inputs (substeps, 5) the plant applies on interval i: u_{i-1} for the latency, then u_i."""
        previous, current = self.sent_inputs[i], self.sent_inputs[i + 1]
        inputs = np.repeat(current[None, :], self.substeps, axis=0)
        inputs[:self.latency_steps] = previous
        return inputs

    def estimate(self, y: np.ndarray) -> EstimateStep:
        """The state to embed and the disturbance at this step, from the measurement ``y`` (of step k - delay)."""
        k = self._k
        j = max(k - self.delay_steps, 0)
        if self.ekf is not None:
            if self._measured < 0:
                self.ekf.start(y)
            elif j > self._measured:
                for i in range(self._measured, j - 1):
                    self.ekf.predict(self.interval_inputs(i))
                self.ekf.predict_update(self.interval_inputs(j - 1), y)
            self._measured = j
            x, d = self.ekf.x, self.ekf.d
        else:
            x, d = np.array(y, dtype=float), np.zeros(S.ND)
        backoff = np.zeros(2)
        with_covariance = self.ekf is not None and not self.measurement.noiseless  # the back-off needs it
        cov = self.ekf.cov.copy() if with_covariance else None
        for i in range(j, k) if self.compensate else ():
            if with_covariance:  # the mean and the covariance through the delay
                z, cov = self.ekf.propagate(np.r_[x, d], cov, self.interval_inputs(i))
                x = z[:S.NX]
            else:
                x = S.project_cable(self.integrator.advance(x, self.interval_inputs(i), d))
        if with_covariance:
            backoff = height_backoff(self.backoff_sigmas, x, cov[:S.NX, :S.NX], self.measurement, self.backoff_limit)
        if self.compensate:
            x = self.integrator.advance(x, np.repeat(self.sent_inputs[k][None, :], self.latency_steps, axis=0), d)
        return EstimateStep(x0=x, disturbance=d, backoff=backoff)

    def sent(self, u: np.ndarray) -> None:
        """The input the MPC sent at this step (the plant applies it ``input_latency`` late)."""
        self.sent_inputs.append(np.asarray(u, dtype=float).copy())
        self._k += 1
