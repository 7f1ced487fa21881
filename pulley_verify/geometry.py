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
#: m, margin for Drake's sphere-box and capsule-box signed distances coming out below the exact ones (sphere-box is
#: exact; capsule-box within about 2e-4, see DESIGN "Known pitfalls", and from above when GJK stops early).
DRAKE_DISTANCE_TOLERANCE = 2e-4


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


def plate_boxes(tunnels, thickness: float, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (lo, hi), each (n, plates, 3) m, of every tunnel's lower and upper plate at ``times`` (n,), as the
    verifier builds them: ``thickness`` thick on the side of each face away from the gap."""
    rows = []
    for tunnel in tunnels:
        rows.append(((tunnel.x[0], tunnel.y[0], tunnel.z[0] - thickness), (tunnel.x[1], tunnel.y[1], tunnel.z[0]),
                     tunnel.velocity))
        rows.append(((tunnel.x[0], tunnel.y[0], tunnel.z[1]), (tunnel.x[1], tunnel.y[1], tunnel.z[1] + thickness),
                     tunnel.velocity))
    lo, hi, velocity = (np.array([row[k] for row in rows], dtype=float).reshape(-1, 3) for k in range(3))
    shift = np.asarray(times, dtype=float)[:, None, None] * velocity[None]
    return lo[None] + shift, hi[None] + shift


def disc_distance_lower_bound(xs: np.ndarray, lo: np.ndarray, hi: np.ndarray, geometry) -> np.ndarray:
    """A lower bound (n,) m of the distance of the rotor disc (the cylinder of ``geometry``'s rotor span and height,
    tilted with the body) at states xs (n, 20) to its closest plate box (lo, hi: (n, P, 3), `plate_boxes`); 0 where
    the bound cannot exclude contact. The larger of the distance of the disc's exact axis-aligned bounding box
    (half-width r sqrt(1 - a_i^2) + h/2 |a_i| along axis i, a the disc's axis) and that of its bounding sphere: each
    set contains the disc, and a convex set's distance to a box never grows as the set grows."""
    x_q = S.quadrotor_position(xs)
    axis = _body_z(xs)
    radius, half = geometry.quadrotor_radius, 0.5 * geometry.quadrotor_height
    extent = radius * np.sqrt(np.maximum(1.0 - axis**2, 0.0)) + half * np.abs(axis)
    gaps = np.maximum(np.maximum(lo - (x_q + extent)[:, None, :], (x_q - extent)[:, None, :] - hi), 0.0)
    box = np.linalg.norm(gaps, axis=-1).min(axis=1)
    nearest = np.clip(x_q[:, None, :], lo, hi) - x_q[:, None, :]
    sphere = np.linalg.norm(nearest, axis=-1).min(axis=1) - np.hypot(radius, half)
    return np.maximum(box, np.maximum(sphere, 0.0))


def disc_cover_clearance_bound(xs: np.ndarray, tunnels: list[Tunnel], params: PhysicalParams,
                               times: np.ndarray | None = None) -> np.ndarray:
    """A certified bound (T,) m of the quadrotor's clearance as `verify` measures it, its capsule cover against the
    verifier's plates (VERIFY_PLATE_THICKNESS): `disc_distance_lower_bound` less DISC_COVER_TOLERANCE (the cover
    exceeds the disc by at most that) and DRAKE_DISTANCE_TOLERANCE (Drake's capsule-box distance may come out that
    much below the exact one). Where it is positive, so is Drake's distance of the cover at that sample; it is at most
    minus the two tolerances where contact cannot be excluded (no depth). Moving tunnels are placed at ``times``
    (zero when None); +inf with no tunnel."""
    xs = np.atleast_2d(xs)
    if not tunnels:
        return np.full(len(xs), np.inf)
    lo, hi = plate_boxes(tunnels, VERIFY_PLATE_THICKNESS, np.zeros(len(xs)) if times is None else times)
    return disc_distance_lower_bound(xs, lo, hi, params.geometry) - DISC_COVER_TOLERANCE - DRAKE_DISTANCE_TOLERANCE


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
