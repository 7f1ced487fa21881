"""The fast verifier against the slow, readable one: `check_collisions` equals `check_collisions_reference` (samples,
refined gaps, per-body minima, first contact, closest pair, lower bound) on 20 seeded perturbed windows of a planned
paper run, about half of them touching a plate; its numpy bounds bracket Drake's distances at random poses; the
replay through Drake's C++ input systems equals the one through the Python adapter."""

from __future__ import annotations

import numpy as np
import pytest
from test_scene import random_states  # poses around the tunnel, symmetric ones included

from pulley_verify import state as S
from pulley_verify.geometry import BODIES, _segment_rectangle_distance, clearances
from pulley_verify.mpc import plan
from pulley_verify.multibody import drake_plant
from pulley_verify.multibody.drake_plant import DrakePlant, HifiPlant
from pulley_verify.multibody.scene import Scene
from pulley_verify.resources import data_dir
from pulley_verify.run_record import load_run
from pulley_verify.scenario import Tunnel, load_scenario
from pulley_verify.verify.clearance_bounds import distance_bounds, segment_box_distance
from pulley_verify.verify.collisions import check_collisions, check_collisions_reference, sample_indices
from pulley_verify.verify.perturb import perturbed_run, random_perturbation

WINDOWS = 20
#: Intervals (60 ms) of each perturbed window: 1.8 s around the tunnel passage.
WINDOW = 30


@pytest.fixture(scope="module")
def fig4a(tmp_path_factory, params):
    out = tmp_path_factory.mktemp("runs") / "fig4a"
    plan(load_scenario(data_dir("ocp") / "fig4a.toml"), out, params)
    return load_run(out)


def test_fast_collisions_equal_the_reference_on_perturbed_runs(fig4a, tmp_path):
    tunnel = fig4a.scenario.tunnels[0]
    pivot = (np.mean(tunnel.x), np.mean(tunnel.y), np.mean(tunnel.z))
    load_x = fig4a.trajectory.x[:, 0]
    inside = np.flatnonzero((load_x > tunnel.x[0] - 0.5) & (load_x < tunnel.x[1] + 0.5))
    rng = np.random.default_rng(2024)
    colliding = 0
    for k in range(WINDOWS):
        first = int(rng.integers(max(0, inside[0] - WINDOW // 2), min(inside[-1], len(fig4a.trajectory.u) - WINDOW)))
        run = load_run(perturbed_run(fig4a, random_perturbation(rng, pivot), tmp_path / f"run{k}",
                                     intervals=(first, first + WINDOW)))
        traj = run.trajectory
        idx = sample_indices(len(traj.t) - 1, run.substeps, 5)
        fast = check_collisions(traj.t_fine, traj.x_fine, idx, run.scenario, run.params)
        slow = check_collisions_reference(traj.t_fine, traj.x_fine, idx, run.scenario, run.params)
        assert fast.summary() == slow.summary(), k
        np.testing.assert_array_equal(fast.times, slow.times)
        colliding += not fast.collision_free
    assert 1 <= colliding <= WINDOWS - 1  # both outcomes occur (the planner keeps about 1 cm from the plates)


def test_numpy_bounds_bracket_drakes_distances(params):
    tunnels = [Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.2, 1.8)),
               Tunnel(x=(3.5, 5.0), y=(0.2, 1.0), z=(1.0, 1.6), velocity=(0.3, -0.1, 0.05))]
    rng = np.random.default_rng(11)
    states = random_states(rng, 200)
    times = rng.uniform(0.0, 2.0, len(states))
    scene = Scene.for_cable_lengths(tunnels, params.geometry, states[:, S.L])
    lower, upper = distance_bounds(states, times, scene)
    drake = scene.distances_along(states, times)
    t = scene.plate_thickness  # the exact reference, same plates: gap faces at the tunnels' heights
    exact = clearances(states, [Tunnel(x=u.x, y=u.y, z=(u.z[0] - t / 2, u.z[1] + t / 2), velocity=u.velocity)
                                for u in tunnels], params, times, thickness=t)
    for body in BODIES:
        d = np.array([c[body].distance for c in drake])
        assert np.all(lower[body] <= d), body  # certified: never above Drake's distance
        assert (d < 0.0).sum() > 5 and (d > 0.05).sum() > 50, body  # penetrations and clear poses both exercised
        separated = lower[body] > -np.inf
        assert np.median((d - lower[body])[separated]) < 0.01, body  # and useful
        if body != "quadrotor":  # the upper bounds: above the exact distance (the sampled disc's is not exact)
            apart = exact[body] > 0.0
            assert np.all(upper[body][apart] >= exact[body][apart]), body
            np.testing.assert_allclose(upper[body][apart], exact[body][apart], rtol=0.0, atol=3e-4)
    assert np.all(upper["quadrotor"] >= lower["quadrotor"])


def test_exact_segment_box_distance_equals_the_golden_section(params):
    rng = np.random.default_rng(3)
    a = rng.uniform(-1.0, 2.0, (500, 3))
    b = a + rng.normal(0.0, 0.7, (500, 3))
    b[:20] = a[:20]  # points
    b[20:40, 0] = a[20:40, 0]  # segments in a plane x = const
    lo, hi = np.array([0.0, 0.0, 0.4]), np.array([1.0, 1.0, 0.6])
    exact = segment_box_distance(a, b, np.broadcast_to(lo, (500, 1, 3)), np.broadcast_to(hi, (500, 1, 3)))[:, 0]
    golden = _segment_rectangle_distance(a, b, (0.0, 1.0), (0.0, 1.0), 0.5, 0.1)
    np.testing.assert_allclose(exact, golden, rtol=0.0, atol=1e-12)
    assert (exact == 0.0).sum() >= 5 and (exact > 0.1).sum() > 100  # piercing and clear segments both


@pytest.mark.parametrize("plant_class", [DrakePlant, HifiPlant])
def test_replay_through_drakes_input_systems_equals_the_python_adapter(params, monkeypatch, plant_class):
    x = S.hanging_state([0.0, 0.0, 1.0], 0.8)
    x[S.P] = [np.sin(-0.3), -np.sin(0.2) * np.cos(-0.3), -np.cos(0.2) * np.cos(-0.3)]
    x[S.PHI] = [0.1, -0.2, 0.4]
    x[S.V_L] = [0.5, -0.2, 0.3]
    x[S.OMEGA] = np.cross(x[S.P], [0.4, -0.3, 0.2])
    x[S.OMEGA_B] = [0.3, -0.5, 0.2]
    u = np.array([12.0, 0.02, -0.03, 0.01, 0.04])
    fast = plant_class(params, 0.06, 0.001)
    assert drake_plant.body_fixed_input_gains(fast.model) is not None
    monkeypatch.setattr(drake_plant, "body_fixed_input_gains", lambda model: None)
    slow = plant_class(params, 0.06, 0.001)
    np.testing.assert_allclose(fast.advance(x, u), slow.advance(x, u), rtol=0.0, atol=1e-12)
