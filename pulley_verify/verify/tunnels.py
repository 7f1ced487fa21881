"""Whether a flight went *through* its tunnels, between the plates, rather than over, under or around them.

The test is on the system's centre line, the cable segment from the load's centre p_L to the quadrotor's centre p_Q
(p_Q = p_L - L p), in each tunnel's own frame (a moving tunnel's displacement ``velocity * t`` subtracted at each
sample). A tunnel's *footprint* is its horizontal rectangle x in [x0, x1], y in [y0, y1]; its *slab* the heights
z0 < z < z1 between its lower and upper plate. At a fine sample:

- the cable's *part in the footprint* is the segment clipped to the footprint's vertical prism (empty when the whole
  segment is outside it); z is linear along the segment, so that part is in the slab exactly when both ends of it
  are;
- the sample is *between the plates* when that part is empty or lies in the slab.

A tunnel is passed **through** when (a) every sample is between the plates (nothing of the centre line was ever in
the footprint above the upper plate or below the lower one), and (b) the load's centre makes a *passage*: it enters
the footprint and leaves it on another side (the sides violated before entering and after leaving share none of
x < x0, x > x1, y < y0, y > y1). So going over the upper plate fails (a) (the quadrotor, and often the load, is in
the footprint above z1), going around the side fails (b) (the load is never in the footprint), and turning back out
of the entrance, or stopping inside, fails (b). The bodies' extents (load radius, rotor disc) are not part of this
test: whether they touch a plate is `verify`'s collision verdict. Directions are not assumed: a tunnel may be
traversed along +-x or +-y.

A tunnel is *in the way* (`in_the_way`) when the straight horizontal line from the load's start to its goal crosses
its footprint: only such a tunnel must be passed through; one beside that line (a lateral offset beyond half its
width) may be passed through or beside (`through_tunnels_in_the_way`), as long as nothing touches a plate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pulley_verify import state as S
from pulley_verify.scenario import Tunnel


@dataclass(frozen=True)
class TunnelPassage:
    """One tunnel's verdict: through (between the plates, in at one side and out at another), and why not."""

    tunnel: int  #: index in the scenario's tunnels
    through: bool
    reason: str  #: "" when through; else what happened first ("over the upper plate at t = 2.31 s", ...)


