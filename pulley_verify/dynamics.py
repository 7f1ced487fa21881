"""Closed-form equations of motion (1)-(6) of the paper, as CasADi functions built once per parameter set.

(1) x_L' = v_L            (2) p' = omega x p          (3) R' = R hat(Omega), written as Phi' = W(Phi) Omega
(4) m_Q L omega' = -p x f R e3 - 2 m_Q L' omega
(5) I_Q Omega' = M - tau e_p - Omega x I_Q Omega
(6) D [v_L' + g e3; L''] + H = [(p . f R e3) p; tau],
    D = [[(m_Q + m_L) I3, -m_Q p], [m_L r p^T, I_p / r]],  H = [m_Q L (p' . p') p; 0]

(6) is solved as the 4x4 linear system it is (exactly, by block elimination). See `pulley_verify.state` for the
layout and the Euler convention.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable

import casadi as ca
import numpy as np

from pulley_verify import state as S
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import MODEL_DYNAMICS as SCENARIO_MODELS

#: Terms of the model that `build_dynamics` can omit or flip, for ablation studies and for showing that the
#: model-consistency tests detect a wrong model.
MODEL_TERMS = (
    "cable_coriolis",  # -2 m_Q L' omega in (4)
    "cable_centripetal",  # H = m_Q L |p'|^2 p in (6)
    "quadrotor_gyroscopic",  # -Omega x I_Q Omega in (5)
    "pulley_reaction",  # -tau e_p in (5)
    "pulley_inertia_coupling",  # m_L r p^T in the second row of D
)


def rotation_zyx_sym(phi_theta_psi):
    """Symbolic ZYX rotation matrix (CasADi), the same convention as `state.rotation_zyx`."""
    phi, theta, psi = phi_theta_psi[0], phi_theta_psi[1], phi_theta_psi[2]
    rx = ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, ca.cos(phi), -ca.sin(phi)),
                    ca.horzcat(0, ca.sin(phi), ca.cos(phi)))
    ry = ca.vertcat(ca.horzcat(ca.cos(theta), 0, ca.sin(theta)), ca.horzcat(0, 1, 0),
                    ca.horzcat(-ca.sin(theta), 0, ca.cos(theta)))
    rz = ca.vertcat(ca.horzcat(ca.cos(psi), -ca.sin(psi), 0), ca.horzcat(ca.sin(psi), ca.cos(psi), 0),
                    ca.horzcat(0, 0, 1))
    return rz @ ry @ rx


def euler_rate_matrix_sym(phi_theta_psi):
    """W(Phi) with Phi' = W(Phi) Omega for ZYX Euler angles (singular at theta = +-pi/2)."""
    phi, theta = phi_theta_psi[0], phi_theta_psi[1]
    sf, cf, tt, ct = ca.sin(phi), ca.cos(phi), ca.tan(theta), ca.cos(theta)
    return ca.vertcat(ca.horzcat(1, sf * tt, cf * tt), ca.horzcat(0, cf, -sf), ca.horzcat(0, sf / ct, cf / ct))


#: The models the MPC can use (``[model] dynamics``): `_accelerations` (the paper's) or `exact_rotor_accelerations`.
MODEL_DYNAMICS = SCENARIO_MODELS


def _disturbance_parts(d, params: PhysicalParams):
    """(F_L, M_d, tau_d, m_L exp(mu), I_p exp(nu)) of a disturbance vector d (9) (see `pulley_verify.state.ND`): the
    external parts, the load's mass (kg) and the pulley's inertia (kg m^2)."""
    return (d[S.D_FORCE], d[S.D_MOMENT], d[S.D_TORQUE], params.m_L * ca.exp(d[S.D_LOAD_MASS]),
            params.I_p * ca.exp(d[S.D_PULLEY_INERTIA]))


