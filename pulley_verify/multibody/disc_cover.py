"""A union of capsules that contains a solid disc (a short cylinder) and exceeds it by at most a stated tolerance.

Drake's box-box and convex-box signed distances are wrong in some symmetric poses (a box centred on a plate's
y = 0 plane: 0.775 m reported where the true distance is 0.333 m, FCL issue 508; hover at the origin is such a pose),
while sphere-box is exact and capsule-box within about 2e-4 m; verification therefore models the quadrotor's rotor
disc (radius R, height h, axis along body z) by capsules. The cover is *safe*: it contains the whole solid cylinder
C, so a distance measured to it never exceeds the distance to C, and every point of it lies within ``tolerance`` of
C, so it is never smaller by more than that. Both facts are established when the cover is built, not assumed:

- overshoot: the signed distance to C is convex, so over a capsule (axis segment plus a ball of radius rho) it is at
  most ``max(sd(end_0), sd(end_1)) + rho``; every capsule is sized so this is <= ``tolerance``;
- containment: chords in the mid-plane (spacing <= 2 w, ends on the circle R - h/2) contain the cylinder
  r <= R - h/2 - w at full height (an exact argument, see `_chords`); the rest, the annulus, is covered by rings
  (polygons of capsules: the mid-plane ring and rings along the boundary near each rim edge), checked in the (r, z)
  cross-section on a grid fine enough that the 1-Lipschitz coverage margin proves it between grid points, for every
  position of a polygon edge between its vertices. The layout with the fewest capsules that passes is chosen.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

#: Half the chord spacing as a fraction of the strip a chord covers at full height (< 1 leaves the mid-plane ring a
#: positive margin where the chords' coverage ends).
CHORD_STRIP = 0.7
#: m, spacing of the cross-section grid on which the rings' coverage is proven.
_GRID = 2e-4
#: Polygon sizes tried for the rings, smallest first.
_RING_SEGMENTS = (16, 24, 32, 40, 48, 64, 96, 128)


@dataclass(frozen=True)
class CapsuleSpec:
    """A capsule in the disc's frame: axis from ``p_a`` to ``p_b`` (m), radius (m)."""

    p_a: tuple[float, float, float]
    p_b: tuple[float, float, float]
    radius: float

    @property
    def length(self) -> float:
        """m, length of the axis segment (Drake's `Capsule` length)."""
        return float(np.linalg.norm(np.subtract(self.p_b, self.p_a)))


def cylinder_signed_distance(points: np.ndarray, radius: float, height: float) -> np.ndarray:
    """Exact signed distance (m; negative inside) of points (n, 3) to the solid cylinder |z| <= h/2, r <= R."""
    points = np.atleast_2d(points)
    dr = np.hypot(points[:, 0], points[:, 1]) - radius
    dz = np.abs(points[:, 2]) - 0.5 * height
    outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
    return outside + np.minimum(np.maximum(dr, dz), 0.0)


def capsule_overshoot(capsule: CapsuleSpec, radius: float, height: float) -> float:
    """Upper bound (m) of the distance from any point of ``capsule`` to the cylinder (exact for these shapes)."""
    ends = np.array([capsule.p_a, capsule.p_b])
    return float(cylinder_signed_distance(ends, radius, height).max() + capsule.radius)


def _chords(radius: float, height: float, tolerance: float) -> list[CapsuleSpec]:
    """Mid-plane chords of radius rho = h/2 + tol, ends on the circle r_e = R - h/2 (sd(end) = -h/2).

    A chord covers, at full height, the strip |y - y_i| <= w = sqrt(rho^2 - h^2/4) over its length. With spacing
    2 s <= 2 w (s = `CHORD_STRIP` w), a point with r <= r_e - s lies within s of some chord's line, and |x| <= X_i
    there because X_i^2 = r_e^2 - y_i^2 >= r_e^2 - (|y| + s)^2 >= r^2 - y^2 whenever |y| <= r_e - s (true inside
    that radius): the chords contain the cylinder r <= r_e - s, with margin rho - sqrt(s^2 + h^2/4) > 0.
    """
    rho = 0.5 * height + tolerance
    w = CHORD_STRIP * np.sqrt(rho**2 - (0.5 * height) ** 2)
    r_e = radius - 0.5 * height
    count = max(1, int(np.ceil(r_e / w)))  # 2 r_e / (2 w) strips
    edges = np.linspace(-r_e, r_e, count + 1)
    chords = []
    for y in 0.5 * (edges[1:] + edges[:-1]):
        half = float(np.sqrt(max(r_e**2 - y**2, 0.0)))
        chords.append(CapsuleSpec((-half, float(y), 0.0), (half, float(y), 0.0), float(rho)))
    return chords


def _ring(vertex_radius: float, z: float, segments: int, radius: float, height: float,
          tolerance: float) -> list[CapsuleSpec]:
    angles = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    vertices = np.stack([vertex_radius * np.cos(angles), vertex_radius * np.sin(angles),
                         np.full(segments + 1, z)], axis=1)
    rho = tolerance - float(cylinder_signed_distance(vertices[:1], radius, height)[0])
    return [CapsuleSpec(tuple(vertices[i]), tuple(vertices[i + 1]), rho) for i in range(segments)]


