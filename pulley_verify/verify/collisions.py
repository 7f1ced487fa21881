"""Collisions of a recorded run, judged by Drake geometry (`pulley_verify.multibody.scene`).

The scene is posed at every recorded state and at ``subsamples`` of the plant's fine samples between consecutive
ones (default 5: every 10 ms of a 60 ms interval); the signed distance of each body (load, cable, quadrotor) to its
closest plate is recorded. Between two samples i, i+1 no point moves faster than v (the largest speed of any point
of the body relative to the plates over the fine samples of that gap), so the distance there is at least
``(d_i + d_{i+1} - v dt) / 2`` (capped by min(d_i, d_{i+1})); gaps where that bound is not positive are refined
to every fine sample (and so are gaps where it is under half the sampled distances), and the smallest bound left is
reported as ``clearance_lower_bound_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from pulley_verify import state as S
from pulley_verify.geometry import BODIES, clearances
from pulley_verify.multibody.scene import PLATE_THICKNESS, QUADROTOR_TOLERANCE, Scene
from pulley_verify.params import PhysicalParams
from pulley_verify.run_record import CollisionSummary, ContactEvent
from pulley_verify.scenario import Scenario, Tunnel
from pulley_verify.verify.settings import MAX_DISTANCE, SUBSAMPLES

__all__ = ["MAX_DISTANCE", "SUBSAMPLES", "CollisionReport", "check_collisions", "point_speeds", "sample_indices"]



@dataclass
class CollisionReport:
    """Signed distances (m) of each body to its closest plate along a run, and what they add up to."""

    times: np.ndarray  #: (n,) s, the posed samples
    distances: dict[str, np.ndarray]  #: per body (n,) m; +inf where no plate is within `max_distance` (a body never
    #: that close has its distance computed at the sample where the analytic reference has its minimum)
    pairs: dict[str, list]  #: per body, per sample, (tunnel index, plate) of the closest plate or None
    lower_bound: float | None  #: m, smallest distance any body can have between samples (None: no tunnel)
    analytic: dict[str, float | None]  #: per body, the minimum of `pulley_verify.geometry.clearances`, same plates
    plate_thickness: float
    quadrotor_tolerance: float
    max_distance: float
    refined_gaps: int

    def min_per_body(self) -> dict[str, float | None]:
        return {b: (float(d.min()) if len(d) and np.isfinite(d.min()) else None) for b, d in self.distances.items()}

    @property
    def min_clearance(self) -> float | None:
        finite = [v for v in self.min_per_body().values() if v is not None]
        return min(finite) if finite else None

    @property
    def collision_free(self) -> bool:
        """True when every sampled distance of every body is positive."""
        return self.min_clearance is None or self.min_clearance > 0.0

    def _event(self, index: int, body: str) -> ContactEvent:
        tunnel, plate = self.pairs[body][index]
        return ContactEvent(t_s=float(self.times[index]), body=body, tunnel=tunnel, plate=plate,
                            distance_m=float(self.distances[body][index]))

    def first_contact(self) -> ContactEvent | None:
        """The first sample where some body touches or penetrates a plate: time, body, tunnel, plate, distance."""
        for i in range(len(self.times)):
            hits = [(self.distances[b][i], b) for b in BODIES if self.distances[b][i] <= 0.0]
            if hits:
                return self._event(i, min(hits)[1])
        return None

    def closest(self) -> ContactEvent | None:
        """The sample and pair of the smallest distance of the run."""
        best = min(((float(d.min()), int(d.argmin()), b) for b, d in self.distances.items() if len(d)),
                   default=None)
        if best is None or not np.isfinite(best[0]):
            return None
        return self._event(best[1], best[2])

    def summary(self) -> CollisionSummary:
        """What verify.json records of the collision check."""
        analytic = [v for v in self.analytic.values() if v is not None]
        return CollisionSummary(
            collision_free=self.collision_free,
            min_clearance_m=self.min_clearance,
            min_clearance_per_body_m=self.min_per_body(),
            first_contact=self.first_contact(),
            closest=self.closest(),
            clearance_lower_bound_m=self.lower_bound,
            min_clearance_analytic_m=min(analytic) if analytic else None,
            min_clearance_analytic_per_body_m=self.analytic,
            samples=len(self.times),
            refined_gaps=self.refined_gaps,
            plate_thickness_m=self.plate_thickness,
            quadrotor_tolerance_m=self.quadrotor_tolerance,
            max_distance_m=self.max_distance,
        )


def sample_indices(intervals: int, substeps: int, subsamples: int) -> np.ndarray:
    """Fine-sample indices of every recorded state and ``subsamples`` evenly spaced ones between each pair."""
    sub = max(0, min(subsamples, substeps - 1))
    offsets = np.unique(np.round(np.linspace(0, substeps, sub + 2)).astype(int))[:-1]
    return np.append((np.arange(intervals)[:, None] * substeps + offsets[None, :]).ravel(), intervals * substeps)


def point_speeds(x: np.ndarray, tunnels: tuple[Tunnel, ...], quadrotor_extent: float) -> dict[str, np.ndarray]:
    """Per body, an upper bound (F,) m/s of the speed of any of its points relative to any plate at states x (F, 20).

    The cable's points move at a convex combination of the endpoint velocities; the quadrotor's at |v_Q| plus
    |Omega| times the largest distance of its geometry from the centre of mass.
    """
    v_l = x[:, S.V_L]
    v_q = v_l - x[:, S.LDOT, None] * x[:, S.P] - x[:, S.L, None] * np.cross(x[:, S.OMEGA], x[:, S.P])
    plate = max((float(np.linalg.norm(t.velocity)) for t in tunnels), default=0.0)
    load, quad = np.linalg.norm(v_l, axis=1), np.linalg.norm(v_q, axis=1)
    spin = np.linalg.norm(x[:, S.OMEGA_B], axis=1) * quadrotor_extent
    return {"load": load + plate, "cable": np.maximum(load, quad) + plate, "quadrotor": quad + spin + plate}


def _gap_bounds(d: np.ndarray, idx: np.ndarray, speed: np.ndarray, fine_dt: float) -> np.ndarray:
    """Lower bound of the distance inside each gap idx[i]..idx[i+1], per gap (len(idx) - 1,)."""
    v = np.maximum.reduceat(speed, idx[:-1])  # max over idx[i] .. idx[i+1] - 1
    v = np.maximum(v, speed[idx[1:]])
    span = np.diff(idx) * fine_dt
    return np.minimum(np.minimum(d[:-1], d[1:]), 0.5 * (d[:-1] + d[1:] - v * span))


def check_collisions(t_fine: np.ndarray, x_fine: np.ndarray, indices: np.ndarray, scenario: Scenario,
                     params: PhysicalParams, *, plate_thickness: float = PLATE_THICKNESS,
                     quadrotor_tolerance: float = QUADROTOR_TOLERANCE, max_distance: float = MAX_DISTANCE,
                     progress: bool = False) -> CollisionReport:
    """Drake signed distances at the fine samples ``indices`` of (t_fine, x_fine), refined where needed."""
    tunnels = scenario.tunnels
    scene = Scene.for_cable_lengths(tunnels, params.geometry, x_fine[:, S.L], plate_thickness=plate_thickness,
                                    quadrotor_tolerance=quadrotor_tolerance)
    cache: dict[int, dict] = {}

    def pose(i: int) -> dict:
        if i not in cache:
            cache[i] = scene.distances(x_fine[i], float(t_fine[i]), max_distance)
        return cache[i]

    idx = np.asarray(indices)
    refined = 0
    if tunnels:
        for i in tqdm(idx, desc="collisions", unit="pose", disable=not progress, leave=False):
            pose(int(i))
        extent = max(max(np.linalg.norm(c.p_a), np.linalg.norm(c.p_b)) + c.radius for c in scene.quadrotor_capsules)
        speeds = point_speeds(x_fine, tunnels, extent)
        fine_dt = float(np.median(np.diff(t_fine)))

        def per_body(ids):
            return {b: np.array([_distance(pose(int(i))[b]) for i in ids]) for b in BODIES}

        dist = per_body(idx)
        # beyond max_distance a body is only known to be at least that far
        # (refined too: gaps whose bound is under half the smaller sampled distance, so the bound reported is tight)
        bad = np.zeros(len(idx) - 1, dtype=bool)
        for b in BODIES:
            capped = np.minimum(dist[b], max_distance)
            bound = _gap_bounds(capped, idx, speeds[b], fine_dt)
            low = np.minimum(capped[:-1], capped[1:])
            bad |= (low > 0.0) & (bound <= 0.5 * low)  # a gap with a contact at a sample needs no refining
        bad &= np.diff(idx) > 1
        if np.any(bad):
            extra = np.concatenate([np.arange(idx[k] + 1, idx[k + 1]) for k in np.flatnonzero(bad)])
            refined = int(bad.sum())
            for i in tqdm(extra, desc="refining", unit="pose", disable=not progress, leave=False):
                pose(int(i))
            idx = np.union1d(idx, extra)
            dist = per_body(idx)
        capped = {b: np.minimum(dist[b], max_distance) for b in BODIES}
        lower = min(float(_gap_bounds(capped[b], idx, speeds[b], fine_dt).min()) if len(idx) > 1
                    else float(capped[b].min()) for b in BODIES)
        pairs = {b: [None if pose(int(i))[b] is None else (pose(int(i))[b].tunnel, pose(int(i))[b].plate)
                     for i in idx] for b in BODIES}
    else:
        dist = {b: np.full(len(idx), np.inf) for b in BODIES}
        pairs = {b: [None] * len(idx) for b in BODIES}
        lower = None
    # the analytic reference, with the same plates (gap faces at the scenario's heights, thickness behind them)
    half = 0.5 * plate_thickness
    shifted = [Tunnel(x=t.x, y=t.y, z=(t.z[0] - half, t.z[1] + half), velocity=t.velocity) for t in tunnels]
    ref = clearances(x_fine[idx], shifted, params, t_fine[idx], thickness=plate_thickness)
    analytic = {b: (float(ref[b].min()) if np.isfinite(ref[b].min()) else None) for b in BODIES}
    for b in BODIES:  # a body never within max_distance: its Drake distance where the reference has its minimum
        if tunnels and not np.isfinite(dist[b]).any():
            k = int(np.argmin(ref[b]))
            contact = scene.distances(x_fine[idx[k]], float(t_fine[idx[k]]))[b]
            dist[b][k] = contact.distance
            pairs[b][k] = (contact.tunnel, contact.plate)
    return CollisionReport(times=t_fine[idx], distances=dist, pairs=pairs, lower_bound=lower, analytic=analytic,
                           plate_thickness=plate_thickness, quadrotor_tolerance=quadrotor_tolerance,
                           max_distance=max_distance, refined_gaps=refined)


def _distance(contact) -> float:
    return np.inf if contact is None else contact.distance