def _clip_to_footprint(a: np.ndarray, b: np.ndarray, x: tuple, y: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Liang-Barsky clip of the horizontal projections of segments a->b (F, 3) to the rectangle x by y: (hit (F,),
    s_in (F,), s_out (F,)), the parameters along a->b of the part inside (valid where hit)."""
    s_in, s_out = np.zeros(len(a)), np.ones(len(a))
    hit = np.ones(len(a), dtype=bool)
    for axis, (low, high) in ((0, x), (1, y)):
        d = b[:, axis] - a[:, axis]
        for p, q in ((-d, a[:, axis] - low), (d, high - a[:, axis])):
            parallel = np.abs(p) < 1e-15
            hit &= ~(parallel & (q < 0.0))  # parallel to this edge and outside it
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
            entering, leaving = ~parallel & (p < 0.0), ~parallel & (p > 0.0)
            s_in = np.where(entering, np.maximum(s_in, r), s_in)
            s_out = np.where(leaving, np.minimum(s_out, r), s_out)
    return hit & (s_in <= s_out), s_in, s_out


def _sides(points: np.ndarray, x: tuple, y: tuple) -> np.ndarray:
    """(F, 4) booleans: x < x0, x > x1, y < y0, y > y1 (all False: inside the footprint)."""
    return np.stack([points[:, 0] < x[0], points[:, 0] > x[1], points[:, 1] < y[0], points[:, 1] > y[1]], axis=1)


def tunnel_passage(t: np.ndarray, x: np.ndarray, tunnel: Tunnel, index: int = 0) -> TunnelPassage:
    """The verdict of one tunnel for the fine samples ``t`` (F,) s, ``x`` (F, 20) (see the module's docstring)."""
    shift = np.asarray(tunnel.velocity, dtype=float)[None, :] * t[:, None]
    load = x[:, S.X_L] - shift
    quad = S.quadrotor_position(x) - shift
    z0, z1 = tunnel.z
    hit, s_in, s_out = _clip_to_footprint(load, quad, tunnel.x, tunnel.y)
    z_in = load[:, 2] + s_in * (quad[:, 2] - load[:, 2])
    z_out = load[:, 2] + s_out * (quad[:, 2] - load[:, 2])
    over = hit & (np.maximum(z_in, z_out) >= z1)
    under = hit & (np.minimum(z_in, z_out) <= z0)
    if over.any() or under.any():
        first = int(np.flatnonzero(over | under)[0])
        where = "over the upper plate" if over[first] else "under the lower plate"
        return TunnelPassage(index, False, f"{where} at t = {t[first]:.2f} s")
    sides = _sides(load, tunnel.x, tunnel.y)
    inside = ~sides.any(axis=1)
    if not inside.any():
        return TunnelPassage(index, False, "the load never entered its footprint (around it)")
    # each maximal run of samples inside: the side it came from and the side it left to
    change = np.flatnonzero(np.diff(inside.astype(int))) + 1
    starts = [0, *change] if inside[0] else list(change)
    for start in starts:
        if not inside[start]:
            continue
        after = np.flatnonzero(~inside[start:])
        if start == 0 or not len(after):
            continue  # began inside, or never left
        end = start + int(after[0])  # the first sample outside again
        if not np.any(sides[start - 1] & sides[end]):
            return TunnelPassage(index, True, "")
    left = not inside[-1]
    return TunnelPassage(index, False, "the load turned back out of the side it entered" if left
                         else "the load stopped inside the tunnel")


def tunnel_passages(t: np.ndarray, x: np.ndarray, tunnels) -> list[TunnelPassage]:
    """The verdict of each tunnel (in order) for fine samples ``t`` (F,) s, ``x`` (F, 20)."""
    t, x = np.asarray(t, dtype=float), np.atleast_2d(np.asarray(x, dtype=float))
    return [tunnel_passage(t, x, tunnel, i) for i, tunnel in enumerate(tunnels)]


def through_tunnels(t: np.ndarray, x: np.ndarray, tunnels) -> bool | None:
    """True when the flight went through every tunnel (`tunnel_passage`), False when not, None without tunnels.
    ``t`` (F,) s and ``x`` (F, 20) are the plant's fine samples (`Trajectory.t_fine`, ``x_fine``)."""
    if not len(tunnels):
        return None
    return all(p.through for p in tunnel_passages(t, x, tunnels))


def in_the_way(tunnel: Tunnel, start: np.ndarray, goal: np.ndarray) -> bool:
    """Whether the straight horizontal line from ``start`` to ``goal`` (the load's positions, m) crosses the tunnel's
    footprint; a moving tunnel is always in the way (it may cross the line at any time)."""
    if any(v != 0.0 for v in tunnel.velocity):
        return True
    a, b = np.asarray(start, dtype=float)[None, :3], np.asarray(goal, dtype=float)[None, :3]
    hit, _, _ = _clip_to_footprint(a, b, tunnel.x, tunnel.y)
    return bool(hit[0])


def through_tunnels_in_the_way(t: np.ndarray, x: np.ndarray, tunnels, start: np.ndarray,
                               goal: np.ndarray) -> bool | None:
    """True when the flight went through every tunnel in the way of the start-goal line (`in_the_way`; a tunnel beside
    it may be passed through or beside), False when not, None without tunnels. ``t`` (F,) s and ``x`` (F, 20) are
    the plant's fine samples, ``start`` and ``goal`` the load's positions (m)."""
    if not len(tunnels):
        return None
    t, x = np.asarray(t, dtype=float), np.atleast_2d(np.asarray(x, dtype=float))
    return all(tunnel_passage(t, x, tunnel, i).through for i, tunnel in enumerate(tunnels)
               if in_the_way(tunnel, start, goal))