def _accelerations(x, u, params: PhysicalParams, sign: dict[str, float], locked_pulley: bool = False, d=None):
    """Symbolic (xdot, tension) of the closed-form model, the paper's equations (1)-(6); ``sign[term]`` scales each
    optional term (1, 0 or -1). The tension is T = -m_L p.(v_L' + g e3) + p.F_L, implied by (6).

    ``locked_pulley``: the cable length is held fixed (a brake takes the torque): L'' = 0 and the first row of (6)
    alone gives the load's acceleration, the suspended-load model of Sreenath et al. without a pulley.
    ``d`` (9, default 0): the disturbance [F_L, M_d, tau_d, mu, nu]. The load's mass is m_L exp(mu) and the pulley's
    inertia I_p exp(nu) in every term below (m_L and I_p stand for them). F_L acts on the load, so the load's
    acceleration gains (I - p p^T) F_L / m_L across the cable, (4) gains (m_Q / m_L) p x F_L and the cable pulls with
    T = -m_L p.(v_L' + g e3) + p.F_L; M_d adds to M in (5) and tau_d to tau in the second row of (6) (only there).
    """
    p, phi, v_l = x[S.P], x[S.PHI], x[S.V_L]
    omega, omega_b, length, length_dot = x[S.OMEGA], x[S.OMEGA_B], x[S.L], x[S.LDOT]
    f, moment, tau = u[S.THRUST], u[S.MOMENT], u[S.TAU]
    m_q, r, g = params.m_Q, params.r, params.g
    inertia = ca.DM(params.I_Q)
    e_p = ca.DM(params.e_p)
    d = ca.DM.zeros(S.ND) if d is None else d
    force_l, moment_d, tau_d, m_l, i_p = _disturbance_parts(d, params)

    thrust_w = f * rotation_zyx_sym(phi)[:, 2]
    p_dot = ca.cross(omega, p)
    omega_dot = (ca.cross(p, m_q / m_l * force_l - thrust_w)
                 - sign["cable_coriolis"] * 2.0 * m_q * length_dot * omega) / (m_q * length)
    body_torque = (moment + moment_d - sign["pulley_reaction"] * tau * e_p
                   - sign["quadrotor_gyroscopic"] * ca.cross(omega_b, inertia @ omega_b))
    omega_b_dot = ca.solve(inertia, body_torque)
    # (6) as the 4x4 system D [a; L''] = b with a = v_L' + g e3, solved exactly by block elimination: the (1,1) block
    # m I3 is inverted in closed form and L'' comes from its Schur complement
    # s = I_p / r + c m_Q (p . p) / m (> 0 for every p), with c the (2,1) coupling m_L r. CasADi's generic symbolic
    # solve (QR without pivoting) loses about 1e-10 absolute here, this loses nothing.
    m_total = m_q + m_l
    coupling = sign["pulley_inertia_coupling"] * m_l * r
    centripetal = sign["cable_centripetal"] * m_q * length * ca.dot(p_dot, p_dot)
    along = ca.dot(p, force_l)
    across = force_l - along * p
    b_top = (ca.dot(p, thrust_w) + along - centripetal) * p + m_total / m_l * across
    b_bottom = tau + tau_d + r * along
    schur = i_p / r + coupling * m_q * ca.dot(p, p) / m_total
    length_ddot = 0.0 * schur if locked_pulley else (b_bottom - coupling * ca.dot(p, b_top) / m_total) / schur
    load_acc_plus_g = (b_top + m_q * p * length_ddot) / m_total
    xdot = ca.vertcat(
        v_l, p_dot, euler_rate_matrix_sym(phi) @ omega_b, load_acc_plus_g - g * ca.DM(S.E3), omega_dot, omega_b_dot,
        length_dot, length_ddot,
    )
    tension = -m_l * ca.dot(p, load_acc_plus_g) + along
    return xdot, tension


