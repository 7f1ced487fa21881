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


def _accelerations(x, u, params: PhysicalParams, sign: dict[str, float], locked_pulley: bool = False):
    """Symbolic (xdot, tension) of the closed-form model, the paper's equations (1)-(6); ``sign[term]`` scales each
    optional term (1, 0 or -1). The tension is T = -m_L p.(v_L' + g e3), implied by (6).

    ``locked_pulley``: the cable length is held fixed (a brake takes the torque): L'' = 0 and the first row of (6)
    alone gives the load's acceleration, the suspended-load model of Sreenath et al. without a pulley.
    """
    p, phi, v_l = x[S.P], x[S.PHI], x[S.V_L]
    omega, omega_b, length, length_dot = x[S.OMEGA], x[S.OMEGA_B], x[S.L], x[S.LDOT]
    f, moment, tau = u[S.THRUST], u[S.MOMENT], u[S.TAU]
    m_q, m_l, r, i_p, g = params.m_Q, params.m_L, params.r, params.I_p, params.g
    inertia = ca.DM(params.I_Q)
    e_p = ca.DM(params.e_p)

    thrust_w = f * rotation_zyx_sym(phi)[:, 2]
    p_dot = ca.cross(omega, p)
    omega_dot = (-ca.cross(p, thrust_w) - sign["cable_coriolis"] * 2.0 * m_q * length_dot * omega) / (m_q * length)
    body_torque = (moment - sign["pulley_reaction"] * tau * e_p
                   - sign["quadrotor_gyroscopic"] * ca.cross(omega_b, inertia @ omega_b))
    omega_b_dot = ca.solve(inertia, body_torque)
    # (6) as the 4x4 system D [a; L''] = b with a = v_L' + g e3, solved exactly by block elimination: the (1,1) block
    # m I3 is inverted in closed form and L'' comes from its Schur complement
    # s = I_p / r + c m_Q (p . p) / m (> 0 for every p), with c the (2,1) coupling m_L r. CasADi's generic symbolic
    # solve (QR without pivoting) loses about 1e-10 absolute here, this loses nothing.
    m_total = m_q + m_l
    coupling = sign["pulley_inertia_coupling"] * m_l * r
    centripetal = sign["cable_centripetal"] * m_q * length * ca.dot(p_dot, p_dot)
    b_top = (ca.dot(p, thrust_w) - centripetal) * p
    b_bottom = tau
    schur = i_p / r + coupling * m_q * ca.dot(p, p) / m_total
    length_ddot = 0.0 * schur if locked_pulley else (b_bottom - coupling * ca.dot(p, b_top) / m_total) / schur
    load_acc_plus_g = (b_top + m_q * p * length_ddot) / m_total
    xdot = ca.vertcat(
        v_l, p_dot, euler_rate_matrix_sym(phi) @ omega_b, load_acc_plus_g - g * ca.DM(S.E3), omega_dot, omega_b_dot,
        length_dot, length_ddot,
    )
    tension = -m_l * ca.dot(p, load_acc_plus_g)
    return xdot, tension


def build_dynamics(params: PhysicalParams, *, omit: Iterable[str] = (), flip: Iterable[str] = (),
                   locked_pulley: bool = False) -> ca.Function:
    """CasADi Function ``f(x[20], u[5]) -> xdot[20]`` of the closed-form model (see `_accelerations`).

    ``omit`` and ``flip`` name entries of `MODEL_TERMS` to drop or negate (ablations); the default is the paper's model.
    ``locked_pulley`` holds L fixed (see `_accelerations`).
    """
    sign = _term_signs(omit, flip)
    x, u = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU)
    xdot, _ = _accelerations(x, u, params, sign, locked_pulley)
    return ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])


def build_tension(params: PhysicalParams, locked_pulley: bool = False) -> ca.Function:
    """CasADi Function ``tension(x, u) -> T`` (N): the cable tension of the model (see `_accelerations`)."""
    x, u = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU)
    _, tension = _accelerations(x, u, params, _term_signs((), ()), locked_pulley)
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
                 locked_pulley: bool = False) -> None:
        self.params = params
        self.locked_pulley = locked_pulley
        self.f = build_dynamics(params, omit=omit, flip=flip, locked_pulley=locked_pulley)
        self.tension_function = build_tension(params, locked_pulley)

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State derivative (20,) at one state (20,) and input (5,)."""
        return np.asarray(self.f(x, u)).ravel()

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


def hover_input(params: PhysicalParams) -> np.ndarray:
    """Input that makes the load hanging still below a level quadrotor an exact equilibrium of the closed-form model
    (see `_accelerations`).

    f = (m_Q + m_L) g, tau = -m_L g r and M = tau e_p. The paper's u_des has M = 0, which the paper's attitude
    equation turns into a pitching acceleration -tau e_p / I_Q: the motor's reaction torque must be cancelled by the
    rotors.
    """
    tau = -params.m_L * params.g * params.r
    u = np.zeros(S.NU)
    u[S.THRUST] = params.m_total * params.g
    u[S.MOMENT] = tau * params.e_p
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
    """``F(x, u) -> x_next``: ``steps`` classic RK4 steps of ``f`` over ``dt`` (s) with u held constant."""
    x, u = ca.SX.sym("x", f.size1_in(0)), ca.SX.sym("u", f.size1_in(1))
    h = dt / steps
    x_next = x
    for _ in range(steps):
        k1 = f(x_next, u)
        k2 = f(x_next + h / 2 * k1, u)
        k3 = f(x_next + h / 2 * k2, u)
        k4 = f(x_next + h * k3, u)
        x_next = x_next + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(name, [x, u], [x_next], ["x", "u"], ["x_next"])
