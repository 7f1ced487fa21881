"""Exact clearances between the system's bodies and tunnel plates (numpy), for summaries and tests.

Bodies: the load a sphere, the cable a segment (its radius subtracted), the quadrotor a disc (cylinder of the
rotor span) tilted with the body. Plates are zero-thickness horizontal rectangles unless a thickness is given.
Drake's `SceneGraph` (pulley_verify.verify) is the independent judge; this module is the fast reference.
"""

from __future__ import annotations

import numpy as np

from pulley_verify import state as S
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Tunnel

BODIES = ("load", "cable", "quadrotor")


def _point_rectangle_distance(points: np.ndarray, x: tuple, y: tuple, z: float, half_thickness: float) -> np.ndarray:
    """Distance (T,) from points (T, 3) to the box [x] x [y] x [z -+ half_thickness]."""
    dx = np.maximum(np.maximum(x[0] - points[:, 0], points[:, 0] - x[1]), 0.0)
    dy = np.maximum(np.maximum(y[0] - points[:, 1], points[:, 1] - y[1]), 0.0)
    dz = np.maximum(np.abs(points[:, 2] - z) - half_thickness, 0.0)
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def _segment_rectangle_distance(a: np.ndarray, b: np.ndarray, x: tuple, y: tuple, z: float,
                                half_thickness: float, samples: int = 41) -> np.ndarray:
    """Distance (T,) from segments a->b (T, 3) to a plate; 0 when a segment pierces it."""
    s = np.linspace(0.0, 1.0, samples)
    best = np.full(a.shape[0], np.inf)
    for si in s:
        best = np.minimum(best, _point_rectangle_distance(a + si * (b - a), x, y, z, half_thickness))
    # a segment crossing the plate's plane inside its footprint pierces it
    da, db = a[:, 2] - z, b[:, 2] - z
    crossing = da * db < 0
    if np.any(crossing):
        frac = np.where(crossing, da / np.where(crossing, da - db, 1.0), 0.0)
        hit = a + frac[:, None] * (b - a)
        inside = (crossing & (hit[:, 0] >= x[0]) & (hit[:, 0] <= x[1]) & (hit[:, 1] >= y[0]) & (hit[:, 1] <= y[1]))
        best = np.where(inside, 0.0, best)
    return best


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
    phi, theta = xs[:, S.PHI.start], xs[:, S.PHI.start + 1]
    body_z = np.stack([np.cos(xs[:, S.PHI.start + 2]) * np.sin(theta) * np.cos(phi)
                       + np.sin(xs[:, S.PHI.start + 2]) * np.sin(phi),
                       np.sin(xs[:, S.PHI.start + 2]) * np.sin(theta) * np.cos(phi)
                       - np.cos(xs[:, S.PHI.start + 2]) * np.sin(phi),
                       np.cos(theta) * np.cos(phi)], axis=1)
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


def _disc_clearance(centres: np.ndarray, axes: np.ndarray, radius: float, height: float, x: tuple, y: tuple,
                    z: float, half_thickness: float) -> np.ndarray:
    """Conservative clearance of a tilted disc (cylinder) to a plate: the rim and faces sampled densely."""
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
