"""`pulley_verify.verify.tunnels`: through a tunnel between its plates, not over, under or around it, in any
direction, for a moving tunnel too; on constructed straight-line flights whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.scenario import Tunnel
from pulley_verify.verify.tunnels import in_the_way, through_tunnels, through_tunnels_in_the_way, tunnel_passages

#: The fig4a tunnel: x in [2, 4], y in [-0.5, 0.5], plates at 1.2 and 1.8 m.
TUNNEL = Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.2, 1.8))


def _flight(points: list, cable: float | list = 0.2, samples: int = 601) -> tuple[np.ndarray, np.ndarray]:
    """Fine samples (t, x) of the load along the polyline ``points`` (m) in 6 s, the cable hanging straight down
    (the quadrotor ``cable`` m above the load), or tilted by the unit vectors of ``cable`` when it is a list."""
    t = np.linspace(0.0, 6.0, samples)
    knots = np.linspace(0.0, 6.0, len(points))
    load = np.stack([np.interp(t, knots, [p[i] for p in points]) for i in range(3)], axis=1)
    x = np.zeros((samples, S.NX))
    x[:, S.X_L] = load
    direction = np.array([0.0, 0.0, -1.0]) if not isinstance(cable, list) else -np.asarray(cable[1], dtype=float)
    x[:, S.P] = direction / np.linalg.norm(direction)
    x[:, S.L] = cable if not isinstance(cable, list) else cable[0]
    return t, x


def test_a_straight_flight_between_the_plates_is_through():
    t, x = _flight([(0.0, 0.0, 1.3), (6.0, 0.0, 1.3)], cable=0.3)  # load 1.3, quadrotor 1.6
    assert through_tunnels(t, x, [TUNNEL]) is True
    assert tunnel_passages(t, x, [TUNNEL])[0].reason == ""


@pytest.mark.parametrize(("points", "cable", "reason"), [
    # like the 0.40 m x 2 m detour of the committed feasibility map: cable below the gap, all over the upper plate
    ([(0.0, 0.0, 1.0), (2.0, 0.0, 1.9), (4.0, 0.0, 1.9), (6.0, 0.0, 1.0)], 0.35, "over the upper plate"),
    # the load between the plates, the quadrotor above the upper one (cable through the plate)
    ([(0.0, 0.0, 1.5), (6.0, 0.0, 1.5)], 0.5, "over the upper plate"),
    # under the lower plate
    ([(0.0, 0.0, 0.6), (6.0, 0.0, 0.6)], 0.4, "under the lower plate"),
    # around the side (y = 0.7), between the plates' heights
    ([(0.0, 0.7, 1.4), (6.0, 0.7, 1.4)], 0.2, "never entered"),
    # in at the entrance, back out of it
    ([(0.0, 0.0, 1.4), (3.0, 0.0, 1.4), (0.0, 0.0, 1.4)], 0.2, "turned back"),
    # stopped inside
    ([(0.0, 0.0, 1.4), (3.0, 0.0, 1.4)], 0.2, "stopped inside"),
    # the load under the lower plate outside the footprint, its cable entering the footprint under it
    ([(1.8, 0.0, 0.9), (1.8, 0.0, 0.9)], [0.5, (0.8, 0.0, 0.6)], "under the lower plate"),
])
def test_a_flight_not_between_the_plates_is_not_through(points, cable, reason):
    t, x = _flight(points, cable)
    (passage,) = tunnel_passages(t, x, [TUNNEL])
    assert passage.through is False and reason in passage.reason, passage
    assert through_tunnels(t, x, [TUNNEL]) is False


def test_the_shortest_cable_below_the_gap_is_not_enough():
    """The old closed-loop judge ("the shortest cable is below the gap") passed the over-the-plate detour."""
    t, x = _flight([(0.0, 0.0, 1.0), (2.0, 0.0, 1.9), (4.0, 0.0, 1.9), (6.0, 0.0, 1.0)], 0.35)
    assert x[:, S.L].min() < TUNNEL.gap
    assert through_tunnels(t, x, [TUNNEL]) is False


@pytest.mark.parametrize("direction", ["+x", "-x", "+y", "-y"])
def test_any_travel_direction(direction):
    axis, sign = {"x": 0, "y": 1}[direction[1]], 1.0 if direction[0] == "+" else -1.0
    # the tunnel 2..4 m from the origin along the direction, 1 m wide across it
    along = (2.0, 4.0) if sign > 0 else (-4.0, -2.0)
    tunnel = Tunnel(x=along, y=(-0.5, 0.5), z=(1.2, 1.8)) if axis == 0 else Tunnel(x=(-0.5, 0.5), y=along,
                                                                                  z=(1.2, 1.8))
    end = [0.0, 0.0, 1.3]
    end[axis] = 6.0 * sign
    t, x = _flight([(0.0, 0.0, 1.3), tuple(end)], 0.3)
    assert through_tunnels(t, x, [tunnel]) is True
    over = [0.0, 0.0, 1.9]
    over[axis] = 3.0 * sign
    t, x = _flight([(0.0, 0.0, 1.3), tuple(over), tuple(end)], 0.3)
    assert through_tunnels(t, x, [tunnel]) is False
    # through at 90 degrees to the tunnel's axis: in at one long side, out at the other
    across = [0.0, 0.0, 1.3]
    across[axis] = 3.0 * sign
    start, stop = list(across), list(across)
    start[1 - axis], stop[1 - axis] = -2.0, 2.0
    t, x = _flight([tuple(start), tuple(stop)], 0.3)
    assert through_tunnels(t, x, [tunnel]) is True


def test_a_moving_tunnel_is_judged_in_its_own_frame():
    moving = Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.2, 1.8), velocity=(0.0, 0.0, 0.1))  # rises 0.6 m in 6 s
    # at a constant height of 1.5 m: between the plates at first, under the lower one once it has risen 0.3 m
    t, x = _flight([(0.0, 0.0, 1.5), (6.0, 0.0, 1.5)], 0.1)
    assert through_tunnels(t, x, [TUNNEL]) is True
    (passage,) = tunnel_passages(t, x, [moving])
    assert not passage.through and "under the lower plate" in passage.reason
    # climbing with it: through
    t, x = _flight([(0.0, 0.0, 1.5), (6.0, 0.0, 2.1)], 0.1)
    assert through_tunnels(t, x, [moving]) is True


def test_two_tunnels_each_judged_and_none_without_tunnels():
    second = Tunnel(x=(5.0, 5.5), y=(-0.5, 0.5), z=(1.5, 1.9))
    t, x = _flight([(0.0, 0.0, 1.3), (4.5, 0.0, 1.3), (4.6, 0.0, 1.6), (7.0, 0.0, 1.6)], 0.15)
    assert [p.through for p in tunnel_passages(t, x, [TUNNEL, second])] == [True, True]
    t, x = _flight([(0.0, 0.0, 1.3), (7.0, 0.0, 1.3)], 0.15)  # under the second tunnel's lower plate
    assert [p.through for p in tunnel_passages(t, x, [TUNNEL, second])] == [True, False]
    assert through_tunnels(t, x, [TUNNEL, second]) is False
    assert through_tunnels(t, x, []) is None


def test_only_tunnels_the_start_goal_line_crosses_must_be_passed_through():
    """A tunnel beside the straight start-goal line (lateral offset beyond half its width) is not in the way: going
    beside it is as required; a tunnel the line crosses must be passed through; a moving one is always in the way."""
    beside = Tunnel(x=(2.0, 4.0), y=(0.6, 1.4), z=(1.2, 1.8))  # offset 1.0 m, half width 0.4 m
    start, goal = np.array([0.0, 0.0, 1.3]), np.array([6.0, 0.0, 1.3])
    assert in_the_way(TUNNEL, start, goal) and not in_the_way(beside, start, goal)
    assert in_the_way(beside, start, np.array([6.0, 2.0, 1.3]))  # a diagonal line crosses it
    assert in_the_way(Tunnel(x=beside.x, y=beside.y, z=beside.z, velocity=(0.0, -0.1, 0.0)), start, goal)
    t, x = _flight([(0.0, 0.0, 1.3), (6.0, 0.0, 1.3)], 0.3)  # through TUNNEL, beside the other
    assert through_tunnels(t, x, [TUNNEL, beside]) is False
    assert through_tunnels_in_the_way(t, x, [TUNNEL, beside], start, goal) is True
    t, x = _flight([(0.0, 0.0, 1.3), (6.0, 0.0, 1.3)], 0.6)  # the cable through TUNNEL's upper plate
    assert through_tunnels_in_the_way(t, x, [TUNNEL, beside], start, goal) is False
    assert through_tunnels_in_the_way(t, x, [], start, goal) is None
