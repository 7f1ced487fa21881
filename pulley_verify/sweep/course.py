"""Course keys of a sweep: how many of the tunnels a case keeps, where its goal lies beyond them, how long it flies,
and in which direction it travels. They act on a case's scenario data after every other key.

- ``tunnels.count`` (integer): the case keeps the first ``count`` tunnels of its scenario (0 .. the number the base,
  with the sweep's overrides, has).
- ``course.run_out`` (m, > 0): the goal's x is the exit (largest x) of the last kept tunnel plus this; without
  tunnels, the start's x plus this. The goal's y and z keep their values.
- ``course.time_per_metre`` (s/m, > 0): the duration is this times the horizontal distance from start to goal.
- ``course.direction`` (``"+x"``, ``"-x"``, ``"+y"``, ``"-y"``): the whole course (goal, tunnels and their
  velocities) turned about the vertical through the start's load position, by 0, 180, 90 or 270 degrees, so that
  what the other keys laid out along +x is flown along that direction. A sweep is written along +x and flown in any.

In that order: the count first (so ``run_out`` sees the kept tunnels), the turn last.
"""

from __future__ import annotations

from typing import Any

import numpy as np

COUNT_KEY = "tunnels.count"
#: Travel directions -> turn about the vertical (degrees, counter-clockwise seen from above).
DIRECTIONS = {"+x": 0, "+y": 90, "-x": 180, "-y": 270}
#: Course keys (``course.<name>``) -> what their value must be.
COURSE_KEYS = {"direction": "one of " + ", ".join(repr(d) for d in DIRECTIONS), "run_out": "a number > 0 (m)",
               "time_per_metre": "a number > 0 (s/m)"}
#: Keys each course key takes over (so setting both is a conflict).
REPLACES = {"course.run_out": ("goal.load_position", "goal.load_position[0]"), "course.time_per_metre": ("duration",)}


def is_course_key(key: str) -> bool:
    """Whether ``key`` is one of this module's keys (``tunnels.count`` or ``course.*``)."""
    return key == COUNT_KEY or key.startswith("course.")


def check_value(key: str, value: Any, tunnels: int, error) -> None:
    """Raise ``error(reason)`` unless ``value`` suits the course key ``key``; ``tunnels`` is how many tunnels the base
    (with the sweep's overrides) has."""
    if key == COUNT_KEY:
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= tunnels:
            raise error(f"expected an integer from 0 to {tunnels} (the tunnels the base and the overrides have)")
        return
    name = key.removeprefix("course.")
    if name not in COURSE_KEYS:
        raise error(f"not a course key: expected course.{', course.'.join(COURSE_KEYS)}")
    if name == "direction":
        if value not in DIRECTIONS:
            raise error(f"expected {COURSE_KEYS[name]}")
    elif isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
        raise error(f"expected {COURSE_KEYS[name]}")


def _turn(point: list, centre: list, degrees: int) -> list[float]:
    """``point`` [x, y, ...] turned about the vertical through ``centre`` (exact for multiples of 90 degrees)."""
    c, s = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[degrees]
    dx, dy = float(point[0]) - centre[0], float(point[1]) - centre[1]
    return [round(centre[0] + c * dx - s * dy, 12), round(centre[1] + s * dx + c * dy, 12), *point[2:]]


def apply_course(data: dict, course: dict[str, Any]) -> None:
    """Apply the course keys ``course`` (key -> value) to the scenario data ``data`` in place."""
    if COUNT_KEY in course:
        data["tunnels"] = data["tunnels"][: course[COUNT_KEY]]
    start = [float(v) for v in data["start"]["load_position"]]
    goal = [float(v) for v in data["goal"]["load_position"]]
    if "course.run_out" in course:
        exits = [float(t["x"][1]) for t in data["tunnels"]]
        goal[0] = round(max(exits, default=start[0]) + float(course["course.run_out"]), 12)
    if "course.time_per_metre" in course:
        distance = float(np.hypot(goal[0] - start[0], goal[1] - start[1]))
        data["duration"] = round(float(course["course.time_per_metre"]) * distance, 9)
    degrees = DIRECTIONS[course.get("course.direction", "+x")]
    if degrees:
        goal = _turn(goal, start, degrees)
        for tunnel in data["tunnels"]:
            corners = [_turn([x, y], start, degrees) for x in tunnel["x"] for y in tunnel["y"]]
            tunnel["x"] = [min(c[0] for c in corners), max(c[0] for c in corners)]
            tunnel["y"] = [min(c[1] for c in corners), max(c[1] for c in corners)]
            if "velocity" in tunnel:
                vx, vy = _turn(tunnel["velocity"][:2], [0.0, 0.0], degrees)
                tunnel["velocity"] = [vx, vy, tunnel["velocity"][2]]
    data["goal"]["load_position"] = goal
