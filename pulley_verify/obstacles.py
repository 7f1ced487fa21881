"""Tunnel obstacles: the paper's plate potential (13)-(15) ("strict" mode) and the constraint rows of the
"extended" mode, plus the geometric decision whether a tunnel can be passed at all.

A tunnel is two horizontal plates (paper Fig. 2). Its geometry enters the CasADi functions as a *parameter*
vector of `TUNNEL_PARAMS` numbers per tunnel and shooting node, so a moved tunnel needs no rebuild:
``[x1, x2, y1, y2, z1, z2, active, gamma, blocked, n_x, n_y]`` (gamma: of (13), "strict"; blocked, n: a tunnel
that cannot be passed and the outward normal of its footprint face on the vehicle's side).

Constraint rows (docs/obstacles.md). The free space between a tunnel's plates is a convex slab; if the load and the
quadrotor both lie in it, so does the cable between them. So `ROWS_PER_TUNNEL` rows per tunnel at a state keep the
system in the slab: the load sphere's bottom above the lower plate and its top below the upper, and the tilted rotor
disc's top below the upper plate and its bottom above the lower, each bounded by four smooth rows (the square around
the disc's circle of tilt directions, `disc_rim_heights_sym`), all with a margin. They are weighted by a smooth
"load, cable midpoint or quadrotor inside the widened footprint" factor, frozen at the linearization point: no
travel direction, any number of tunnels, approach from any side. A blocked tunnel's rows are instead a keep-out
half-space on the vehicle's side (`decide_passages`).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from pulley_verify import state as S
from pulley_verify.dynamics import rotation_zyx_sym
from pulley_verify.geometry import smallest_vertical_extent
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Scenario, Tunnel

TUNNEL_PARAMS = 11
X1, X2, Y1, Y2, Z1, Z2, ACTIVE, GAMMA, BLOCKED, NORMAL_X, NORMAL_Y = range(TUNNEL_PARAMS)
#: Number of points along the cable where the potential is evaluated: x_sys^i = x_L - (i/10) L p, i = 0..10.
CABLE_POINTS = 11
#: Signs (s_a, s_b) of the four supporting lines s_a a + s_b b of |a| + |b| >= sqrt(a^2 + b^2) (`disc_rim_heights_sym`).
_SQUARE_SIGNS = ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))
#: Rows per tunnel at one state: load bottom, load top, four disc-top and four disc-bottom rows (or the keep-out rows
#: if blocked, padded with met constants).
ROWS_PER_TUNNEL = 2 + 2 * len(_SQUARE_SIGNS)
#: The argument of the exponent in (13) is capped here: exp(-50) is 2e-22, and a diverged iterate cannot overflow.
_EXPONENT_CAP = 50.0
#: Edge widths of the footprint weight inside the widening: the weight is >= 0.98 per edge at the plates' edge.
_EDGE_WIDTHS = 4.0
#: m: a slab row away from a tunnel reads -INACTIVE_ROW (strictly met, so its multiplier is zero and unique):
#: row = w slab - (1 - w) INACTIVE_ROW, i.e. slab <= INACTIVE_ROW (1 - w) / w (0.2 mm at the plates' edge)
INACTIVE_ROW = 0.01


# --- the paper's potential (13)-(15), "strict" mode -------------------------------------------------------------

def cable_points_sym(x):
    """The 11 points x_sys^i = x_L - (i/10) L p of Lambda (see `potential_vector_sym`), 3 x 11 (CasADi)."""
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


def potential_vector_sym(x, tunnels: list, alpha: int, beta: float):
    """Lambda(x) of (15): the field of all tunnels at the 11 cable points (11,)."""
    points = cable_points_sym(x)
    return ca.vertcat(*[sum((tunnel_field_sym(points[:, i], t, alpha, beta) for t in tunnels), ca.SX(0))
                        for i in range(CABLE_POINTS)])


# --- constraint rows, "extended" mode ---------------------------------------------------------------------------

def _logistic(z):
    return 0.5 * (1.0 + ca.tanh(0.5 * z))


def quadrotor_position_sym(x):
    """x_Q = x_L - L p (3,)."""
    return x[S.X_L] - x[S.L] * x[S.P]


def quadrotor_velocity_sym(x):
    """v_Q = v_L - L' p - L (omega x p) (3,), the derivative of x_Q."""
    return x[S.V_L] - x[S.LDOT] * x[S.P] - x[S.L] * ca.cross(x[S.OMEGA], x[S.P])


