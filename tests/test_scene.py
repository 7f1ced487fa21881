"""Drake scene geometry: the quadrotor's capsule cover is safe and tight, and Drake's signed distances agree with
exact references at seeded random poses (the load and cable with `pulley_verify.geometry.clearances`, the rotor
disc with an exact convex program), including the symmetric poses where Drake's box-box distance is wrong."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.geometry import DRAKE_DISTANCE_TOLERANCE, clearances, disc_cover_clearance_bound
from pulley_verify.multibody.disc_cover import capsule_overshoot, cylinder_signed_distance, disc_capsule_cover
from pulley_verify.multibody.scene import Scene
from pulley_verify.scenario import Tunnel

TUNNEL = Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.2, 1.8))
#: m, Drake's capsule-box and sphere-box signed distance vs an exact reference (measured within about 2e-4).
DRAKE_TOLERANCE = 2e-4


def _point_segment_distance(points, a, b):
    ab = b - a
    s = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(points - (a + s[:, None] * ab), axis=1)


@pytest.mark.parametrize("tolerance", [0.005, 0.008])
def test_disc_cover_contains_the_disc_and_stays_within_tolerance(params, tolerance):
    g = params.geometry
    radius, height = g.quadrotor_radius, g.quadrotor_height
    capsules = disc_capsule_cover(radius, height, tolerance)
    assert max(capsule_overshoot(c, radius, height) for c in capsules) <= tolerance + 1e-12
    rng = np.random.default_rng(0)
    n = 40000
    angle, r, z = rng.uniform(0, 2 * np.pi, n), radius * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(-1, 1, n)
    solid = np.stack([r * np.cos(angle), r * np.sin(angle), 0.5 * height * z], axis=1)
    rim = np.stack([radius * np.cos(angle), radius * np.sin(angle), 0.5 * height * np.sign(z)], axis=1)
    side = np.stack([radius * np.cos(angle), radius * np.sin(angle), 0.5 * height * z], axis=1)
    points = np.concatenate([solid, rim, side])
    assert np.all(cylinder_signed_distance(points, radius, height) <= 1e-12)
    margin = np.full(len(points), -np.inf)
    for c in capsules:
        margin = np.maximum(margin, c.radius - _point_segment_distance(points, np.array(c.p_a), np.array(c.p_b)))
    assert margin.min() > 0.0  # every sampled point of the disc is inside the cover


class ExactDiscDistance:
    """Exact distance (m) of the tilted rotor disc to a box, as a second-order cone program (Clarabel)."""

    def __init__(self, radius, height):
        self.uv, self.w, self.b = cp.Variable(2), cp.Variable(), cp.Variable(3)
        self.centre, self.rotation = cp.Parameter(3), cp.Parameter((3, 3))
        self.lo, self.hi = cp.Parameter(3), cp.Parameter(3)
        a = self.centre + self.rotation[:, 0] * self.uv[0] + self.rotation[:, 1] * self.uv[1] \
            + self.rotation[:, 2] * self.w
        self.problem = cp.Problem(cp.Minimize(cp.norm(a - self.b)), [
            cp.norm(self.uv) <= radius, cp.abs(self.w) <= 0.5 * height, self.b >= self.lo, self.b <= self.hi])

    def __call__(self, x, boxes):
        self.centre.value, self.rotation.value = S.quadrotor_position(x), S.rotation_zyx(x[S.PHI])
        best = np.inf
        for lo, hi in boxes:
            self.lo.value, self.hi.value = np.asarray(lo, float), np.asarray(hi, float)
            self.problem.solve(solver="CLARABEL")
            best = min(best, float(self.problem.value))
        return best


def random_states(rng, count):
    """Poses around the tunnel: load anywhere near it, cable up to 0.6 rad from hanging, tilt up to 0.6 rad."""
    states = []
    for _ in range(count):
        x = S.hanging_state([rng.uniform(1.5, 4.5), rng.uniform(-0.8, 0.8), rng.uniform(0.8, 1.9)],
                            rng.uniform(0.2, 1.5))
        a, b = rng.uniform(-0.6, 0.6, 2)
        x[S.P] = [np.sin(b), -np.sin(a) * np.cos(b), -np.cos(a) * np.cos(b)]
        x[S.PHI] = [*rng.uniform(-0.6, 0.6, 2), rng.uniform(-np.pi, np.pi)]
        states.append(x)
    # symmetric poses: level, centred on the plates' y = 0 plane and x centre, yaw 0 (where box-box fails)
    for z, length in ((1.45, 0.2), (1.6, 0.3), (1.0, 1.0), (1.5, 0.17)):
        states.append(S.hanging_state([3.0, 0.0, z], length))
    return np.array(states)


@pytest.fixture(scope="module")
def scene_and_poses(params):
    rng = np.random.default_rng(7)
    states = random_states(rng, 160)
    scene = Scene.for_cable_lengths([TUNNEL], params.geometry, states[:, S.L])
    drake = {b: np.array([scene.distances(x)[b].distance for x in states]) for b in ("load", "cable", "quadrotor")}
    t = scene.plate_thickness
    # the same plates for the reference: gap faces at the tunnel's heights, thickness t behind them
    reference = clearances(states, [Tunnel(x=TUNNEL.x, y=TUNNEL.y, z=(TUNNEL.z[0] - t / 2, TUNNEL.z[1] + t / 2))],
                           params, thickness=t)
    return scene, states, drake, reference


def test_load_and_cable_distances_match_the_exact_reference(scene_and_poses):
    _, _, drake, reference = scene_and_poses
    for body in ("load", "cable"):
        separated = reference[body] > 0.0
        assert separated.sum() > 50 and (~separated).sum() > 5, body  # both cases are exercised
        np.testing.assert_allclose(drake[body][separated], reference[body][separated], rtol=0, atol=DRAKE_TOLERANCE)
        # touching or piercing a plate: Drake reports a penetration (a depth, where the reference says 0 - radius)
        assert np.all(drake[body][~separated] <= DRAKE_TOLERANCE), body


def test_quadrotor_distance_is_safe_and_within_the_cover_tolerance(params, scene_and_poses):
    scene, states, drake, reference = scene_and_poses
    g, t = params.geometry, scene.plate_thickness
    boxes = [((2.0, -0.5, 1.2 - t), (4.0, 0.5, 1.2)), ((2.0, -0.5, 1.8), (4.0, 0.5, 1.8 + t))]
    exact = ExactDiscDistance(g.quadrotor_radius, g.quadrotor_height)
    truth = np.array([exact(x, boxes) for x in states])
    separated = truth > 1e-6
    assert separated.sum() > 50 and (~separated).sum() > 5
    d = drake["quadrotor"]
    # safe: never farther than the disc; tight: at most the cover's tolerance nearer
    assert np.all(d[separated] <= truth[separated] + DRAKE_TOLERANCE)
    assert np.all(d[separated] >= truth[separated] - scene.quadrotor_tolerance - DRAKE_TOLERANCE)
    assert np.all(d[~separated] <= DRAKE_TOLERANCE)  # every overlap is seen
    # the sampled disc of pulley_verify.geometry can only overestimate the exact distance
    assert np.all(reference["quadrotor"][separated] >= truth[separated] - 1e-9)


def test_only_body_plate_pairs_are_queried(params):
    scene = Scene([TUNNEL, Tunnel(x=(5.0, 6.0), y=(-0.5, 0.5), z=(1.0, 1.5))], params.geometry, cable_capsules=4)
    scene.set_state(S.hanging_state([3.0, 0.0, 1.5], 0.3))
    pairs = scene.query_object().ComputeSignedDistancePairwiseClosestPoints()
    robot = len(scene.quadrotor_capsules) + 1 + 4
    assert len(pairs) == robot * 4  # each body geometry against each of the 4 plates, nothing else


def test_moving_tunnel_is_posed_at_its_time(params):
    moving = Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.2, 1.8), velocity=(0.5, 0.0, -0.1))
    x = S.hanging_state([3.3, 0.1, 1.3], 0.3)
    t = 0.8
    at_t = Scene([moving], params.geometry).distances(x, t)
    moved = Scene([moving.at(t)], params.geometry).distances(x, 0.0)
    for body in ("load", "cable", "quadrotor"):
        assert at_t[body].distance == pytest.approx(moved[body].distance, abs=1e-12)
    assert at_t["load"].distance != pytest.approx(Scene([moving], params.geometry).distances(x, 0.0)["load"].distance)


def test_the_certified_disc_bound_never_exceeds_drakes_distance_of_the_cover(params, scene_and_poses):
    """`geometry.disc_cover_clearance_bound` (what `plan` certifies collision-free by) is below Drake's distance of
    the verifier's capsule cover wherever it is positive, and at most minus the tolerances where Drake sees an
    overlap; on a level pose between the plates it is the exact gap less the cover's and Drake's tolerances. A
    moving tunnel's bound at time t equals the bound of the tunnel moved there."""
    scene, states, drake, _ = scene_and_poses
    bound = disc_cover_clearance_bound(states, [TUNNEL], params)
    d = drake["quadrotor"]
    positive = bound > 0.0
    assert positive.sum() > 50 and (~positive).sum() > 10  # both cases are exercised
    assert np.all(bound[positive] <= d[positive])  # strict: the bound carries Drake's tolerance itself
    assert np.all(bound[d <= 0.0] <= -scene.quadrotor_tolerance - DRAKE_DISTANCE_TOLERANCE + 1e-12)
    g = params.geometry
    level = S.hanging_state([3.0, 0.0, 1.0], 0.3)  # the disc's top 1.3 + 0.04 m, 0.46 m under the upper plate
    top = S.quadrotor_position(level[None])[0, 2] + 0.5 * g.quadrotor_height
    expected = (min(TUNNEL.z[1] - top, top - g.quadrotor_height - TUNNEL.z[0]) - scene.quadrotor_tolerance
                - DRAKE_DISTANCE_TOLERANCE)
    np.testing.assert_allclose(disc_cover_clearance_bound(level[None], [TUNNEL], params), [expected], atol=1e-12)
    moving = Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.2, 1.8), velocity=(0.5, 0.0, -0.1))
    np.testing.assert_allclose(disc_cover_clearance_bound(states, [moving], params, np.full(len(states), 0.8)),
                               disc_cover_clearance_bound(states, [moving.at(0.8)], params), atol=1e-12)
