"""Clearances between the system's bodies and tunnel plates (numpy), for summaries: fast, exact for two bodies of
three.

Bodies: the load a sphere and the cable a segment (its radius subtracted), both exact; the quadrotor a disc (cylinder
of the rotor span) tilted with the body, sampled at 144 points of its rim and faces, so its clearance can come out
too large (by up to about 1 cm measured at random poses, where a plate's edge faces the inside of a face): it is
neither exact nor conservative, and no test judges a margin by it. `disc_cover_clearance_bound` is conservative: a
certified bound of the disc's clearance as the judge measures it (its capsule cover), by which `plan` certifies a
run collision-free. Plates are zero-thickness horizontal rectangles
unless a thickness is given. Drake's `SceneGraph` (`pulley_verify.multibody.scene`, used by `pulley-verify verify`
and `pulley_verify.verify.collisions`), whose rotor disc is covered by capsules (it can only read too small), is the
judge.
"""

from __future__ import annotations

import numpy as np

from pulley_verify import state as S
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Tunnel

BODIES = ("load", "cable", "quadrotor")
#: m: the largest amount by which the verifier's capsule cover of the rotor disc exceeds the disc (proven when the
#: cover is built, `pulley_verify.multibody.disc_cover`); `verify` judges the cover, not the disc.
DISC_COVER_TOLERANCE = 0.005
#: m: the thickness of a plate as `verify` builds it, its gap-facing face at the scenario's height.
VERIFY_PLATE_THICKNESS = 0.01


def _point_rectangle_distance(points: np.ndarray, x: tuple, y: tuple, z: float, half_thickness: float) -> np.ndarray:
    """Distance (T,) from points (T, 3) to the box [x] x [y] x [z -+ half_thickness]."""
    dx = np.maximum(np.maximum(x[0] - points[:, 0], points[:, 0] - x[1]), 0.0)
    dy = np.maximum(np.maximum(y[0] - points[:, 1], points[:, 1] - y[1]), 0.0)
    dz = np.maximum(np.abs(points[:, 2] - z) - half_thickness, 0.0)
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def _segment_rectangle_distance(a: np.ndarray, b: np.ndarray, x: tuple, y: tuple, z: float,
                                half_thickness: float, iterations: int = 64) -> np.ndarray:
    """Distance (T,) from segments a->b (T, 3) to a plate; 0 when a segment pierces it.

    The distance of the point a + s (b - a) to the (convex) plate is convex in s, so a golden-section search on
    [0, 1] finds its minimum: after 64 steps the bracket is 0.618^64 ~ 4e-14 of the segment, the distance exact to
    round-off (1-Lipschitz in the point).
    """
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    count = a.shape[0]
    lo, hi = np.zeros(count), np.ones(count)

    def at(s):
        return _point_rectangle_distance(a + s[:, None] * (b - a), x, y, z, half_thickness)

    s1, s2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = at(s1), at(s2)
    for _ in range(iterations):
        left = f1 <= f2  # the minimum lies in [lo, s2]
        hi = np.where(left, s2, hi)
        lo = np.where(left, lo, s1)
        s_new = np.where(left, hi - ratio * (hi - lo), lo + ratio * (hi - lo))
        f_new = at(s_new)
        s2, f2, s1, f1 = (np.where(left, s1, s_new), np.where(left, f1, f_new),
                          np.where(left, s_new, s2), np.where(left, f_new, f2))
    return np.minimum.reduce([f1, f2, at(np.zeros(count)), at(np.ones(count))])


def clearances(xs: np.ndarray, tunnels: list[Tunnel], params: PhysicalParams, times: np.ndarray | None = None,
               thickness: float = 0.0) -> dict[str, np.ndarray]:
    """Per body, the clearance (T,) in m (negative: penetration) of states ``xs`` (T, 20) to all plates.

    Moving tunnels are placed at ``times`` (T,). With no tunnel every clearance is +inf.
    """
    geometry = params.geometry
    xs = np.atleast_2d(xs)
    count = xs.shape[0]
    out = {name: np.full(count, np.inf) for name in BODIES}
    load = xs[:, S.X_L]
    quad = S.quadrotor_position(xs)
    body_z = _body_z(xs)
    for tunnel in tunnels:
        for plate in (0, 1):
            if times is None or not any(tunnel.velocity):
                shift = np.zeros((count, 3))
            else:  # move the bodies by minus the tunnel's displacement: the same relative geometry
                shift = np.asarray(tunnel.velocity)[None, :] * times[:, None]
            x_rng, y_rng, z = tunnel.x, tunnel.y, tunnel.z[plate]
            half = 0.5 * thickness
            out["load"] = np.minimum(out["load"], _point_rectangle_distance(load - shift, x_rng, y_rng, z, half)
                                     - geometry.load_radius)
            out["cable"] = np.minimum(out["cable"], _segment_rectangle_distance(
                load - shift, quad - shift, x_rng, y_rng, z, half) - geometry.cable_radius)
            out["quadrotor"] = np.minimum(out["quadrotor"], _disc_clearance(
                quad - shift, body_z, geometry.quadrotor_radius, geometry.quadrotor_height, x_rng, y_rng, z, half))
    return out


