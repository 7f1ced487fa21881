"""Model consistency: the closed form (1)-(6), Drake and Pinocchio compared at seeded random states."""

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

    def max_rel_err(self) -> float:
        return max(e["overall"]["max_rel_err"] for e in self.errors.values())

    def to_dict(self) -> dict:
        return {**self.errors, "n": self.n, "seed": self.seed, "max_rel_err": self.max_rel_err(),
                "relative_floor": RELATIVE_FLOOR, "seconds_per_eval": self.seconds_per_eval,
                "dropped_rotor_terms": self.rotor_terms}


def evaluate_all(params: PhysicalParams, xs: np.ndarray, us: np.ndarray, models: dict | None = None):
    """xdot of every implementation at every (x, u), and the mean time per evaluation."""
    if models is None:
        from pulley_verify.multibody import DrakeModel, PinocchioModel  # Drake and Pinocchio only when compared

        models = {"closed_form": ClosedFormModel(params), "drake": DrakeModel(params),
                  "pinocchio": PinocchioModel(params)}
    results, timing = {}, {}
    for name, model in models.items():
        out = np.empty_like(xs)
        start = time.perf_counter()
        for k in range(len(xs)):
            out[k] = model.xdot(xs[k], us[k])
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


def check_model(params: PhysicalParams, n: int = DEFAULT_STATES, seed: int = 0) -> ModelConsistencyReport:
    """Compare the three implementations at ``n`` seeded random states."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    xs, us = random_states(params, n, seed)
    results, timing = evaluate_all(params, xs, us)
    return ModelConsistencyReport(n=n, seed=seed, errors=compare(results), seconds_per_eval=timing,
                             rotor_terms=dropped_rotor_terms(params, xs, results["closed_form"]))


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