def exact_rotor_accelerations(x, u, d, params: PhysicalParams):
    """Symbolic (xdot, tension) of the exact rotor model: `_accelerations` with the pulley as a rotor.

    The pulley (inertia I_p about its shaft e_p, axisymmetric) spins at theta' = L'/r relative to the body, about an
    axis through the body's centre of mass, where the cable also leaves it (the body of
    `pulley_verify.multibody.hifi_model.HifiModel`). The angular momentum of body and rotor about the centre of mass
    is h = I_Q Omega + (I_p L'/r) e_p (I_Q the locked inertia). The motor torque is internal, the cable passes through
    the centre of mass, so only M + M_d turns the body; the rotor turns under tau + tau_d and the cable's r T:

        I_Q Omega' + (I_p / r) L'' e_p = M + M_d - Omega x I_Q Omega - (I_p L' / r) Omega x e_p
        (I_p / r) L'' + I_p e_p . Omega' = tau + tau_d + r T

    extending the paper's attitude equation and the pulley row of `_accelerations`, with T = T_0 - (m_Q m_L / m) L''
    from the translational rows (the load and the quadrotor along p), which are the paper's cable and load rows
    unchanged (with the load force F_L, the load mass m_L exp(mu) and the pulley inertia I_p exp(nu) as in
    `_accelerations`). Hanging still is an equilibrium at M = 0
    (`hover_input` with ``dynamics="exact"``).
    """
    p, phi = x[S.P], x[S.PHI]
    omega, omega_b, length, length_dot = x[S.OMEGA], x[S.OMEGA_B], x[S.L], x[S.LDOT]
    f, moment, tau = u[S.THRUST], u[S.MOMENT], u[S.TAU]
    m_q, r, g = params.m_Q, params.r, params.g
    inertia_inv = ca.DM(np.linalg.inv(params.I_Q))
    inertia = ca.DM(params.I_Q)
    e_p = ca.DM(params.e_p)
    force_l, moment_d, tau_d, m_l, i_p = _disturbance_parts(d, params)
    m_total = m_q + m_l
    thrust_w = f * rotation_zyx_sym(phi)[:, 2]
    p_dot = ca.cross(omega, p)
    # the tension with L'' = 0, from the load's and the quadrotor's equations along p (p . p' = 0 on the sphere)
    along = ca.dot(p, force_l)
    tension_0 = m_l / m_total * (m_q / m_l * along + m_q * length * ca.dot(p_dot, p_dot) - ca.dot(p, thrust_w))
    body = (moment + moment_d - ca.cross(omega_b, inertia @ omega_b)
            - (i_p * length_dot / r) * ca.cross(omega_b, e_p))
    # [[I_p/r + r m_Q m_L / m, I_p e_p^T], [(I_p/r) e_p, I_Q]] [L''; Omega'] = [tau + tau_d + r T_0; body]
    axial = float(params.e_p @ np.linalg.solve(params.I_Q, params.e_p))
    schur = i_p / r + r * m_q * m_l / m_total - i_p**2 / r * axial
    length_ddot = (tau + tau_d + r * tension_0 - i_p * ca.dot(e_p, inertia_inv @ body)) / schur
    omega_b_dot = inertia_inv @ (body - (i_p / r) * length_ddot * e_p)
    tension = tension_0 - m_q * m_l / m_total * length_ddot
    load_acc_plus_g = (force_l - tension * p) / m_l
    omega_dot = (ca.cross(p, m_q / m_l * force_l - thrust_w) - 2.0 * m_q * length_dot * omega) / (m_q * length)
    xdot = ca.vertcat(
        x[S.V_L], p_dot, euler_rate_matrix_sym(phi) @ omega_b, load_acc_plus_g - g * ca.DM(S.E3), omega_dot,
        omega_b_dot, length_dot, length_ddot,
    )
    return xdot, tension


def check_exact_rotor(params: PhysicalParams) -> None:
    """Raise `ValueError` when the rotor's axial inertia does not fit in the body's (I_Q - I_p e_p e_p^T must be
    positive definite for `exact_rotor_accelerations`)."""
    rest = params.I_Q - params.I_p * np.outer(params.e_p, params.e_p)
    if np.linalg.eigvalsh(rest)[0] <= 0.0:
        raise ValueError(f"the exact rotor model needs I_Q - I_p e_p e_p^T positive definite (I_p = {params.I_p})")


def _model_expressions(x, u, d, params: PhysicalParams, dynamics: str, locked_pulley: bool = False):
    if dynamics not in MODEL_DYNAMICS:
        raise ValueError(f"unknown model dynamics {dynamics!r}; known: {', '.join(MODEL_DYNAMICS)}")
    if dynamics == "paper":
        return _accelerations(x, u, params, _term_signs((), ()), locked_pulley, d)
    if locked_pulley:
        raise ValueError("a locked pulley is only available with the paper's model")
    check_exact_rotor(params)
    return exact_rotor_accelerations(x, u, d, params)


def build_model_dynamics(params: PhysicalParams, dynamics: str = "paper", *, locked_pulley: bool = False
                         ) -> ca.Function:
    """CasADi Function ``f(x[20], u[5], d[7]) -> xdot[20]`` of the named model (`MODEL_DYNAMICS`), disturbed by d."""
    x, u, d = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU), ca.SX.sym("d", S.ND)
    xdot, _ = _model_expressions(x, u, d, params, dynamics, locked_pulley)
    return ca.Function("f", [x, u, d], [xdot], ["x", "u", "d"], ["xdot"])


def build_model_tension(params: PhysicalParams, dynamics: str = "paper", *, locked_pulley: bool = False
                        ) -> ca.Function:
    """CasADi Function ``tension(x, u, d) -> T`` (N) of the named model: T = -m_L p.(v_L' + g e3) + p.F_L."""
    x, u, d = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU), ca.SX.sym("d", S.ND)
    _, tension = _model_expressions(x, u, d, params, dynamics, locked_pulley)
    return ca.Function("tension", [x, u, d], [tension], ["x", "u", "d"], ["T"])