def footprint_widening_sym(x, quadrotor_radius: float, edge: float, half_interval: float):
    """W (m): how far a tunnel's footprint is widened at state ``x``: the rotor disc's radius (the quadrotor's centre
    that far from the footprint can already be over a plate), `_EDGE_WIDTHS` logistic edges, and the horizontal
    distance the faster of load and quadrotor covers in ``half_interval`` (s) at its current speed (a body between
    two row samples is within that of one of them)."""
    v_l, v_q = x[S.V_L], quadrotor_velocity_sym(x)
    speed_sq = ca.fmax(v_l[0] ** 2 + v_l[1] ** 2, v_q[0] ** 2 + v_q[1] ** 2)
    return quadrotor_radius + _EDGE_WIDTHS * edge + half_interval * ca.sqrt(speed_sq + 1e-12)


def footprint_factor_sym(point, tunnel, widening, edge: float):
    """Smooth indicator (0..1) that a point's (x, y) lies in the tunnel's footprint widened by ``widening`` (m)."""
    return (_logistic((point[0] - (tunnel[X1] - widening)) / edge)
            * _logistic(((tunnel[X2] + widening) - point[0]) / edge)
            * _logistic((point[1] - (tunnel[Y1] - widening)) / edge)
            * _logistic(((tunnel[Y2] + widening) - point[1]) / edge))


def footprint_weight_sym(x, tunnel, widening, edge: float):
    """w = 1 - (1 - f_L)(1 - f_C)(1 - f_Q): load, cable midpoint or quadrotor inside the widened footprint."""
    quad = quadrotor_position_sym(x)
    points = (x[S.X_L], 0.5 * (x[S.X_L] + quad), quad)
    outside = ca.SX(1)
    for point in points:
        outside = outside * (1.0 - footprint_factor_sym(point, tunnel, widening, edge))
    return tunnel[ACTIVE] * (1.0 - outside)


def disc_rim_heights_sym(phi_theta_psi, radius: float, height: float):
    """Four heights (m, above the disc's centre) whose largest bounds the tilted disc's top from above:
    R (s_a R31 + s_b R32) + (h/2) R33 for the signs of `_SQUARE_SIGNS` (R the body-to-world rotation, row 3). The
    disc's true half extent is R sqrt(R31^2 + R32^2) + (h/2) R33 (the rim's highest point plus half the height along
    the body axis); the maximum of the four is R (|R31| + |R32|) + (h/2) R33, the square around that circle: never
    below it, exact for a tilt about one body axis alone, at most 1.414 x the tilt term otherwise. Each is smooth
    (linear in R's entries), so its linearization is accurate at a level iterate. The Euclidean norm, however
    smoothed, is flat there (curvature R / eps): a QP linearized at a level plan tilts the disc without seeing it,
    and a plan then "meets" its rows while missing them by centimetres (docs/obstacles.md)."""
    row = rotation_zyx_sym(phi_theta_psi)[2, :]
    return ca.vertcat(*[radius * (sa * row[0] + sb * row[1]) + 0.5 * height * row[2] for sa, sb in _SQUARE_SIGNS])


