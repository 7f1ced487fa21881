"""Collisions of a recorded run, judged by Drake geometry (`pulley_verify.multibody.scene`).

What is judged: every recorded state and ``subsamples`` of the plant's fine samples between consecutive ones
(default 5: every 10 ms of a 60 ms interval); the signed distance of each body (load, cable, quadrotor) to its
closest plate. Between two samples i, i+1 no point moves faster than v (the largest speed of any point of the body
relative to the plates over the fine samples of that gap), so the distance there is at least
``(d_i + d_{i+1} - v dt) / 2`` (capped by min(d_i, d_{i+1})); gaps where that bound is under half the smaller
sampled distance (and that distance is positive) are refined to every fine sample, and the smallest bound left is
reported as ``clearance_lower_bound_m``. `check_collisions_reference` does exactly that, with a Drake query at
every one of those samples.

`check_collisions` gives the same samples, refined gaps, per-body minima, first contact, closest pair and lower
bound with Drake asked at a few of them (typically 40-180 of 1000-1400 on the paper's runs): numpy bounds
certified for Drake's geometry (`pulley_verify.verify.clearance_bounds`, every sample at once) bracket each body's
distance, and Drake is queried, one query per pose with a max_distance just large enough, only where a bracket
cannot settle a decision: a gap whose refinement it leaves open, a sample whose lower bound is not above the
smallest distance found (lowest bound first), the samples up to the first contact where some body can touch, and
the gaps that can hold the smallest gap bound. Every distance it reports is Drake's.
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
from pulley_verify.verify.clearance_bounds import distance_bounds
from pulley_verify.verify.settings import MAX_DISTANCE, SUBSAMPLES

__all__ = ["MAX_DISTANCE", "SUBSAMPLES", "CollisionReport", "check_collisions", "check_collisions_reference",
           "point_speeds", "sample_indices"]



@dataclass
class CollisionReport:
    """Signed distances (m) of each body to its closest plate along a run, and what they add up to."""

    times: np.ndarray  #: (n,) s, the samples judged
    distances: dict[str, np.ndarray]  #: per body (n,) m; +inf where no plate is within `max_distance` (a body never
    #: that close has its distance computed at the sample where the analytic reference has its minimum); NaN where
    #: Drake was not asked because the certified bounds show the sample decides nothing (`check_collisions`)
    pairs: dict[str, list]  #: per body, per sample, (tunnel index, plate) of the closest plate or None
    lower_bound: float | None  #: m, smallest distance any body can have between samples (None: no tunnel)
    analytic: dict[str, float | None]  #: per body, the minimum of `pulley_verify.geometry.clearances`, same plates
    plate_thickness: float
    quadrotor_tolerance: float
    max_distance: float
    refined_gaps: int
    queries: int = 0  #: Drake distance queries made (one per posed sample)

    def min_per_body(self) -> dict[str, float | None]:
        out = {}
        for b, d in self.distances.items():
            known = d[~np.isnan(d)]
            out[b] = float(known.min()) if len(known) and np.isfinite(known.min()) else None
        return out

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
        touching = np.logical_or.reduce([self.distances[b] <= 0.0 for b in BODIES]) if len(self.times) else []
        for i in np.flatnonzero(touching):
            hits = [(self.distances[b][i], b) for b in BODIES if self.distances[b][i] <= 0.0]
            return self._event(int(i), min(hits)[1])
        return None

    def closest(self) -> ContactEvent | None:
        """The sample and pair of the smallest distance of the run."""
        best = min(((float(np.nanmin(d)), int(np.nanargmin(d)), b) for b, d in self.distances.items()
                    if len(d) and not np.isnan(d).all()), default=None)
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


def check_collisions_reference(t_fine: np.ndarray, x_fine: np.ndarray, indices: np.ndarray, scenario: Scenario,
                     params: PhysicalParams, *, plate_thickness: float = PLATE_THICKNESS,
                     quadrotor_tolerance: float = QUADROTOR_TOLERANCE, max_distance: float = MAX_DISTANCE,
                     progress: bool = False) -> CollisionReport:
    """`check_collisions` the slow, readable way: Drake at every sample of ``indices`` and of every refined gap.

    The reference the fast `check_collisions` is tested against (same samples, distances, events and bound)."""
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
    analytic = _analytic(scene, t_fine, x_fine, idx, params, dist, pairs)
    return CollisionReport(times=t_fine[idx], distances=dist, pairs=pairs, lower_bound=lower, analytic=analytic,
                           plate_thickness=plate_thickness, quadrotor_tolerance=quadrotor_tolerance,
                           max_distance=max_distance, refined_gaps=refined, queries=len(cache))


class _PosedDistances:
    """Drake distances at fine samples, queried on demand with one query per pose, next to certified bounds.

    After `pose(indices, tau)` a body's distance at a sample is exact where it is <= tau, and known to be > tau
    otherwise (Drake returns the pairs within tau); `interval` combines that with the numpy bounds.
    """

    def __init__(self, scene: Scene, t_fine: np.ndarray, x_fine: np.ndarray, max_distance: float, progress: bool):
        self.scene, self.t_fine, self.x_fine, self.max_distance = scene, t_fine, x_fine, max_distance
        self.tau = np.full(len(t_fine), -np.inf)  # largest max_distance each sample was queried with
        self.value = {b: np.full(len(t_fine), np.nan) for b in BODIES}  # Drake distance where <= tau
        self.pair: dict[int, dict] = {}
        self.lower = {b: np.full(len(t_fine), -np.inf) for b in BODIES}
        self.upper = {b: np.full(len(t_fine), np.inf) for b in BODIES}
        self._bounded = np.zeros(len(t_fine), dtype=bool)
        self.queries = 0
        self._bar = tqdm(desc="collisions", unit="pose", disable=not progress, leave=False)

    def bound(self, indices: np.ndarray) -> None:
        """Compute the numpy bounds at ``indices`` (once per sample)."""
        new = indices[~self._bounded[indices]]
        if len(new):
            lower, upper = distance_bounds(self.x_fine[new], self.t_fine[new], self.scene)
            for b in BODIES:
                self.lower[b][new], self.upper[b][new] = lower[b], upper[b]
            self._bounded[new] = True

    def pose(self, indices: np.ndarray, tau: float) -> None:
        """Query Drake at ``indices`` (fine samples) not yet queried with at least ``tau`` (m, capped)."""
        tau = float(min(max(tau, 0.0), self.max_distance))
        indices = np.unique(indices[self.tau[indices] < tau])
        if not len(indices):
            return
        results = self.scene.distances_along(self.x_fine[indices], self.t_fine[indices], tau)
        for i, contacts in zip(indices, results, strict=True):
            self.tau[i] = tau
            self.pair[int(i)] = contacts
            for b in BODIES:
                self.value[b][i] = np.nan if contacts[b] is None else contacts[b].distance
        self.queries += len(indices)
        self._bar.update(len(indices))

    def exact(self, body: str, indices: np.ndarray) -> np.ndarray:
        """Whether Drake's distance (capped at max_distance) is known at ``indices``."""
        return ~np.isnan(self.value[body][indices]) | (self.tau[indices] >= self.max_distance)

    def interval(self, body: str, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) m of Drake's distance at ``indices``: equal (Drake's value, +inf beyond max_distance) where known,
        else the certified lower bound (or the max_distance queried, if larger) and +inf (numpy's upper bounds are
        of the exact distance, which Drake's can exceed: they never settle a decision)."""
        value, tau = self.value[body][indices], self.tau[indices]
        known = ~np.isnan(value)
        far = ~known & (tau >= self.max_distance)  # Drake: nothing within max_distance
        lo = np.where(known, value, np.where(far, np.inf, np.maximum(self.lower[body][indices], tau)))
        return lo, np.where(known, value, np.inf)

    def close(self) -> None:
        self._bar.close()


def _refine_gaps(posed: _PosedDistances, idx: np.ndarray, speeds: dict, fine_dt: float) -> np.ndarray:
    """The gaps of ``idx`` the reference refines (a gap whose bound is under half its smaller sampled distance, for
    some body), decided from the bounds and Drake only at the ends of the gaps the bounds leave open."""
    cap = posed.max_distance
    span = np.diff(idx) * fine_dt
    reach = {b: np.maximum(np.maximum.reduceat(speeds[b], idx[:-1]), speeds[b][idx[1:]]) * span for b in BODIES}
    for _ in range(2):  # the second pass has every open gap's ends exact (or beyond all thresholds)
        bad, open_ = np.zeros(len(idx) - 1, dtype=bool), np.zeros(len(idx) - 1, dtype=bool)
        for b in BODIES:
            lo = np.minimum(posed.interval(b, idx)[0], cap)  # exact where known (capped), else a lower bound
            vt = reach[b]
            known = posed.exact(b, idx)
            both = known[:-1] & known[1:]
            literal = np.zeros(len(idx) - 1, dtype=bool)
            if both.any():  # the reference's test, on Drake's values
                low = np.minimum(lo[:-1], lo[1:])
                literal = (low > 0.0) & (_gap_bounds(lo, idx, speeds[b], fine_dt) <= 0.5 * low)
            # a bound above v dt at an end settles "no" (the test is max(d_i, d_i+1) <= v dt with both positive);
            # "yes" only on Drake's values (an upper bound from numpy never decides)
            no = (lo[:-1] > vt + 1e-9) | (lo[1:] > vt + 1e-9)
            yes, no = both & literal, np.where(both, ~literal, no)
            bad |= yes
            open_ |= ~(yes | no)
        bad &= np.diff(idx) > 1
        open_ &= ~bad & (np.diff(idx) > 1)
        if not open_.any():
            return bad
        ends = np.union1d(idx[:-1][open_], idx[1:][open_])
        posed.pose(ends, float(max(reach[b][open_].max() for b in BODIES)) + 1e-6)
    raise RuntimeError("gap refinement did not settle")  # unreachable: every open gap's ends are now exact


def _minimum(posed: _PosedDistances, idx: np.ndarray, body: str) -> None:
    """Query Drake, lowest lower bound first, until no sample of ``idx`` can be below (or tie) the smallest distance
    Drake gave: every sample that can hold the body's minimum then has its Drake distance. (The numpy upper bound
    only sizes a query's max_distance; a sample beyond it is asked again if it still can hold the minimum.)"""
    lower = posed.lower[body][idx]
    order = np.argsort(lower, kind="stable")
    batch = 4
    while True:
        found = min(float(np.min(posed.interval(body, idx)[1])), posed.max_distance)  # a Drake value, or the cap
        open_ = np.isnan(posed.value[body][idx]) & (lower <= found) & (posed.tau[idx] < found)
        todo = order[open_[order]][:batch]
        if not len(todo):
            return
        guess = float(np.max(posed.upper[body][idx[todo]])) + 2e-3  # enough unless Drake's GJK is far above exact
        posed.pose(idx[todo], min(found, guess) if np.all(posed.tau[idx[todo]] < guess) else found)
        batch *= 2


def _first_contact(posed: _PosedDistances, idx: np.ndarray) -> None:
    """Query Drake, in time order, at the samples where some body can touch a plate, up to the first that does."""
    candidates = np.logical_or.reduce([posed.lower[b][idx] <= 0.0 for b in BODIES])
    for i in idx[candidates]:
        if posed.tau[i] < 0.0:
            posed.pose(np.array([i]), 0.0)
        if any(posed.value[b][i] <= 0.0 for b in BODIES):
            return


def _lower_bound(posed: _PosedDistances, idx: np.ndarray, speeds: dict, fine_dt: float) -> float:
    """The reference's ``clearance_lower_bound_m``, the smallest gap bound over the bodies and gaps of ``idx``.

    A gap's bound is monotone in its two distances, so the bounds' intervals bracket it; Drake is asked at the ends
    of every gap whose bracket reaches below the smallest upper end and is not yet a single value. A distance known
    to exceed ``smallest + v dt`` then either lifts the gap's bound above ``smallest`` or leaves it at its other
    end's distance, so the queries need no more than that max_distance."""
    cap = posed.max_distance
    span = np.diff(idx) * fine_dt
    while True:
        brackets = {}
        for b in BODIES:
            lo, hi = (np.minimum(v, cap) for v in posed.interval(b, idx))
            brackets[b] = (_gap_bounds(lo, idx, speeds[b], fine_dt), _gap_bounds(hi, idx, speeds[b], fine_dt))
        smallest = min(float(high.min()) for _, high in brackets.values())
        ends, reach = [], 0.0
        for b, (low, high) in brackets.items():
            open_ = (low <= smallest) & (low < high)
            if open_.any():
                vt = np.maximum(np.maximum.reduceat(speeds[b], idx[:-1]), speeds[b][idx[1:]]) * span
                reach = max(reach, float(vt[open_].max()))
                ends += [idx[:-1][open_], idx[1:][open_]]
        if not ends:
            return min(float(low.min()) for low, _ in brackets.values())
        posed.pose(np.concatenate(ends), smallest + reach + 1e-6)


def check_collisions(t_fine: np.ndarray, x_fine: np.ndarray, indices: np.ndarray, scenario: Scenario,
                     params: PhysicalParams, *, plate_thickness: float = PLATE_THICKNESS,
                     quadrotor_tolerance: float = QUADROTOR_TOLERANCE, max_distance: float = MAX_DISTANCE,
                     progress: bool = False) -> CollisionReport:
    """Drake signed distances at the fine samples ``indices`` of (t_fine, x_fine), refined where needed.

    The same samples, refined gaps, minimum distances, first contact, closest pair and lower bound as
    `check_collisions_reference`, with Drake asked only where the certified bounds of
    `pulley_verify.verify.clearance_bounds` cannot decide one of them (see the module docstring).
    """
    tunnels = scenario.tunnels
    idx = np.asarray(indices)
    if not tunnels:
        return check_collisions_reference(t_fine, x_fine, idx, scenario, params, plate_thickness=plate_thickness,
                                          quadrotor_tolerance=quadrotor_tolerance, max_distance=max_distance)
    scene = Scene.for_cable_lengths(tunnels, params.geometry, x_fine[:, S.L], plate_thickness=plate_thickness,
                                    quadrotor_tolerance=quadrotor_tolerance)
    posed = _PosedDistances(scene, t_fine, x_fine, max_distance, progress)
    extent = max(max(np.linalg.norm(c.p_a), np.linalg.norm(c.p_b)) + c.radius for c in scene.quadrotor_capsules)
    speeds = point_speeds(x_fine, tunnels, extent)
    fine_dt = float(np.median(np.diff(t_fine)))
    posed.bound(idx)
    bad = _refine_gaps(posed, idx, speeds, fine_dt)
    refined = int(bad.sum())
    if refined:
        idx = np.union1d(idx, np.concatenate([np.arange(idx[k] + 1, idx[k + 1]) for k in np.flatnonzero(bad)]))
        posed.bound(idx)
    for b in BODIES:
        _minimum(posed, idx, b)
    _first_contact(posed, idx)
    lower = _lower_bound(posed, idx, speeds, fine_dt) if len(idx) > 1 else min(
        float(np.minimum(posed.interval(b, idx)[0], max_distance).min()) for b in BODIES)
    posed.close()
    dist = {}
    for b in BODIES:
        value, known = posed.value[b][idx], posed.exact(b, idx)
        dist[b] = np.where(known, np.where(np.isnan(value), np.inf, value), np.nan)
    pairs = {b: [None if int(i) not in posed.pair or posed.pair[int(i)][b] is None
                 else (posed.pair[int(i)][b].tunnel, posed.pair[int(i)][b].plate) for i in idx] for b in BODIES}
    analytic = _analytic(scene, t_fine, x_fine, idx, params, dist, pairs)
    return CollisionReport(times=t_fine[idx], distances=dist, pairs=pairs, lower_bound=lower, analytic=analytic,
                           plate_thickness=plate_thickness, quadrotor_tolerance=quadrotor_tolerance,
                           max_distance=max_distance, refined_gaps=refined, queries=posed.queries)


def _analytic(scene: Scene, t_fine, x_fine, idx, params, dist: dict, pairs: dict) -> dict[str, float | None]:
    """Per body the minimum of the analytic reference at the samples ``idx`` (same plates: gap faces at the
    scenario's heights, thickness behind them). A body never within max_distance in ``dist`` gets its Drake distance
    (and pair) at the sample where the reference has its minimum."""
    half = 0.5 * scene.plate_thickness
    shifted = [Tunnel(x=t.x, y=t.y, z=(t.z[0] - half, t.z[1] + half), velocity=t.velocity) for t in scene.tunnels]
    ref = clearances(x_fine[idx], shifted, params, t_fine[idx], thickness=scene.plate_thickness)
    for b in BODIES:
        if scene.tunnels and not np.isfinite(dist[b]).any():
            k = int(np.argmin(ref[b]))
            contact = scene.distances(x_fine[idx[k]], float(t_fine[idx[k]]))[b]
            dist[b][k] = contact.distance
            pairs[b][k] = (contact.tunnel, contact.plate)
    return {b: (float(ref[b].min()) if np.isfinite(ref[b].min()) else None) for b in BODIES}


def _distance(contact) -> float:
    return np.inf if contact is None else contact.distance
