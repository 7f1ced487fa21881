"""The cost (12) as least-squares residuals, one named function per term (CasADi SX); their sum is assembled (and
cites (12)) in `pulley_verify.ocp.transcription.Transcription._stage_residual`.

J = sum_k 1/2 |r_k|^2 + 1/2 |r_N|^2: each residual block is the square root of its weight times a deviation, so
the Gauss-Newton Hessian J^T J is exact for the quadratic terms. (12) is J1 + J2 with
J1 = sum_k |x_k - x_des|^2_Q1 + |u_k - u_des|^2_R + |x_N - x_des|^2_L and J2 = sum_k Q2 Lambda(x_k) (15).

Terms and the modes that use them ("strict": the paper's (12) exactly; "extended": obstacles and tension are
constraint rows, `pulley_verify.obstacles`, and the cost keeps only the tracking terms):

| function | equation | strict | extended |
|---|---|---|---|
| `load_position_residual` | (12), Q1 on x_L | yes | with `pseudo_huber_scale` |
| `pseudo_huber_scale` | extension of (12) | no | yes |
| `state_residual` | (12), Q1 on p, Phi, v_L, omega, Omega, L, Ldot | yes | yes |
| `input_residual` | (12), R on u - u_des | yes | yes (u_des the exact hover equilibrium) |
| `potential_residual` | (12) J2 with (13)-(15) | yes | no |
| `terminal_residual` | (12), L = terminal_factor x Q1 | yes | yes |
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from pulley_verify import obstacles as ob
from pulley_verify import state as S
from pulley_verify.scenario import Potential, Weights


def pseudo_huber_scale(error, delta: float):
    """Extension of the paper's J1: the factor s(e) = sqrt(2 / (1 + sqrt(1 + |e|^2 / delta^2))) with which |s e|^2
    equals the pseudo-Huber 2 delta^2 (sqrt(1 + |e|^2 / delta^2) - 1): quadratic near the goal, linear beyond
    ``delta`` (m)."""
    rho = ca.dot(error, error)
    return ca.sqrt(2.0 / (1.0 + ca.sqrt(1.0 + rho / delta**2)))


def load_position_residual(x, x_des, weights: Weights, huber_delta: float | None = None):
    """J1's Q1 block on the load position: sqrt(w) (x_L - x_L,des), shape (3,), pseudo-Huber scaled when
    ``huber_delta``."""
    error = x[S.X_L] - x_des[S.X_L]
    if huber_delta is not None:
        error = error * pseudo_huber_scale(error, huber_delta)
    return np.sqrt(weights.load_position) * error


def state_residual(x, x_des, weights: Weights):
    """J1's Q1 blocks on the rest of the state: p - p_des, Phi - Phi_des, v_L, omega, Omega, L - L_des, Ldot,
    shape (17,)."""
    w = weights
    return ca.vertcat(
        np.sqrt(w.cable_direction) * (x[S.P] - x_des[S.P]),
        np.sqrt(w.attitude) * (x[S.PHI] - x_des[S.PHI]),
        np.sqrt(w.load_velocity) * x[S.V_L],
        np.sqrt(w.cable_rate) * x[S.OMEGA],
        np.sqrt(w.body_rate) * x[S.OMEGA_B],
        np.sqrt(w.cable_length) * (x[S.L] - x_des[S.L]),
        np.sqrt(w.cable_length_rate) * x[S.LDOT],
    )


def input_residual(u, u_des, weights: Weights):
    """J1's R block on the input: sqrt(R) (u - u_des), shape (5,), R = diag(thrust, moment x 3, pulley_torque)."""
    w = weights
    return np.sqrt([w.thrust, w.moment, w.moment, w.moment, w.pulley_torque]) * (u - u_des)


def potential_residual(x, tunnels: list, potential: Potential, weights: Weights):
    """J2 = Q2 Lambda(x), Lambda the potential of `obstacles.potential_vector_sym`: sqrt(Q2) Lambda, shape (11,),
    zero with no tunnel."""
    if not tunnels:
        return ca.SX.zeros(ob.CABLE_POINTS)
    return np.sqrt(weights.obstacle) * ob.potential_vector_sym(x, tunnels, potential.alpha, potential.beta)


def terminal_residual(x, x_des, weights: Weights, huber_delta: float | None = None):
    """J1's terminal cost L = terminal_factor x Q1: sqrt(factor) [position; state] residuals, shape (20,)."""
    return np.sqrt(weights.terminal_factor) * ca.vertcat(load_position_residual(x, x_des, weights, huber_delta),
                                                         state_residual(x, x_des, weights))