def slab_rows_sym(x, tunnel, load_radius: float, quadrotor_radius: float, quadrotor_height: float,
                  margin: float, backoff=(0.0, 0.0)):
    """The slab rows (m, <= 0 when met) at state ``x``: z1 + m_L - (z_L - r_L), (z_L + r_L) - (z2 - m_L), then four
    disc-top rows z_Q + rim_i - (z2 - m_Q) and four disc-bottom rows z1 + m_Q - (z_Q - rim_i)
    (`disc_rim_heights_sym`), where m_L and m_Q are ``margin`` plus the load's and the quadrotor's ``backoff`` (m,
    numbers or symbols: the tightening for the uncertainty of the estimated heights)."""
    z_load = x[S.X_L][2]
    z_quad = quadrotor_position_sym(x)[2]
    rims = disc_rim_heights_sym(x[S.PHI], quadrotor_radius, quadrotor_height)
    load_margin, quad_margin = margin + backoff[0], margin + backoff[1]
    return ca.vertcat(tunnel[Z1] + load_margin - (z_load - load_radius),
                      (z_load + load_radius) - (tunnel[Z2] - load_margin),
                      (z_quad + rims) - (tunnel[Z2] - quad_margin), tunnel[Z1] + quad_margin - (z_quad - rims))


def keep_out_rows_sym(x, tunnel, load_radius: float, quadrotor_radius: float, stop_distance: float):
    """Four rows (m, <= 0 when met) keeping load, cable midpoint and quadrotor disc in the half-space
    n . q >= h(n) + stop_distance + radius, h(n) the support of the tunnel's footprint in the direction n."""
    normal = ca.vertcat(tunnel[NORMAL_X], tunnel[NORMAL_Y])
    support = (ca.fmax(normal[0] * tunnel[X1], normal[0] * tunnel[X2])
               + ca.fmax(normal[1] * tunnel[Y1], normal[1] * tunnel[Y2]))
    quad = quadrotor_position_sym(x)
    offset = support + stop_distance
    rows = [offset + radius - ca.dot(normal, point[:2]) for point, radius in (
        (x[S.X_L], load_radius), (0.5 * (x[S.X_L] + quad), 0.0), (quad, quadrotor_radius))]
    return ca.vertcat(*rows, -stop_distance * ca.DM.ones(ROWS_PER_TUNNEL - len(rows)))


def tunnel_rows_sym(x, tunnel, weight, params: PhysicalParams, margin: float, stop_distance: float,
                    backoff=(0.0, 0.0)):
    """The `ROWS_PER_TUNNEL` rows of one tunnel at ``x``: for a passable tunnel the slab rows (`slab_rows_sym`, with
    the load's and the quadrotor's ``backoff``) blended by the frozen footprint ``weight`` w with a strictly met
    constant, w slab - (1 - w) `INACTIVE_ROW`; for a blocked one (``blocked`` is 0 or 1) the keep-out rows."""
    g = params.geometry
    slab = slab_rows_sym(x, tunnel, g.load_radius, g.quadrotor_radius, g.quadrotor_height, margin, backoff)
    keep_out = keep_out_rows_sym(x, tunnel, g.load_radius, g.quadrotor_radius, stop_distance)
    blocked = tunnel[BLOCKED]
    passable = weight * slab - (1.0 - weight) * INACTIVE_ROW
    return tunnel[ACTIVE] * ((1.0 - blocked) * passable + blocked * keep_out)


# --- can a tunnel be passed? -------------------------------------------------------------------------------------

#: Outward normals of a footprint's four faces (-x, +x, -y, +y).
_FACE_NORMALS = ((-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0))


@dataclass(frozen=True)
class Passage:
    """Whether tunnel ``index`` can be passed, decided by geometry before the run."""

    index: int
    gap: float  #: m
    extent: float  #: m, the system's smallest vertical extent (`geometry.smallest_vertical_extent`)
    margin: float  #: m, [constraints] margin: the rows keep it from each plate
    blocked: bool  #: gap < extent + 2 margin: the rows cannot be met with the system level and the cable vertical
    normal: tuple[float, float]  #: outward normal of the footprint face on the start's side (keep-out side)
    why: str = ""  #: set when blocked during the run because its rows could not be met (`Transcription.block`)

    @property
    def reason(self) -> str:
        if self.why:
            return f"tunnel {self.index} {self.why}"
        return (f"tunnel {self.index} gap {self.gap:.3g} m below the system's {self.extent:.3g} m extent "
                f"plus 2 x {self.margin:.3g} m margin")