def build_dynamics(params: PhysicalParams, *, omit: Iterable[str] = (), flip: Iterable[str] = (),
                   locked_pulley: bool = False, dynamics: str = "paper") -> ca.Function:
    """CasADi Function ``f(x[20], u[5]) -> xdot[20]`` of the closed-form model (see `_accelerations`), or of
    ``dynamics="exact"`` (`exact_rotor_accelerations`), undisturbed.

    ``omit`` and ``flip`` name entries of `MODEL_TERMS` to drop or negate (ablations); the default is the paper's model.
    ``locked_pulley`` holds L fixed (see `_accelerations`).
    """
    x, u = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU)
    if dynamics == "paper":
        xdot, _ = _accelerations(x, u, params, _term_signs(omit, flip), locked_pulley)
    else:
        if omit or flip:
            raise ValueError("omit and flip apply to the paper's model only")
        xdot, _ = _model_expressions(x, u, ca.DM.zeros(S.ND), params, dynamics, locked_pulley)
    return ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])


def build_tension(params: PhysicalParams, locked_pulley: bool = False, dynamics: str = "paper") -> ca.Function:
    """CasADi Function ``tension(x, u) -> T`` (N): the cable tension of the model (see `_accelerations`, or
    `exact_rotor_accelerations` with ``dynamics="exact"``)."""
    x, u = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU)
    _, tension = _model_expressions(x, u, ca.DM.zeros(S.ND), params, dynamics, locked_pulley)
    return ca.Function("tension", [x, u], [tension], ["x", "u"], ["T"])


def _term_signs(omit: Iterable[str], flip: Iterable[str]) -> dict[str, float]:
    sign = dict.fromkeys(MODEL_TERMS, 1.0)
    for name, value in [(n, 0.0) for n in omit] + [(n, -1.0) for n in flip]:
        if name not in sign:
            raise ValueError(f"unknown model term {name!r}; known: {', '.join(MODEL_TERMS)}")
        sign[name] *= value
    return sign


