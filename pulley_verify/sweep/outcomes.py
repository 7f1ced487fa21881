"""The outcome of a sweep case: the one place that defines the outcome set and how a checked run maps onto it.

A case's outcome is the first that applies, in this order (so a collision hides a slack cable, a slack cable a
missed goal):

- ``collided``: some body touches or penetrates a plate (Drake's signed distance; with ``check = "analytic"``,
  `pulley_verify.geometry.clearances`, or the rotor disc not certified clear by
  `pulley_verify.geometry.disc_cover_clearance_bound`);
- ``failed``: the run raised, or its worker died, or it ended with a status other than completed or blocked
  (diverged, stopped by solver faults), or `verify` could not read it;
- ``slack``: the cable tension of (6) is <= 0 at some 1 ms plant sample (the model's motion is not physics there);
- ``step_defect``: on a plant that is the model (`plant_is_model`), a step of the recorded run disagrees with Drake's
  replay of it beyond `verify`'s tolerance (the record does not follow the model's physics);
- ``blocked``: the planner stopped the vehicle clear of a tunnel it cannot pass (status ``blocked: ...``);
- ``stalled``: completed, but the load ended farther from the goal than the goal tolerance;
- ``passed``: completed, goal reached.

"Clean" is `verify`'s whole verdict (collision, slack cable, step defect): a run `verify` fails is never ``passed``
nor ``blocked``, with one exception by design: on a plant that is not the model (``drake-hifi``, a load-mass or
pulley-inertia factor other than 1) every step differs from the model's replay, and that difference is the
mismatch the sweep measures (the ``max_step_defect`` column), not a defect of the run. Whether a passed run went
*through* its tunnels (rather than over or around them) is the separate column ``through_tunnels``
(`pulley_verify.verify.tunnels.through_tunnels`).
"""

from __future__ import annotations

#: Outcomes, best first (a tie between outcomes goes to the later one).
OUTCOMES = ("passed", "blocked", "stalled", "step_defect", "slack", "collided", "failed")
#: One-line meaning of each outcome (table legends, docs).
MEANINGS = {
    "passed": "goal reached, verify passed (no collision, taut cable, steps consistent)",
    "blocked": "stopped clear of a tunnel it cannot pass, verify passed",
    "stalled": "goal not reached, verify passed",
    "step_defect": "a recorded step disagrees with Drake's replay beyond the tolerance (model plant)",
    "slack": "the cable tension is <= 0 at some 1 ms sample",
    "collided": "a body touches or penetrates a plate",
    "failed": "the run raised, diverged, was stopped by solver faults, or could not be checked",
}
#: Short labels (Markdown cells, figure annotations).
LABELS = {"passed": "pass", "blocked": "block", "stalled": "stall", "step_defect": "DEFECT", "slack": "SLACK",
          "collided": "COLL", "failed": "FAIL"}
#: Figure colours.
COLORS = {"passed": "#2e8b57", "blocked": "#2e86c1", "stalled": "#e67e22", "step_defect": "#8e44ad",
          "slack": "#f1c40f", "collided": "#c0392b", "failed": "#7f8c8d"}
#: Outcome names written by earlier versions of the sweep, read as today's.
RENAMED = {"not_reached": "stalled"}
#: A run's status when the planner stopped in front of an impassable tunnel starts with this.
BLOCKED_STATUS = "blocked"


#: Plant models that integrate the MPC's own model (1)-(6): a replay of their runs agrees to integration error.
MODEL_PLANTS = ("closed_form", "drake")


def plant_is_model(plant) -> bool:
    """Whether ``plant`` (`pulley_verify.scenario.PlantSettings`) flies the MPC's model itself: a model plant, no
    parameter factor, pulley free."""
    return (plant.model in MODEL_PLANTS and plant.load_mass_factor == 1.0 and plant.pulley_inertia_factor == 1.0
            and not plant.lock_pulley)


def canonical(outcome: str) -> str:
    """``outcome`` as named today (a table written before a rename still reads)."""
    return RENAMED.get(outcome, outcome)


#: Longest reason kept in the table (characters).
MAX_REASON = 300


def one_line(text: str, limit: int = MAX_REASON) -> str:
    """``text`` on one line (a table row is one line of the file), at most ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def outcome_of(result: dict, contact: str = "") -> tuple[str, str]:
    """(outcome, reason) of a checked run: ``result`` holds its summary's ``status``, ``reached``,
    ``final_error_m`` and its check's ``collision_free``, ``min_clearance_m``, ``taut``, ``min_tension_N``,
    ``step_consistent``, ``max_step_defect``, ``plant_is_model`` (`plant_is_model`; True when missing) and
    ``verify_error`` (why `verify` could not read the run; "" or missing when it could). Any of the check's keys but
    the first two may be missing or None: not checked. ``contact``
    describes the first contact, if any."""
    status = str(result["status"])
    if not result["collision_free"]:
        clearance = result.get("min_clearance_m")
        where = contact or f"{result.get('closest_body') or 'a body'} reaches a plate"
        depth = "" if clearance is None else f" (min clearance {clearance * 100:.2f} cm)"
        return "collided", where + depth
    if status != "completed" and not status.startswith(BLOCKED_STATUS):
        return "failed", one_line(status)
    if result.get("verify_error"):
        return "failed", one_line(f"not verified: {result['verify_error']}")
    if result.get("taut") is False:
        tension = result.get("min_tension_N")
        return "slack", "slack cable" + ("" if tension is None else f" (min tension {tension:.2f} N)")
    if result.get("step_consistent") is False and result.get("plant_is_model", True):
        defect = result.get("max_step_defect")
        return "step_defect", "step defect over tolerance" + ("" if defect is None else f" (max {defect:.2e})")
    if status.startswith(BLOCKED_STATUS):
        return "blocked", one_line(status)
    if not result["reached"]:
        return "stalled", f"final error {result['final_error_m']:.3f} m"
    return "passed", ""
