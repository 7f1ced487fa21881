"""Tunnel obstacles: the paper's plate potential (13)-(15) and the cost extensions that use tunnel geometry.

A tunnel is two horizontal plates (paper Fig. 2). Its geometry enters the CasADi functions as a *parameter*
vector of `TUNNEL_PARAMS` numbers per tunnel and shooting node, so a moved, appearing or changed tunnel needs no
rebuild: ``[x1, x2, y1, y2, z1, z2, active, L_short, lead, gamma]``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from pulley_verify import state as S
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Scenario, Tunnel

TUNNEL_PARAMS = 10
X1, X2, Y1, Y2, Z1, Z2, ACTIVE, L_SHORT, LEAD, GAMMA = range(TUNNEL_PARAMS)
#: Number of points along the cable where the potential is evaluated: x_sys^i = x_L - (i/10) L p, i = 0..10.
CABLE_POINTS = 11
#: The argument of the exponent in (13) is capped here: exp(-50) is 2e-22, and a diverged iterate cannot overflow.
_EXPONENT_CAP = 50.0


def cable_points_sym(x):
    """The 11 points x_sys^i = x_L - (i/10) L p (3 x 11, CasADi)."""
    x_l, p, length = x[S.X_L], x[S.P], x[S.L]
    return ca.horzcat(*[x_l - (i / (CABLE_POINTS - 1)) * length * p for i in range(CABLE_POINTS)])


def _soft_box_factor(coord, low, high, alpha: int, beta):
    """One footprint factor of lambda_Obs (see `plate_potential_sym`), exp(-((c - mid) / (width / beta))^alpha),
    written as a power of a square (alpha even)."""
    scaled_sq = ((coord - 0.5 * (low + high)) * beta / (high - low)) ** 2
    return ca.exp(-ca.fmin(scaled_sq ** (alpha // 2), _EXPONENT_CAP))


def plate_potential_sym(point, tunnel, z_plate, alpha: int, beta: float):
    """lambda_Obs of (13) for one plate at height ``z_plate`` of a tunnel parameter vector."""
    return (_soft_box_factor(point[0], tunnel[X1], tunnel[X2], alpha, beta)
            * _soft_box_factor(point[1], tunnel[Y1], tunnel[Y2], alpha, beta)
            * ca.exp(-ca.fmin(tunnel[GAMMA] * (point[2] - z_plate) ** 2, _EXPONENT_CAP)))


def tunnel_field_sym(point, tunnel, alpha: int, beta: float):
    """lambda of (14): the sum of the two plates' fields, times the tunnel's ``active`` flag."""
    return tunnel[ACTIVE] * (plate_potential_sym(point, tunnel, tunnel[Z1], alpha, beta)
                             + plate_potential_sym(point, tunnel, tunnel[Z2], alpha, beta))


#: Points on the quadrotor's rotor-disc rim (body +-x, +-y at the disc radius) added to Lambda in "extended" mode.
RIM_POINTS = 4


def rim_points_sym(x, radius: float):
    """The quadrotor's rim points x_Q +- radius R e_1, x_Q +- radius R e_2 (3 x 4, CasADi)."""
    from pulley_verify.dynamics import rotation_zyx_sym

    rotation = rotation_zyx_sym(x[S.PHI])
    centre = x[S.X_L] - x[S.L] * x[S.P]
    return ca.horzcat(*[centre + sign * radius * rotation[:, axis] for axis in (0, 1) for sign in (1.0, -1.0)])


def potential_vector_sym(x, tunnels: list, alpha: int, beta: float, rim_radius: float | None = None):
    """Lambda(x) of (15): the field of all tunnels at the 11 cable points, then (with ``rim_radius``) at the 4 rim
    points of the quadrotor, whose tilted rotor disc the cable points do not see."""
    points = cable_points_sym(x)
    if rim_radius is not None:
        points = ca.horzcat(points, rim_points_sym(x, rim_radius))
    values = []
    for i in range(points.shape[1]):
        values.append(sum((tunnel_field_sym(points[:, i], t, alpha, beta) for t in tunnels), ca.SX(0)))
    return ca.vertcat(*values)


def _logistic(z):
    return 0.5 * (1.0 + ca.tanh(0.5 * z))