class ClosedFormModel:
    """The closed-form model of one parameter set: CasADi functions built once, numpy evaluation on top."""

    def __init__(self, params: PhysicalParams, *, omit: Iterable[str] = (), flip: Iterable[str] = (),
                 locked_pulley: bool = False, dynamics: str = "paper") -> None:
        self.params = params
        self.locked_pulley = locked_pulley
        self.dynamics = dynamics
        self.f = build_dynamics(params, omit=omit, flip=flip, locked_pulley=locked_pulley, dynamics=dynamics)
        self.tension_function = build_tension(params, locked_pulley, dynamics)
        self._f_disturbed = None

    def xdot(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """State derivative (20,) at one state (20,) and input (5,), disturbed by ``d`` (7,) if given."""
        if d is None:
            return np.asarray(self.f(x, u)).ravel()
        if self._f_disturbed is None:
            self._f_disturbed = build_model_dynamics(self.params, self.dynamics, locked_pulley=self.locked_pulley)
        return np.asarray(self._f_disturbed(x, u, d)).ravel()

    def tension(self, x: np.ndarray, u: np.ndarray) -> float:
        """Cable tension (N) at one state and input."""
        return float(self.tension_function(x, u))


@functools.lru_cache(maxsize=16)
def closed_form_model(params: PhysicalParams) -> ClosedFormModel:
    """The `ClosedFormModel` of a parameter object, built on first use (cached per object)."""
    return ClosedFormModel(params)


def xdot(x: np.ndarray, u: np.ndarray, params: PhysicalParams) -> np.ndarray:
    """Numpy convenience: the state derivative (20,) of the closed-form model (see `_accelerations`)."""
    return closed_form_model(params).xdot(np.asarray(x, dtype=float), np.asarray(u, dtype=float))


def hover_input(params: PhysicalParams, dynamics: str = "paper", d: np.ndarray | None = None) -> np.ndarray:
    """Input that makes the load hanging still below a level quadrotor an exact equilibrium of the closed-form model
    (see `_accelerations`).

    f = (m_Q + m_L) g, tau = -m_L g r and M = tau e_p. The paper's u_des has M = 0, which the paper's attitude
    equation turns into a pitching acceleration -tau e_p / I_Q: the motor's reaction torque must be cancelled by the
    rotors. With ``dynamics="exact"`` (`exact_rotor_accelerations`) the reaction is internal and M = 0.

    ``d`` (9,): the equilibrium under the disturbance's parts that hanging straight down can balance (the offset-free
    MPC's target), with the load's mass m_L' = m_L exp(mu): the vertical load force F_z (f = (m_Q + m_L') g - F_z,
    T = m_L' g - F_z, tau = -r T - tau_d) and the body moment (M = tau e_p - M_d, or -M_d). A horizontal load force
    would swing the cable and has no such equilibrium; the pulley inertia (nu) does not enter.
    """
    if dynamics not in MODEL_DYNAMICS:
        raise ValueError(f"unknown model dynamics {dynamics!r}; known: {', '.join(MODEL_DYNAMICS)}")
    d = np.zeros(S.ND) if d is None else np.asarray(d, dtype=float)
    force_z = d[S.D_FORCE][2]
    load_mass = params.m_L * np.exp(d[S.D_LOAD_MASS])
    tension = load_mass * params.g - force_z
    tau = -params.r * tension - d[S.D_TORQUE]
    u = np.zeros(S.NU)
    u[S.THRUST] = (params.m_Q + load_mass) * params.g - force_z
    u[S.MOMENT] = (tau * params.e_p if dynamics == "paper" else 0.0) - d[S.D_MOMENT]
    u[S.TAU] = tau
    return u


def paper_hover_input(params: PhysicalParams) -> np.ndarray:
    """The paper's u_des = [(m_Q + m_L) g, 0, 0, 0, -m_L r g]: not an equilibrium of the paper's attitude equation
    (see `hover_input`)."""
    u = np.zeros(S.NU)
    u[S.THRUST] = params.m_total * params.g
    u[S.TAU] = -params.m_L * params.g * params.r
    return u


def rk4_step_function(f: ca.Function, dt: float, steps: int = 1, name: str = "F") -> ca.Function:
    """``F(x, u) -> x_next``: ``steps`` classic RK4 steps of ``f`` over ``dt`` (s) with u held constant.

    A disturbed ``f(x, u, d)`` gives ``F(x, u, d)``, d held constant too.
    """
    x, u = ca.SX.sym("x", f.size1_in(0)), ca.SX.sym("u", f.size1_in(1))
    extra = [ca.SX.sym(f.name_in(i), f.size1_in(i)) for i in range(2, f.n_in())]
    h = dt / steps
    x_next = x
    for _ in range(steps):
        k1 = f(x_next, u, *extra)
        k2 = f(x_next + h / 2 * k1, u, *extra)
        k3 = f(x_next + h / 2 * k2, u, *extra)
        k4 = f(x_next + h * k3, u, *extra)
        x_next = x_next + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(name, [x, u, *extra], [x_next], ["x", "u", *[f.name_in(i) for i in range(2, f.n_in())]],
                       ["x_next"])


class ModelIntegrator:
    """A model ``f(x, u, d)`` integrated like the closed-form plant: RK4 at ``step`` (s), per-step inputs."""

    def __init__(self, params: PhysicalParams, dynamics: str, step: float, *, locked_pulley: bool = False) -> None:
        self.step = float(step)
        f = build_model_dynamics(params, dynamics, locked_pulley=locked_pulley)
        self._one = rk4_step_function(f, self.step, 1, name="model_plant_step")
        self._accumulators: dict[int, ca.Function] = {}

    def states(self, x: np.ndarray, inputs: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The states (n, 20) after 1, ..., n = ``len(inputs)`` steps from ``x``, ``inputs[i]`` on step i, under the
        disturbance ``d`` (7,; default 0)."""
        n = len(inputs)
        d = np.zeros(S.ND) if d is None else np.asarray(d, dtype=float)
        if n not in self._accumulators:  # one per length (an interval, and its parts around an input latency)
            self._accumulators[n] = self._one.mapaccum(f"model_steps_{n}", n)
        return np.asarray(self._accumulators[n](x, np.asarray(inputs, dtype=float).T, np.repeat(d[:, None], n, 1))).T

    def advance(self, x: np.ndarray, inputs: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The state (20,) after ``len(inputs)`` steps (see `states`)."""
        return self.states(x, inputs, d)[-1] if len(inputs) else np.array(x, dtype=float)


def held_inputs(u: np.ndarray, previous: np.ndarray | None, latency_steps: int, substeps: int) -> np.ndarray:
    """The input (substeps, 5) on each plant step of an interval: ``previous`` for ``latency_steps``, then ``u``."""
    if not 0 <= latency_steps < substeps:
        raise ValueError(f"latency_steps must be in [0, {substeps}), got {latency_steps}")
    inputs = np.repeat(np.asarray(u, dtype=float)[None, :], substeps, axis=0)
    if latency_steps:
        if previous is None:
            raise ValueError("an input latency needs the previous input")
        inputs[:latency_steps] = previous
    return inputs
