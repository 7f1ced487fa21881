"""Model consistency: the closed form (1)-(6), Drake and Pinocchio compared at seeded random states.

``dynamics="exact"`` checks the exact rotor model (`pulley_verify.dynamics.exact_rotor_accelerations`) instead,
against Drake and Pinocchio models with the pulley a rotating body (`pulley_verify.multibody.rotor_model`). Both
checks apply a random disturbance d (force on the load, moment on the body, torque on the pulley) at every state.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pulley_verify import state as S
from pulley_verify.dynamics import ClosedFormModel, hover_input
from pulley_verify.params import PhysicalParams

IMPLEMENTATIONS = ("closed_form", "drake", "pinocchio")
PAIRS = (("closed_form", "drake"), ("closed_form", "pinocchio"), ("drake", "pinocchio"))
#: Denominator floor (in the block's SI units: m/s, m/s^2, rad/s^2, ...) of the relative error. A block whose value is
#: smaller than this (e.g. L'' = 8.6e-6 m/s^2, a difference of terms of size 10) is compared absolutely at
#: 1e-9 * 1e-3 = 1e-12, which is round-off of its terms; larger blocks are compared relatively.
RELATIVE_FLOOR = 1e-3
#: Largest relative error per block of xdot that `check-model` accepts between two implementations.
MODEL_TOLERANCE = 1e-9
#: Random states `check_model` compares by default.
DEFAULT_STATES = 1000


@dataclass(frozen=True)
class SamplingRanges:
    """Ranges of the random states and inputs (SI units, angles in rad)."""

    max_tilt: float = np.deg2rad(60.0)  #: quadrotor tilt from level
    max_cable_angle: float = np.deg2rad(60.0)  #: cable from hanging straight down
    length: tuple[float, float] = (0.3, 1.5)  #: m
    speed: float = 1.0  #: m/s, std of each load-velocity component
    cable_rate: float = 1.0  #: rad/s, std of each omega component (before projection normal to p)
    body_rate: float = 1.0  #: rad/s, std of each Omega component
    length_rate: float = 0.5  #: m/s, std of Ldot
    thrust_fraction: float = 0.3  #: std of f relative to hover thrust
    moment: float = 0.1  #: N m, std of each moment component
    torque: float = 0.05  #: N m, std of tau about its hover value
    load_force: float = 1.0  #: N, std of each component of the disturbance's force on the load
    body_moment: float = 0.05  #: N m, std of each component of the disturbance's moment on the body
    pulley_torque: float = 0.02  #: N m, std of the disturbance's torque on the pulley


def _random_tilt(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """Rotation matrix by an angle uniform in [0, max_angle] about a random horizontal axis (tilts e3 and -e3)."""
    heading = rng.uniform(-np.pi, np.pi)
    tilt_axis = np.array([np.cos(heading), np.sin(heading), 0.0])
    angle = rng.uniform(0.0, max_angle)
    k = np.array([[0, -tilt_axis[2], tilt_axis[1]], [tilt_axis[2], 0, -tilt_axis[0]], [-tilt_axis[1], tilt_axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k


def random_states(params: PhysicalParams, n: int, seed: int, ranges: SamplingRanges = SamplingRanges()):
    """``n`` seeded random (x, u) pairs: tilted attitudes, swung cables, omega normal to p, inputs around hover."""
    rng = np.random.default_rng(seed)
    u_hover = hover_input(params)
    xs, us = np.empty((n, S.NX)), np.empty((n, S.NU))
    for k in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        rotation = _random_tilt(rng, ranges.max_tilt) @ rz
        p = _random_tilt(rng, ranges.max_cable_angle) @ -S.E3
        omega = rng.normal(scale=ranges.cable_rate, size=3)
        x = np.empty(S.NX)
        x[S.X_L] = rng.uniform(-3.0, 3.0, size=3)
        x[S.P] = p
        x[S.PHI] = S.euler_zyx(rotation)
        x[S.V_L] = rng.normal(scale=ranges.speed, size=3)
        x[S.OMEGA] = omega - omega.dot(p) * p
        x[S.OMEGA_B] = rng.normal(scale=ranges.body_rate, size=3)
        x[S.L] = rng.uniform(*ranges.length)
        x[S.LDOT] = rng.normal(scale=ranges.length_rate)
        u = u_hover.copy()
        u[S.THRUST] *= 1.0 + ranges.thrust_fraction * rng.normal()
        u[S.MOMENT] += rng.normal(scale=ranges.moment, size=3)
        u[S.TAU] += rng.normal(scale=ranges.torque)
        xs[k], us[k] = x, u
    return xs, us


def random_disturbances(n: int, seed: int, ranges: SamplingRanges = SamplingRanges()) -> np.ndarray:
    """``n`` seeded random disturbances d (n, 9) = [F_L, M_d, tau_d, 0, 0] (Gaussian, standard deviations in
    ``ranges``). The parameter entries stay 0: a multibody model's load mass and pulley inertia are its parameters
    (`state.external_disturbance`), and the closed form's parameter entries are checked against the closed form built
    with those values."""
    scale = np.r_[[ranges.load_force] * 3, [ranges.body_moment] * 3, ranges.pulley_torque, 0.0, 0.0]
    return np.random.default_rng(seed + 1_000_003).normal(size=(n, S.ND)) * scale


def block_errors(a: np.ndarray, b: np.ndarray) -> dict[str, tuple[float, float]]:
    """Per state block, (absolute, relative) infinity-norm error between two xdot vectors.

    Relative error = |a - b|_inf / max(|a|_inf, |b|_inf, RELATIVE_FLOOR).
    """
    out = {}
    for name, block in S.STATE_BLOCKS.items():
        diff = float(np.max(np.abs(a[block] - b[block])))
        scale = max(float(np.max(np.abs(a[block]))), float(np.max(np.abs(b[block]))), RELATIVE_FLOOR)
        out[name] = (diff, diff / scale)
    return out


@dataclass
class ModelConsistencyReport:
    """Result of `check_model`: per pair and block, the largest absolute and relative xdot error."""

    n: int
    seed: int
    errors: dict[str, dict[str, dict[str, float]]]  #: pair -> block (and "overall") -> {max_abs_err, max_rel_err}
    seconds_per_eval: dict[str, float]  #: implementation -> mean wall time of one xdot evaluation (s)
    rotor_terms: dict[str, dict[str, float]]  #: see `dropped_rotor_terms`
    dynamics: str = "paper"  #: the closed-form model checked ("paper" or "exact")

    def max_rel_err(self) -> float:
        return max(e["overall"]["max_rel_err"] for e in self.errors.values())

    def to_dict(self) -> dict:
        return {**self.errors, "n": self.n, "seed": self.seed, "dynamics": self.dynamics,
                "max_rel_err": self.max_rel_err(),
                "relative_floor": RELATIVE_FLOOR, "seconds_per_eval": self.seconds_per_eval,
                "dropped_rotor_terms": self.rotor_terms}


def implementations(params: PhysicalParams, dynamics: str = "paper") -> dict:
    """The three implementations of a model: the closed form, Drake and Pinocchio (with a rotor body if "exact")."""
    from pulley_verify.multibody import DrakeModel, PinocchioModel  # Drake and Pinocchio only when compared

    if dynamics == "exact":
        from pulley_verify.multibody.rotor_model import RotorDrakeModel, RotorPinocchioModel

        return {"closed_form": ClosedFormModel(params, dynamics="exact"), "drake": RotorDrakeModel(params),
                "pinocchio": RotorPinocchioModel(params)}
    return {"closed_form": ClosedFormModel(params), "drake": DrakeModel(params), "pinocchio": PinocchioModel(params)}


def evaluate_all(params: PhysicalParams, xs: np.ndarray, us: np.ndarray, models: dict | None = None,
                 ds: np.ndarray | None = None):
    """xdot of every implementation at every (x, u) (and disturbance ``ds[k]``), and the mean time per evaluation."""
    models = models or implementations(params)
    results, timing = {}, {}
    for name, model in models.items():
        out = np.empty_like(xs)
        start = time.perf_counter()
        for k in range(len(xs)):
            out[k] = model.xdot(xs[k], us[k]) if ds is None else model.xdot(xs[k], us[k], ds[k])
        timing[name] = (time.perf_counter() - start) / max(len(xs), 1)
        results[name] = out
    return results, timing


def compare(results: dict[str, np.ndarray]) -> dict[str, dict[str, dict[str, float]]]:
    """Per pair of implementations, the max over states of each block's absolute and relative error."""
    errors = {}
    for first, second in PAIRS:
        if first not in results or second not in results:
            continue
        table = {name: {"max_abs_err": 0.0, "max_rel_err": 0.0} for name in [*S.STATE_BLOCKS, "overall"]}
        for a, b in zip(results[first], results[second], strict=True):
            for name, (abs_err, rel_err) in block_errors(a, b).items():
                for key, value in (("max_abs_err", abs_err), ("max_rel_err", rel_err)):
                    table[name][key] = max(table[name][key], value)
                    table["overall"][key] = max(table["overall"][key], value)
        errors[f"{first}_vs_{second}"] = table
    return errors