def _annulus_margin(rings: list[tuple[float, float, float]], segments: int, r_lo: float, radius: float,
                    height: float, grid: float) -> float:
    """Smallest coverage margin (m) over the cross-section [r_lo, R] x [-h/2, h/2] of rings (vertex radius, z, rho).

    The axis of a polygon edge crosses the ray at angle phi at radius a c(phi), c in [cos(pi / segments), 1], the
    same c for every ring (aligned vertices); the point's distance to the edge is at most its distance to that axis
    point in the (r, z) plane. Each sample's margin is max over rings of rho - distance, minimised over c.
    """
    rs = np.arange(r_lo, radius + grid, grid)
    zs = np.arange(-0.5 * height, 0.5 * height + grid, grid)
    r, z = np.meshgrid(np.minimum(rs, radius), np.minimum(zs, 0.5 * height), indexing="ij")
    worst = np.inf
    for c in np.linspace(np.cos(np.pi / segments), 1.0, 9):
        margin = np.full(r.shape, -np.inf)
        for a, z_k, rho in rings:
            margin = np.maximum(margin, rho - np.hypot(r - a * c, z - z_k))
        worst = min(worst, float(margin.min()))
    return worst


@functools.lru_cache(maxsize=8)
def disc_capsule_cover(radius: float, height: float, tolerance: float) -> tuple[CapsuleSpec, ...]:
    """Capsules containing the solid cylinder (radius R, height h, axis z, centred) and within ``tolerance`` of it.

    Raises ValueError when no ring size up to 128 segments achieves the tolerance (it must be well below h / 2).
    """
    if not (radius > 0 and height > 0 and 0 < tolerance < 0.5 * height):
        raise ValueError(f"need R > 0, h > 0 and 0 < tolerance < h / 2, got R = {radius}, h = {height}, "
                         f"tolerance = {tolerance}")
    chords = _chords(radius, height, tolerance)
    rho_f = 0.5 * height + tolerance
    w = np.sqrt(rho_f**2 - (0.5 * height) ** 2)
    r_lo = radius - 0.5 * height - CHORD_STRIP * w  # chords cover r <= r_lo at full height
    layouts = []
    for segments in _RING_SEGMENTS:
        sag = radius * (1.0 - np.cos(np.pi / segments))
        for d in np.linspace(0.2, 3.0, 15) * tolerance:
            rings = _ring_layout(radius, height, tolerance, d, sag, w)
            if rings is not None:
                layouts.append((segments * len(rings), segments, sag, rings))
    for _, segments, sag, rings in sorted(layouts, key=lambda item: item[:2]):
        # the margin is 1-Lipschitz in the point and in the edge position (moved <= sag / 16 between the 9 samples
        # of c): positive beyond both steps on the fine grid, it is positive everywhere. A coarse grid (a subset,
        # so never a smaller margin) rejects most layouts cheaply first.
        required = _GRID + sag / 16
        if _annulus_margin(rings, segments, r_lo, radius, height, 10 * _GRID) <= required:
            continue
        if _annulus_margin(rings, segments, r_lo, radius, height, _GRID) > required:
            capsules = list(chords)
            for vertex_radius, z, _ in rings:
                capsules += _ring(vertex_radius, z, segments, radius, height, tolerance)
            return tuple(capsules)
    raise ValueError(f"no capsule cover of a disc R = {radius} m, h = {height} m within {tolerance} m")


def _ring_layout(radius: float, height: float, tolerance: float, inset: float, sag: float,
                 w: float) -> list[tuple[float, float, float]] | None:
    """Rings (vertex radius, z, rho) of a cover's annulus, or None if ``inset`` does not work with ``sag``.

    The mid-plane ring (inset h/2, rho = h/2 + tol) covers the side up to |z| = sqrt(rho^2 - (h/2 + sag)^2) and the
    faces out to r = R - h/2 - sag + w; rings at ``inset`` d from the boundary (rho = tol + d), spaced by the stretch
    of boundary each covers, 2 sqrt(rho^2 - (d + sag)^2), run from there along the face to the rim edge and down
    the side wall, mirrored below the mid-plane.
    """
    half = 0.5 * height
    if inset >= half:
        return None
    rho = tolerance + inset
    reach_sq = rho**2 - (inset + sag) ** 2
    mid_reach_sq = (half + tolerance) ** 2 - (half + sag) ** 2
    if reach_sq <= 0.0 or mid_reach_sq <= 0.0:
        return None
    step = 1.8 * np.sqrt(reach_sq)
    face_from = radius - half - sag + w  # the mid ring covers the faces inside this radius
    side_from = np.sqrt(mid_reach_sq)  # and the side below this height
    corner_r, corner_z = radius - inset, half - inset
    n_face = max(0, int(np.ceil((corner_r - face_from) / step)))
    n_side = max(0, int(np.ceil((corner_z - side_from) / step)))
    points = [(corner_r - (corner_r - face_from) * k / max(n_face, 1), corner_z) for k in range(n_face, 0, -1)]
    points.append((corner_r, corner_z))
    points += [(corner_r, corner_z - (corner_z - side_from) * k / max(n_side, 1)) for k in range(1, n_side + 1)]
    rings = [(radius - half, 0.0, half + tolerance)]
    for r, z in points:
        if z <= 0.0:
            continue
        rings += [(r, z, rho), (r, -z, rho)]
    return rings