def window_sym(load_position, tunnel, softness: float, lateral_margin: float, lag: float):
    """Smooth window (0..1) around a tunnel: 1 from `lead` before its entrance to `lag` after its exit, within its y
    extent widened by ``lateral_margin``; logistic edges of width ``softness`` (m)."""
    x, y = load_position[0], load_position[1]
    return tunnel[ACTIVE] * (_logistic((x - (tunnel[X1] - tunnel[LEAD])) / softness)
                             * _logistic(((tunnel[X2] + lag) - x) / softness)
                             * _logistic((y - (tunnel[Y1] - lateral_margin)) / softness)
                             * _logistic(((tunnel[Y2] + lateral_margin) - y) / softness))


def tunnel_parameters(scenario: Scenario, params: PhysicalParams, t: float, tunnels=None) -> np.ndarray:
    """Parameter vector (n_tunnels * TUNNEL_PARAMS) of the scenario's tunnels at time ``t`` (s)."""
    tunnels = scenario.tunnels if tunnels is None else tunnels
    out = np.zeros(len(tunnels) * TUNNEL_PARAMS)
    for j, tunnel in enumerate(tunnels):
        out[j * TUNNEL_PARAMS:(j + 1) * TUNNEL_PARAMS] = _one_tunnel(scenario, params, tunnel.at(t))
    return out


def short_cable_length(scenario: Scenario, params: PhysicalParams, tunnel: Tunnel) -> float:
    """L_ref inside a tunnel (m): the gap minus the load's and the quadrotor's half sizes and a clearance margin
    above and below, clipped to the tightened cable-length bounds."""
    geometry, bounds = params.geometry, scenario.bounds
    low = bounds.cable_length[0] + bounds.cable_length_tightening
    high = min(bounds.cable_length[1] - bounds.cable_length_tightening, scenario.goal_cable_length)
    free = (tunnel.gap - geometry.load_radius - 0.5 * geometry.quadrotor_height
            - 2.0 * scenario.cost.clearance_margin)
    return float(np.clip(free, low, max(low, high)))


def _one_tunnel(scenario: Scenario, params: PhysicalParams, tunnel: Tunnel) -> np.ndarray:
    cost, potential = scenario.cost, scenario.potential
    values = np.zeros(TUNNEL_PARAMS)
    values[[X1, X2]] = tunnel.x
    values[[Y1, Y2]] = tunnel.y
    values[[Z1, Z2]] = tunnel.z
    values[ACTIVE] = 1.0
    if cost.mode == "strict":
        values[L_SHORT] = scenario.goal_cable_length
        values[LEAD] = 0.0
        values[GAMMA] = potential.gamma
        return values
    length_short = short_cable_length(scenario, params, tunnel)
    values[L_SHORT] = length_short
    values[LEAD] = cost.window_lead + cost.window_lead_per_length * tunnel.length
    free_each_end = max(0.5 * (tunnel.gap - length_short), 1e-3)
    values[GAMMA] = max(potential.gamma, cost.potential_at_margin / free_each_end**2)
    return values


def crossing_penalty_sym(x, tunnel, alpha: int, beta: float, softness: float = 0.05):
    """Smooth indicator (0..1, per plate: 2,) that the cable spans a plate's height inside the plate's soft footprint.

    The point of the cable at the plate's height, c = x_L + s (x_Q - x_L) with s = (z_L - z_plate) / (z_L - z_Q),
    exists when 0 < s < 1; the penalty is bump(s) times the footprint factors of `plate_potential_sym` at c. It sees
    a plate that falls between two of the 11 points of `cable_points_sym`, which a thin plate and a long cable
    otherwise allow.
    """
    x_l, p, length = x[S.X_L], x[S.P], x[S.L]
    rise = ca.fmax(-length * p[2], 1e-3)  # z_Q - z_L (> 0 when the quadrotor is above the load)
    out = []
    for z_plate in (tunnel[Z1], tunnel[Z2]):
        s = (z_plate - x_l[2]) / rise
        point = x_l - s * length * p
        bump = _logistic(s / softness) * _logistic((1.0 - s) / softness)
        out.append(tunnel[ACTIVE] * bump * _soft_box_factor(point[0], tunnel[X1], tunnel[X2], alpha, beta)
                   * _soft_box_factor(point[1], tunnel[Y1], tunnel[Y2], alpha, beta))
    return ca.vertcat(*out)