def face_toward(tunnel: Tunnel, point: np.ndarray) -> tuple[float, float]:
    """The outward normal of the tunnel footprint's face that ``point`` (m) lies furthest outside of."""
    q = np.asarray(point, dtype=float)
    distances = (tunnel.x[0] - q[0], q[0] - tunnel.x[1], tunnel.y[0] - q[1], q[1] - tunnel.y[1])
    return _FACE_NORMALS[int(np.argmax(distances))]


def decide_passages(scenario: Scenario, params: PhysicalParams) -> tuple[Passage, ...]:
    """For each tunnel (at t = 0), whether its gap admits the system: blocked when the gap is below the smallest
    vertical extent plus twice the rows' margin, where the rows cannot be met even with the system level and its
    cable vertical at its shortest (strict mode: never, the paper's question)."""
    extent = smallest_vertical_extent(params, scenario.bounds)
    margin = scenario.constraints.margin
    out = []
    for j, tunnel in enumerate(scenario.tunnels):
        # 1e-9 m: a gap written as 1.64 - 1.36 is 0.27999999999999997
        blocked = scenario.cost.mode == "extended" and tunnel.gap < extent + 2.0 * margin - 1e-9
        out.append(Passage(index=j, gap=tunnel.gap, extent=extent, margin=margin, blocked=blocked,
                           normal=face_toward(tunnel, scenario.start_load_position)))
    return tuple(out)


def stop_point(scenario: Scenario, params: PhysicalParams, passages: tuple[Passage, ...]) -> np.ndarray:
    """The goal (m), moved onto the allowed side of every blocked tunnel's keep-out plane with the quadrotor's radius
    and another ``stop_distance`` to spare: where the vehicle stops in front of a tunnel it cannot pass."""
    goal = np.array(scenario.goal_load_position, dtype=float)
    spare = scenario.constraints.stop_distance
    for _ in range(4):  # a few rounds of projection onto the (axis-aligned) half-spaces
        for passage in passages:
            if not passage.blocked:
                continue
            tunnel = scenario.tunnels[passage.index]
            n = np.array(passage.normal)
            support = max(n[0] * tunnel.x[0], n[0] * tunnel.x[1]) + max(n[1] * tunnel.y[0], n[1] * tunnel.y[1])
            wanted = support + 2.0 * spare + params.geometry.quadrotor_radius
            short = wanted - float(n @ goal[:2])
            if short > 0:
                goal[:2] += short * n
    return goal


def tunnel_parameters(scenario: Scenario, params: PhysicalParams, t: float, tunnels=None,
                      passages: tuple[Passage, ...] | None = None) -> np.ndarray:
    """Parameter vector (n_tunnels * TUNNEL_PARAMS) of the scenario's tunnels at time ``t`` (s)."""
    tunnels = scenario.tunnels if tunnels is None else tunnels
    passages = decide_passages(scenario, params) if passages is None else passages
    out = np.zeros(len(tunnels) * TUNNEL_PARAMS)
    for j, tunnel in enumerate(tunnels):
        moved = tunnel.at(t)
        values = out[j * TUNNEL_PARAMS:(j + 1) * TUNNEL_PARAMS]
        values[[X1, X2]] = moved.x
        values[[Y1, Y2]] = moved.y
        values[[Z1, Z2]] = moved.z
        values[ACTIVE] = 1.0
        values[GAMMA] = scenario.potential.gamma
        values[BLOCKED] = float(passages[j].blocked)
        values[[NORMAL_X, NORMAL_Y]] = passages[j].normal
    return out
