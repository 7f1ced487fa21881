"""Bounds (numpy, vectorized over samples) of the Drake signed distances of `pulley_verify.multibody.scene`.

``lower`` is certified: at every sample and for every body, Drake's distance of that body's geometry to its closest
plate is at least ``lower``, so `pulley_verify.verify.collisions` may skip a sample on it. ``upper`` is an upper
bound of the exact distance of that geometry; it only orders the work (which samples to ask Drake first, how large a
max_distance to query with) and never settles a decision, because Drake's capsule-box distance (GJK) can come out
above the exact one (measured up to 1.2 mm at a capsule's end; GJK's estimate approaches the distance from above,
so it does not come out below it by more than its tolerance). Each bound is a theorem about the scene's geometry,
widened by `DRAKE_DISTANCE_TOLERANCE`:

- load (sphere): the exact signed distance of its centre to the box, minus its radius (lower and upper);
- cable (its capsule chain, which covers the segment x_Q -> x_L, overhanging a short cable by up to (s - L) / 2):
  lower: the exact segment-box distance (convex piecewise quadratic, minimised exactly) minus radius and overhang;
  upper: the same minus the radius (a ball about any point of the segment lies in one capsule);
- quadrotor (the capsule cover of the rotor disc, within ``quadrotor_tolerance`` of it and containing it): lower:
  the larger of the distance between the disc's exact axis-aligned bounding box and the plate and the distance of
  the disc's bounding sphere, minus the tolerance; upper: the smallest signed distance of three points of the disc
  facing each plate.

A lower bound that would need the depth of a penetration is -inf (Drake is then always asked). The signed distance
of a convex set to a box never decreases when the set shrinks, which makes each step above safe.
"""

from __future__ import annotations

import numpy as np

from pulley_verify import state as S
from pulley_verify.geometry import BODIES, DRAKE_DISTANCE_TOLERANCE, disc_distance_lower_bound, plate_boxes

__all__ = ["DRAKE_DISTANCE_TOLERANCE", "distance_bounds", "plate_boxes", "point_box_signed_distance",
           "segment_box_distance"]


def point_box_signed_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance (m; negative inside) of points (..., 3) to boxes [lo, hi] (..., 3), broadcast."""
    below, above = lo - points, points - hi
    outside = np.linalg.norm(np.maximum(np.maximum(below, above), 0.0), axis=-1)
    inside = np.minimum(np.max(np.maximum(below, above), axis=-1), 0.0)
    return outside + inside


def segment_box_distance(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Exact distance (m, 0 when they meet) of segments a -> b (n, 3) to boxes [lo, hi] (n, P, 3), (n, P).

    The squared distance of a + s (b - a) to the box is a convex piecewise quadratic in s, its pieces split where a
    coordinate crosses a face; on each piece the minimiser is closed-form, so the minimum over [0, 1] is exact.
    """
    a, d = a[:, None, None, :], (b - a)[:, None, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        crossings = np.concatenate([(lo[:, :, None] - a) / d, (hi[:, :, None] - a) / d], axis=-1)[:, :, 0]
    crossings = np.where(np.isfinite(crossings), np.clip(crossings, 0.0, 1.0), 0.0)
    knots = np.sort(np.concatenate([np.zeros((*crossings.shape[:-1], 1)), crossings,
                                    np.ones((*crossings.shape[:-1], 1))], axis=-1), axis=-1)  # (n, P, 8)
    left, right = knots[..., :-1], knots[..., 1:]
    mid = 0.5 * (left + right)[..., None]  # (n, P, 7, 1)
    lo4, hi4 = lo[:, :, None, :], hi[:, :, None, :]
    point = a + mid * d
    target = np.where(point < lo4, lo4, np.where(point > hi4, hi4, np.nan))  # the face each coordinate is beyond
    active = ~np.isnan(target)
    gap = np.where(active, a - np.nan_to_num(target), 0.0)
    slope = np.where(active, d, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        best = -np.sum(slope * gap, axis=-1) / np.sum(slope * slope, axis=-1)
    s = np.clip(np.where(np.isfinite(best), best, mid[..., 0]), left, right)[..., None]
    closest = a + s * d
    squared = np.sum(np.maximum(np.maximum(lo4 - closest, closest - hi4), 0.0) ** 2, axis=-1)
    return np.sqrt(squared.min(axis=-1))


def distance_bounds(xs: np.ndarray, times: np.ndarray, scene) -> tuple[dict, dict]:
    """Per body, (lower, upper) bounds (n,) m of the Drake distance to its closest plate of ``scene`` (a
    `pulley_verify.multibody.scene.Scene`) at states xs (n, 20) and times (n,)."""
    xs = np.atleast_2d(xs)
    n = len(xs)
    if not scene.tunnels:
        return ({b: np.full(n, np.inf) for b in BODIES}, {b: np.full(n, np.inf) for b in BODIES})
    g, eps = scene.geometry, DRAKE_DISTANCE_TOLERANCE
    lo, hi = plate_boxes(scene.tunnels, scene.plate_thickness, times)
    x_l, x_q = xs[:, S.X_L], S.quadrotor_position(xs)
    lower, upper = {}, {}
    load = point_box_signed_distance(x_l[:, None, :], lo, hi).min(axis=1) - g.load_radius
    lower["load"] = np.where(load > 0.0, load - eps, -np.inf)
    upper["load"] = load + eps
    segment = segment_box_distance(x_q, x_l, lo, hi).min(axis=1)
    overhang = np.maximum(0.0, 0.5 * (scene.cable_segment - xs[:, S.L]))
    lower["cable"] = np.where(segment > 0.0, segment - g.cable_radius - overhang - eps, -np.inf)
    upper["cable"] = segment - g.cable_radius + eps
    rotation = np.moveaxis(S.rotation_zyx(xs[:, S.PHI].T), -1, 0)  # body to world (n, 3, 3)
    radius, half = g.quadrotor_radius, 0.5 * g.quadrotor_height
    axis = rotation[:, :, 2]
    best = disc_distance_lower_bound(xs, lo, hi, g)  # the disc's bounding box and sphere
    lower["quadrotor"] = np.where(best > 0.0, best - scene.quadrotor_tolerance - eps, -np.inf)
    # upper: disc points facing each plate, seen from the centre: the face centre, the rim point and the mid-radius
    # point toward the plate's point nearest the centre (exact for a face-on plate, any disc point is an upper bound)
    toward = np.clip(x_q[:, None, :], lo, hi) - x_q[:, None, :]  # (n, P, 3)
    along = np.sum(toward * axis[:, None, :], axis=-1, keepdims=True)
    face = x_q[:, None, :] + np.where(along >= 0.0, half, -half) * axis[:, None, :]
    radial = toward - along * axis[:, None, :]
    norm = np.linalg.norm(radial, axis=-1, keepdims=True)
    radial = np.where(norm > 1e-12, radial / np.maximum(norm, 1e-12), rotation[:, None, :, 0])
    points = np.stack([face, face + 0.5 * radius * radial, face + radius * radial], axis=2)  # (n, P, 3, 3)
    rim = point_box_signed_distance(points, lo[:, :, None], hi[:, :, None]).min(axis=(1, 2))
    upper["quadrotor"] = rim + eps
    return lower, upper