def _body_z(xs: np.ndarray) -> np.ndarray:
    """The quadrotor's body z axis (T, 3) in the world: the rotor disc's axis."""
    phi, theta, psi = xs[:, S.PHI.start], xs[:, S.PHI.start + 1], xs[:, S.PHI.start + 2]
    return np.stack([np.cos(psi) * np.sin(theta) * np.cos(phi) + np.sin(psi) * np.sin(phi),
                     np.sin(psi) * np.sin(theta) * np.cos(phi) - np.cos(psi) * np.sin(phi),
                     np.cos(theta) * np.cos(phi)], axis=1)


def disc_cover_clearance_bound(xs: np.ndarray, tunnels: list[Tunnel], params: PhysicalParams,
                               times: np.ndarray | None = None) -> np.ndarray:
    """A certified bound (T,) in m of the quadrotor's clearance as `verify` measures it (a lower bound where positive;
    at most -DISC_COVER_TOLERANCE where the box touches a plate, with no depth of penetration): the distance from the
    rotor disc's axis-aligned bounding box to each plate as the verifier builds it (VERIFY_PLATE_THICKNESS thick, on
    the side of its face away from the gap), less DISC_COVER_TOLERANCE. The box is exact for the tilted cylinder
    (half-extent r sqrt(1 - a_i^2) + h/2 |a_i| along axis i, a the disc's axis) and contains it, and the verifier's
    capsule cover exceeds the disc by at most the tolerance; so where this is positive, so is the distance Drake
    reports for the cover at that sample (Drake's capsule-box distance errs only upward). Moving tunnels are placed
    at ``times``; +inf with no tunnel."""
    geometry = params.geometry
    xs = np.atleast_2d(xs)
    axes = _body_z(xs)
    extent = (geometry.quadrotor_radius * np.sqrt(np.clip(1.0 - axes * axes, 0.0, 1.0))
              + 0.5 * geometry.quadrotor_height * np.abs(axes))
    bound = np.full(xs.shape[0], np.inf)
    for tunnel in tunnels:
        centres = S.quadrotor_position(xs)
        if times is not None and any(tunnel.velocity):
            centres = centres - np.asarray(tunnel.velocity)[None, :] * times[:, None]
        for plate, away in ((0, -1.0), (1, 1.0)):  # the lower plate below its face, the upper above
            face, back = tunnel.z[plate], tunnel.z[plate] + away * VERIFY_PLATE_THICKNESS
            low = np.array([tunnel.x[0], tunnel.y[0], min(face, back)])
            high = np.array([tunnel.x[1], tunnel.y[1], max(face, back)])
            gap = np.maximum(0.0, np.maximum(centres - extent - high, low - centres - extent))
            bound = np.minimum(bound, np.linalg.norm(gap, axis=1))
    return bound - DISC_COVER_TOLERANCE


def _disc_clearance(centres: np.ndarray, axes: np.ndarray, radius: float, height: float, x: tuple, y: tuple,
                    z: float, half_thickness: float) -> np.ndarray:
    """Sampled clearance of a tilted disc (cylinder) to a plate: the smallest distance of 144 points of its rim, a
    middle ring and the centres of its two faces. An upper bound of the true clearance (the true closest point may
    lie between samples), by up to about 1 cm: not conservative."""
    best = np.full(centres.shape[0], np.inf)
    ref = np.where(np.abs(axes[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(axes, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axes, e1)
    for angle in np.linspace(0.0, 2 * np.pi, 24, endpoint=False):
        for rad in (radius, 0.5 * radius, 0.0):
            for side in (-0.5, 0.5):
                point = centres + rad * (np.cos(angle) * e1 + np.sin(angle) * e2) + side * height * axes
                best = np.minimum(best, _point_rectangle_distance(point, x, y, z, half_thickness))
    return best


def smallest_vertical_extent(params: PhysicalParams, bounds) -> float:
    """The system's smallest vertical extent (m): the height from the load sphere's bottom to the rotor disc's top
    with the cable hanging straight down at the shortest length the OCP allows at its nodes (`bounds.cable_length[0]`
    plus `bounds.cable_length_tightening`) and the quadrotor level: r_L + L_min + h/2. A tunnel whose gap is below
    this cannot be passed between its plates; ``bounds`` is a `pulley_verify.scenario.Bounds`."""
    geometry = params.geometry
    shortest = bounds.cable_length[0] + bounds.cable_length_tightening
    return float(geometry.load_radius + shortest + 0.5 * geometry.quadrotor_height)