def check_model(params: PhysicalParams, n: int = DEFAULT_STATES, seed: int = 0,
                dynamics: str = "paper") -> ModelConsistencyReport:
    """Compare the three implementations of the ``dynamics`` model at ``n`` seeded random states and disturbances."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    xs, us = random_states(params, n, seed)
    if dynamics == "exact":  # the exact model's hover has M = 0: sample the moments about that
        us[:, S.MOMENT] -= hover_input(params)[S.MOMENT]
    ds = random_disturbances(n, seed)
    results, timing = evaluate_all(params, xs, us, implementations(params, dynamics), ds)
    return ModelConsistencyReport(n=n, seed=seed, errors=compare(results), seconds_per_eval=timing,
                                  rotor_terms=dropped_rotor_terms(params, xs, results["closed_form"]),
                                  dynamics=dynamics)


def dropped_rotor_terms(params: PhysicalParams, xs: np.ndarray, xdots: np.ndarray) -> dict[str, dict[str, float]]:
    """Size of the rotor-coupling terms that the paper's model leaves out (see `dynamics._accelerations`), at given
    states.

    With the pulley a rotor spinning about e_p at rate L'/r relative to the body, exact rigid-body dynamics read
        (I_Q - I_p e_p e_p^T) Omega' = M - tau e_p - Omega x I_Q Omega - (I_p L' / r) Omega x e_p
        (I_p / r) L'' + I_p e_p . Omega' = tau + r T
    so the paper drops the axial coupling I_p e_p (e_p . Omega') and the gyroscopic moment (I_p L'/r) Omega x e_p in
    its attitude equation, and I_p e_p . Omega' in the pulley row. Returns, per term, the median and max magnitude
    (N m) and the median ratio to a term it sits beside (|I_Q Omega'| for the body, with the model's xdot; the hover
    pulley torque m_L g r for the pulley row).
    """
    omega_b, length_dot = xs[:, S.OMEGA_B], xs[:, S.LDOT]
    omega_b_dot = xdots[:, S.OMEGA_B]
    axial = params.I_p * np.abs(omega_b_dot @ params.e_p)
    gyro = params.I_p * np.abs(length_dot) / params.r * np.linalg.norm(np.cross(omega_b, params.e_p), axis=1)
    body_scale = np.maximum(np.linalg.norm(omega_b_dot @ params.I_Q.T, axis=1), 1e-12)
    pulley_scale = params.m_L * params.g * params.r
    out = {}
    for name, values, scale in (("axial_coupling_in_5", axial, body_scale),
                                ("gyroscopic_in_5", gyro, body_scale),
                                ("axial_coupling_in_6", axial, pulley_scale)):
        out[name] = {"median_Nm": float(np.median(values)), "max_Nm": float(np.max(values)),
                     "median_ratio": float(np.median(values / scale))}
    return out


@dataclass
class HifiAgreement:
    """How well the closed-form models explain the high-fidelity plant, per interval of a short open-loop flight.

    Per state block, the largest over intervals of |difference| (SI units of the block) between the hifi plant's state
    after one interval from x[k] and: the same plant at half its time step (``discretization``, the plant's own
    discretization error, up to a factor of about 2 for a first-order scheme), the exact rotor model and the paper's
    model (both RK4 at a tenth of the plant step, the plant's parameters).
    """

    intervals: int
    dt: float  #: s per interval
    step: float  #: s, the hifi plant's time step
    discretization: dict[str, float]
    exact: dict[str, float]
    paper: dict[str, float]

    def to_dict(self) -> dict:
        return {"intervals": self.intervals, "dt_s": self.dt, "step_s": self.step,
                "hifi_step_vs_half_step": self.discretization, "hifi_vs_exact": self.exact,
                "hifi_vs_paper": self.paper}


def smooth_inputs(params: PhysicalParams, times: np.ndarray) -> np.ndarray:
    """Inputs (len(times), 5) around the exact model's hover: slow sinusoids in thrust, moment and pulley torque."""
    u = np.repeat(hover_input(params, "exact")[None, :], len(times), axis=0)
    w = 2.0 * np.pi * np.asarray(times)
    u[:, S.THRUST] += 1.5 * np.sin(w / 1.3)
    u[:, S.MOMENT] += np.c_[0.004 * np.sin(w / 0.9), 0.006 * np.sin(w / 1.1 + 0.5), 0.003 * np.sin(w / 0.7)]
    u[:, S.TAU] += 0.02 * np.sin(w / 0.8 + 1.0)
    return u


def hifi_agreement(params: PhysicalParams, *, duration: float = 1.2, dt: float = 0.06, step: float = 1e-3,
                   progress: bool = False) -> HifiAgreement:
    """Fly the hifi plant open loop under `smooth_inputs` (held per interval) and compare every interval (see
    `HifiAgreement`)."""
    from tqdm import tqdm

    from pulley_verify.dynamics import ModelIntegrator
    from pulley_verify.multibody.drake_plant import HifiPlant
    from pulley_verify.state import state_difference

    steps = round(duration / dt)
    plant, half = HifiPlant(params, dt, step), HifiPlant(params, dt, step / 2)
    fine = step / 10
    models = {"exact": ModelIntegrator(params, "exact", fine), "paper": ModelIntegrator(params, "paper", fine)}
    n_fine = round(dt / fine)
    us = smooth_inputs(params, dt * np.arange(steps))
    x = S.hanging_state([0.0, 0.0, 1.0], 0.9)
    worst = {name: dict.fromkeys(S.STATE_BLOCKS, 0.0) for name in ("discretization", "exact", "paper")}
    for k in tqdm(range(steps), desc="hifi agreement", unit="interval", disable=not progress, leave=False):
        x_next = plant.advance(x, us[k])[-1]
        others = {"discretization": half.advance(x, us[k])[-1]}
        for name, model in models.items():
            others[name] = model.advance(x, np.repeat(us[k][None, :], n_fine, axis=0))
        for name, other in others.items():
            diff = np.abs(state_difference(other, x_next))
            for block, sl in S.STATE_BLOCKS.items():
                worst[name][block] = max(worst[name][block], float(diff[sl].max()))
        x = S.project_cable(x_next)
    return HifiAgreement(intervals=steps, dt=dt, step=step, **worst)
