"""Sweep files: strict validation (one-line errors, exit 2, nothing written), case expansion (derived tunnel keys,
seeded draws, seeds, stable ids), the results table's repair, and the summary's numbers. No Dask here."""

from __future__ import annotations

import csv
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pulley_verify.cli import main
from pulley_verify.errors import ConfigError
from pulley_verify.sweep.outcomes import OUTCOMES, outcome_of, plant_is_model
from pulley_verify.sweep.spec import load_sweep, packaged_sweeps, parse_key, resolve_spec_path
from pulley_verify.sweep.summary import current_rows, feasibility, levels
from pulley_verify.sweep.table import ResultsTable, read_rows, table_columns

GOOD = """
base = "fig4a.toml"
[overrides]
duration = 4.0
[grid]
"tunnels[0].gap" = [0.4, 0.6]
"""


def _write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


# (name, sweep text, fragment of the one-line message)
BAD_SPECS = [
    ("not TOML", "base = \n", "not valid TOML"),
    ("no base", "[grid]\nduration = [4.0]\n", "base: required key is missing"),
    ("missing base file", 'base = "nowhere.toml"\n', "base = 'nowhere.toml': file not found"),
    ("unknown top-level key", 'base = "fig4a.toml"\nseed = 3\n', "seed: unknown key"),
    ("misspelt top-level key", 'base = "fig4a.toml"\nkeep_run = "all"\n', "did you mean 'keep_runs'"),
    ("bad keep_runs", 'base = "fig4a.toml"\nkeep_runs = "some"\n', "keep_runs = 'some': must be one of"),
    ("zero seeds", 'base = "fig4a.toml"\nseeds = 0\n', "seeds = 0: must be >= 1"),
    ("grid not a list", 'base = "fig4a.toml"\n[grid]\nduration = 4.0\n', "grid.duration = 4.0: expected a non-empty"),
    ("empty grid", 'base = "fig4a.toml"\n[grid]\nduration = []\n', "grid.duration = []: expected a non-empty"),
    ("duplicate grid values", 'base = "fig4a.toml"\n[grid]\nduration = [4.0, 4.0]\n', "has duplicate values"),
    ("unknown scenario key", 'base = "fig4a.toml"\n[grid]\nduraton = [4.0]\n', "did you mean 'duration'"),
    ("unknown table", 'base = "fig4a.toml"\n[grid]\n"plnt.step" = [0.001]\n', "no 'plnt' in the base"),
    ("unknown key in a table", 'base = "fig4a.toml"\n[grid]\n"plant.load_mass_factr" = [1.2]\n',
     "plant.load_mass_factr: unknown key; did you mean 'load_mass_factor'"),
    ("bad key syntax", 'base = "fig4a.toml"\n[grid]\n"tunnels[a].gap" = [0.4]\n', "bad key segment"),
    ("tunnel index out of range", 'base = "fig4a.toml"\n[grid]\n"tunnels[1].gap" = [0.4]\n',
     "index 1 out of range: the base has 1 tunnels"),
    ("negative derived gap", 'base = "fig4a.toml"\n[grid]\n"tunnels[0].gap" = [0.4, -0.1]\n',
     'grid.tunnels[0].gap = -0.1: must be > 0'),
    ("derived gap not a number", 'base = "fig4a.toml"\n[grid]\n"tunnels[0].length" = ["long"]\n',
     "grid.tunnels[0].length = 'long': expected a number"),
    ("derived key and its interval", 'base = "fig4a.toml"\n[overrides]\n"tunnels[0].z" = [1.2, 1.8]\n'
     '[grid]\n"tunnels[0].gap" = [0.4]\n', "grid.tunnels[0].gap: conflicts with overrides.tunnels[0].z"),
    ("one key twice", 'base = "fig4a.toml"\n[overrides]\nduration = 4.0\n[grid]\nduration = [5.0]\n',
     "grid.duration: already set by overrides.duration"),
    ("value rejected by the scenario", 'base = "fig4a.toml"\n[grid]\n"horizon.N" = [20, 1]\n',
     "horizon.N = 1: must be >= 2 (in the case horizon.N = 1)"),
    ("wrong value type", 'base = "fig4a.toml"\n[grid]\n"plant.load_mass_factor" = ["heavy"]\n',
     "plant.load_mass_factor = 'heavy': expected a number"),
    ("mismatch factor zero", 'base = "fig4a.toml"\n[grid]\n"plant.load_mass_factor" = [0.0]\n',
     "plant.load_mass_factor = 0.0: must be > 0"),
    ("bad parameter override", 'base = "fig4a.toml"\n[grid]\n"params.pulley.radius" = [-0.02]\n',
     "pulley.radius = -0.02: must be > 0"),
    ("unknown parameter table", 'base = "fig4a.toml"\n[grid]\n"params.pully.radius" = [0.03]\n',
     "did you mean 'pulley'"),
    ("gap makes the start intersect", 'base = "fig4a.toml"\n[overrides]\n"tunnels[0].entrance" = -0.3\n',
     "start.load_position = [0.0, 0.0, 1.0]: the system hanging there"),
    ("unknown distribution", 'base = "fig4a.toml"\n[random]\ndraws = 2\n"measurement.position_noise" = '
     '{ gaussian = [0.0, 1.0] }\n', "expected one distribution"),
    ("inverted uniform", 'base = "fig4a.toml"\n[random]\ndraws = 2\n"measurement.position_noise" = '
     '{ uniform = [0.01, 0.0] }\n', "must be an increasing interval"),
    ("loguniform from zero", 'base = "fig4a.toml"\n[random]\ndraws = 2\n"plant.pulley_inertia_factor" = '
     '{ loguniform = [0.0, 4.0] }\n', "needs low > 0"),
    ("random keys without draws", 'base = "fig4a.toml"\n[random]\n"measurement.position_noise" = '
     '{ uniform = [0.0, 0.01] }\n', "random.draws = 0: must be >= 1"),
    ("draws without keys", 'base = "fig4a.toml"\n[random]\ndraws = 3\n', "random draws of no key"),
    ("seeds and measurement.seed", 'base = "fig4a.toml"\nseeds = 2\n[grid]\n"measurement.seed" = [1, 2]\n',
     "conflicts with grid.measurement.seed"),
    ("params as a table", 'base = "fig4a.toml"\n[params]\npulley = 1\n', "expected a parameter file name"),
    ("bad direction", 'base = "fig4a.toml"\n[grid]\n"course.direction" = ["+x", "+z"]\n',
     "grid.course.direction = '+z': expected one of '+x', '+y', '-x', '-y'"),
    ("unknown course key", 'base = "fig4a.toml"\n[grid]\n"course.speed" = [1.0]\n', "not a course key"),
    ("negative run-out", 'base = "fig4a.toml"\n[overrides]\n"course.run_out" = -1.0\n',
     "overrides.course.run_out = -1.0: expected a number > 0 (m)"),
    ("tunnel count beyond the base", 'base = "fig4a.toml"\n[random]\ndraws = 2\n"tunnels.count" = '
     '{ integers = [1, 2] }\n', "random.tunnels.count = 2: expected an integer from 0 to 1"),
    ("spacing of the first tunnel", 'base = "fig4a.toml"\n[grid]\n"tunnels[0].spacing" = [2.0]\n',
     "tunnels[0] has none"),
    ("spacing and entrance of one tunnel", 'base = "two.toml"\n[grid]\n"tunnels[1].entrance" = [5.0]\n'
     '"tunnels[1].spacing" = [1.0]\n', "grid.tunnels[1].spacing: conflicts with grid.tunnels[1].entrance"),
    ("run-out and the goal", 'base = "fig4a.toml"\n[overrides]\n"course.run_out" = 2.0\n[grid]\n'
     '"goal.load_position[0]" = [5.0]\n', "grid.goal.load_position[0]: conflicts with overrides.course.run_out"),
    ("time per metre and duration", 'base = "fig4a.toml"\n[overrides]\nduration = 5.0\n[grid]\n'
     '"course.time_per_metre" = [1.5]\n', "grid.course.time_per_metre: conflicts with overrides.duration"),
    ("an overridden tunnel's key beyond the list", 'base = "fig4a.toml"\n[overrides]\n'
     'tunnels = [{ x = [2.0, 3.0], y = [-0.5, 0.5], z = [1.2, 1.8] }]\n[grid]\n"tunnels[1].gap" = [0.4]\n',
     "index 1 out of range: the base has 1 tunnels"),
]
#: A base of two tunnels, copied beside the sweep files of the tests that name it.
TWO_TUNNELS = Path(__file__).resolve().parent / "scenarios" / "two_tunnels.toml"


@pytest.mark.parametrize(("name", "text", "fragment"), BAD_SPECS, ids=[c[0] for c in BAD_SPECS])
def test_bad_sweep_is_exit_2_one_line_nothing_written(capsys, tmp_path, name, text, fragment):
    (tmp_path / "two.toml").write_bytes(TWO_TUNNELS.read_bytes())
    spec = _write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("pulley-verify: error: ") and str(spec) in err
    assert fragment in err, err
    assert not out.exists()


def test_bad_command_line_options_are_exit_2_nothing_written(capsys, tmp_path, monkeypatch):
    from pulley_verify.sweep import runner

    monkeypatch.setattr(runner, "CONNECT_TIMEOUT_S", 2.0)  # a refused connection is retried until then
    spec, out = _write(tmp_path, GOOD), tmp_path / "out"
    for options, fragment in ((["--workers", "0"], "--workers = 0: must be >= 1"),
                              (["--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "--workers = 2"),
                              (["--scheduler-file", str(tmp_path / "none.json")], "file not found"),
                              (["--scheduler", "tcp://127.0.0.1:1"], "cannot connect to a Dask scheduler")):
        assert main(["sweep", str(spec), "--out", str(out), "--quiet", *options]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert fragment in err[-1] and err[-1].startswith("pulley-verify: error: ")
        assert not out.exists()
    assert main(["sweep", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    assert "file not found" in capsys.readouterr().err


def test_the_packaged_sweeps_load_and_are_found_by_name():
    names = {p.stem for p in packaged_sweeps()}
    assert {"smoke", "feasibility", "robustness", "campaign"} <= names
    assert resolve_spec_path("smoke") == resolve_spec_path("smoke.toml")
    smoke = load_sweep(resolve_spec_path("smoke"))
    assert len(smoke.cases()) >= 8
    feasibility_map = load_sweep(resolve_spec_path("feasibility"))
    assert {"tunnels[0].gap", "tunnels[0].length"} <= set(feasibility_map.grid)
    assert len(load_sweep(resolve_spec_path("robustness")).cases()) == 64


def test_derived_tunnel_keys_map_onto_the_intervals(tmp_path):
    spec = load_sweep(_write(tmp_path, """
        base = "fig4a.toml"
        [overrides]
        "tunnels[0].lateral_offset" = 0.2
        [grid]
        "tunnels[0].gap" = [0.4]
        "tunnels[0].length" = [3.0]
        "tunnels[0].mid_height" = [1.6]
        "tunnels[0].entrance" = [2.5]
        "tunnels[0].width" = [0.8]
        "start.load_position[1]" = [0.1]
        "params.pulley.radius" = [0.03]
    """))
    (case,) = spec.cases()
    tunnel = case.scenario.tunnels[0]
    assert tunnel.z == (1.4, 1.8) and tunnel.x == (2.5, 5.5) and tunnel.y == (-0.2, 0.6)
    assert case.scenario.start_load_position.tolist() == [0.0, 0.1, 1.0]
    assert case.params.r == 0.03 and case.scenario.duration == 10.0
    # what a case does not set keeps the base's value: the entrance for a length, the mid-height for a gap
    (only_length,) = load_sweep(_write(tmp_path, 'base = "fig4a.toml"\n[grid]\n"tunnels[0].length" = [1.0]\n'
                                       '"tunnels[0].gap" = [0.3]\n', "b.toml")).cases()
    assert only_length.scenario.tunnels[0].x == (2.0, 3.0) and only_length.scenario.tunnels[0].z == (1.35, 1.65)


def test_cases_cross_grid_draws_and_seeds_with_stable_ids(tmp_path):
    text = """
        base = "fig4a.toml"
        seeds = 2
        [grid]
        "tunnels[0].gap" = [0.4, 0.6]
        [random]
        draws = {draws}
        seed = 3
        "measurement.position_noise" = {{ uniform = [0.0, 0.01] }}
        "measurement.delay_steps" = {{ integers = [0, 2] }}
        "plant.load_mass_factor" = {{ choice = [1.0, 1.2] }}
    """
    cases = load_sweep(_write(tmp_path, text.format(draws=3))).cases()
    assert len(cases) == 2 * 3 * 2 == len({c.case_id for c in cases})
    assert [c.index for c in cases] == list(range(12))
    assert {c.values["seed"] for c in cases} == {0, 1} == {c.scenario.measurement.seed for c in cases}
    for case in cases:
        assert 0.0 <= case.values["measurement.position_noise"] <= 0.01
        assert case.values["measurement.delay_steps"] in (0, 1, 2)
        assert case.scenario.plant.load_mass_factor == case.values["plant.load_mass_factor"]
    again = load_sweep(_write(tmp_path, text.format(draws=3), "again.toml")).cases()
    assert [c.case_id for c in again] == [c.case_id for c in cases]  # ids depend on the parameters only
    more = load_sweep(_write(tmp_path, text.format(draws=5), "more.toml")).cases()
    assert {c.case_id for c in cases} <= {c.case_id for c in more}  # more draws keep the earlier ones
    # equal cases merge: a grid value equal to the base's gives the same id as the base itself
    same = load_sweep(_write(tmp_path, 'base = "fig4a.toml"\n[grid]\n"tunnels[0].gap" = [0.6]\n', "g.toml"))
    plain = load_sweep(_write(tmp_path, 'base = "fig4a.toml"\n[grid]\n"tunnels[0].z" = [[1.2, 1.8]]\n', "z.toml"))
    assert same.cases()[0].case_id == plain.cases()[0].case_id


def test_course_keys_count_place_time_and_turn_the_course(tmp_path):
    """Two tunnels added by an override, the second placed by its spacing, the goal beyond the last kept one, the
    duration from the distance, and the whole course turned to each direction about the start."""
    spec = load_sweep(_write(tmp_path, """
        base = "fig4a.toml"
        [overrides]
        tunnels = [{ x = [2.0, 4.0], y = [-0.5, 0.5], z = [1.2, 1.8] },
                   { x = [6.0, 8.0], y = [-0.5, 0.5], z = [1.2, 1.8], velocity = [0.1, 0.2, 0.0] }]
        "course.run_out" = 2.0
        "course.time_per_metre" = 1.5
        "start.load_position" = [1.0, 1.0, 1.2]
        [grid]
        "tunnels.count" = [1, 2]
        "course.direction" = ["+x", "+y", "-x", "-y"]
        "tunnels[0].entrance" = [2.5]
        "tunnels[0].lateral_offset" = [1.3]
        "tunnels[1].spacing" = [1.5]
        "tunnels[1].length" = [0.5]
    """))
    cases = spec.cases()
    assert len(cases) == 8
    by = {(len(c.scenario.tunnels), c.values["course.direction"]): c.scenario for c in cases}
    one, two = by[(1, "+x")], by[(2, "+x")]
    assert one.tunnels[0].x == (2.5, 4.5) and one.tunnels[0].y == (0.8, 1.8)
    assert one.goal_load_position.tolist() == [6.5, 0.0, 1.0] and one.duration == pytest.approx(1.5 * np.hypot(5.5, 1))
    assert two.tunnels[1].x == (6.0, 6.5) and two.tunnels[1].velocity == (0.1, 0.2, 0.0)
    assert two.goal_load_position.tolist() == [8.5, 0.0, 1.0]
    # turned about the vertical through the start (1, 1): +y maps (x, y) -> (1 - (y - 1), 1 + (x - 1))
    up = by[(2, "+y")]
    assert up.start_load_position.tolist() == [1.0, 1.0, 1.2]
    assert up.goal_load_position.tolist() == pytest.approx([2.0, 8.5, 1.0])
    assert up.tunnels[0].x == pytest.approx((0.2, 1.2)) and up.tunnels[0].y == pytest.approx((2.5, 4.5))
    assert up.tunnels[1].velocity == pytest.approx((-0.2, 0.1, 0.0))
    back = by[(2, "-x")]
    assert back.goal_load_position.tolist() == pytest.approx([-6.5, 2.0, 1.0])
    assert back.tunnels[1].x == pytest.approx((-4.5, -4.0))
    assert back.tunnels[1].velocity == pytest.approx((-0.1, -0.2, 0.0))
    down = by[(1, "-y")]
    assert down.goal_load_position.tolist() == pytest.approx([0.0, -4.5, 1.0])
    for scenario in by.values():  # the distance and so the duration do not depend on the direction
        same = by[(len(scenario.tunnels), "+x")]
        assert scenario.duration == pytest.approx(same.duration) and scenario.tunnels[0].z == same.tunnels[0].z


def test_the_campaign_expands_to_200_valid_seeded_cases(tmp_path):
    from pulley_verify.sweep.plots import write_report
    from pulley_verify.sweep.summary import FEASIBLE_MARGIN, gap_margin

    spec = load_sweep(resolve_spec_path("campaign"))
    cases = spec.cases()
    assert len(cases) == 200 == len({c.case_id for c in cases}) and spec.check == "verify"
    assert {len(c.scenario.tunnels) for c in cases} == {1, 2}
    assert {c.values["course.direction"] for c in cases} == {"+x", "-x", "+y", "-y"}
    for case in cases:
        scenario, values = case.scenario, case.values
        start, goal = scenario.start_load_position, scenario.goal_load_position
        assert 0.8 <= start[2] <= 1.6 and 0.8 <= goal[2] <= 1.6 and 0.6 <= scenario.goal_cable_length <= 1.2
        axis = {"x": 0, "y": 1}[values["course.direction"][1]]
        sign = 1.0 if values["course.direction"][0] == "+" else -1.0
        for i, tunnel in enumerate(scenario.tunnels):
            along = tunnel.x if axis == 0 else tunnel.y
            across = tunnel.y if axis == 0 else tunnel.x
            assert 0.25 <= tunnel.gap <= 1.0 and 1.2 <= sum(tunnel.z) / 2 <= 1.8
            assert 0.5 <= along[1] - along[0] <= 5.0 and 0.6 <= across[1] - across[0] <= 2.0
            assert abs(sum(across) / 2 - start[1 - axis]) <= 0.5 + 1e-9
            near = min(sign * (along[0] - start[axis]), sign * (along[1] - start[axis]))
            assert 1.5 - 1e-9 <= near <= (3.0 if i == 0 else 3.0 + 5.0 + 3.0) + 1e-9
        # the goal on the far side of every tunnel along the direction
        far = max(sign * (v - start[axis]) for t in scenario.tunnels for v in (t.x if axis == 0 else t.y))
        assert sign * (goal[axis] - start[axis]) == pytest.approx(far + 2.0)
    # seeded: the same file gives the same cases
    assert [c.case_id for c in load_sweep(resolve_spec_path("campaign")).cases()] == [c.case_id for c in cases]
    # its report, from constructed rows: the two classes, their figure, no feasibility map of 200 x 200 draws
    feasible = {c.case_id for c in cases if gap_margin(c) >= FEASIBLE_MARGIN}
    with ResultsTable(tmp_path, table_columns(spec.axes)) as table:
        for c in cases:
            table.append({"case_id": c.case_id, "case": c.index, **c.values, "through_tunnels": True,
                          "outcome": "passed" if c.case_id in feasible else "blocked"})
    summary = write_report(tmp_path, spec, cases)
    classes = summary["geometric_classes"]
    assert classes["feasible"]["cases"] == len(feasible) > 150 and classes["infeasible"]["cases"] == 200 - len(feasible)
    assert classes["feasible"]["pass_through_rate"] == 1.0 and classes["infeasible"]["outcomes"]["blocked"] > 0
    assert summary["feasibility"] is None and {"feasible_classes.png", "success_vs_other.png"} <= set(
        summary["figures"])


def test_key_syntax():
    assert parse_key("tunnels[0].z[1]") == ["tunnels", 0, "z", 1]
    assert parse_key("measurement.position_noise") == ["measurement", "position_noise"]
    with pytest.raises(ValueError, match="bad key segment"):
        parse_key("tunnels.[0]")


def _row(case_id: str, outcome: str = "passed", **extra) -> dict:
    return {"case_id": case_id, "case": 0, "outcome": outcome, **extra}


def test_table_appends_one_line_per_row_and_repairs_what_a_kill_leaves(tmp_path):
    columns = table_columns(["tunnels[0].gap"])
    with ResultsTable(tmp_path, columns) as table:
        table.append(_row("a", **{"tunnels[0].gap": 0.4, "reason": "x,\ny"}))
        table.append(_row("b", "collided", min_clearance_m=-0.01, reached=False))
        with pytest.raises(ValueError, match="already in"):
            table.append(_row("a"))
        with pytest.raises(ConfigError, match="another sweep is writing"):
            ResultsTable(tmp_path, columns).__enter__()
    path = tmp_path / "results.csv"
    rows = read_rows(path)
    assert [r["case_id"] for r in rows] == ["a", "b"] and rows[1]["min_clearance_m"] == -0.01
    assert rows[1]["reached"] is False and rows[0]["tunnels[0].gap"] == 0.4
    # a kill in the middle of a write leaves a partial last line; a hand edit may duplicate a row
    with path.open("a", encoding="utf-8") as handle:
        handle.write(path.read_text(encoding="utf-8").splitlines()[1] + "\n" + "c,0,0.5,0,pass")
    assert [r["case_id"] for r in read_rows(path)] == ["a", "b"]
    with ResultsTable(tmp_path, columns) as table:
        assert table.repaired and table.ids == {"a", "b"}
        table.append(_row("c"))
    lines = path.read_text(encoding="utf-8").splitlines()
    assert len(lines) == 4 and [r["case_id"] for r in read_rows(path)] == ["a", "b", "c"]
    # a sweep with another axis rewrites the header and keeps every row and column
    with ResultsTable(tmp_path, table_columns(["tunnels[0].gap", "plant.load_mass_factor"])) as table:
        assert "plant.load_mass_factor" in table.columns
        assert table.drop({"b"}) == 1 and table.ids == {"a", "c"}
    header = next(csv.reader([path.read_text(encoding="utf-8").splitlines()[0]]))
    assert header[:4] == ["case_id", "case", "tunnels[0].gap", "plant.load_mass_factor"]
    assert [r["case_id"] for r in read_rows(path)] == ["a", "c"]
    # a case id of hex digits that reads as a number stays the text it is
    with ResultsTable(tmp_path, columns) as table:
        table.append(_row("1859189078220765", reason="1.5"))
        table.append(_row("12e4567890abcdef"[:4] + "567890123456"))
    ids = [r["case_id"] for r in read_rows(path)]
    assert ids[2:] == ["1859189078220765", "12e4567890123456"] and read_rows(path)[2]["reason"] == "1.5"


# A verified run with nothing wrong; each constructed row below changes one thing.
CLEAN = {"collision_free": True, "status": "completed", "reached": True, "final_error_m": 0.01,
         "min_clearance_m": 0.02, "taut": True, "min_tension_N": 2.1, "step_consistent": True,
         "max_step_defect": 1e-12, "verify_passed": True, "verify_failures": ""}


@pytest.mark.parametrize(("change", "expected"), [
    ({}, ("passed", "")),
    ({"reached": False, "final_error_m": 0.3}, ("stalled", "final error 0.300 m")),
    # the three feasibility-map rows that were "passed" with a slack cable
    ({"taut": False, "min_tension_N": -1.13, "verify_passed": False, "verify_failures": "slack cable"},
     ("slack", "slack cable (min tension -1.13 N)")),
    ({"step_consistent": False, "max_step_defect": 3e-4, "verify_passed": False,
      "verify_failures": "step defect over tolerance"}, ("step_defect", "step defect over tolerance (max 3.00e-04)")),
    ({"status": "blocked: tunnel 0 gap 0.25 m below the system's 0.26 m extent", "reached": False},
     ("blocked", "blocked: tunnel 0 gap 0.25 m below the system's 0.26 m extent")),
    ({"status": "stopped: 10 consecutive solver faults", "reached": False},
     ("failed", "stopped: 10 consecutive solver faults")),
    ({"verify_error": "trajectory.npz: x: contains non-finite values"},
     ("failed", "not verified: trajectory.npz: x: contains non-finite values")),
    # on a plant that is not the model the step defect is the mismatch measured, not a defect of the run
    ({"step_consistent": False, "max_step_defect": 0.02, "verify_passed": False, "plant_is_model": False},
     ("passed", "")),
    # the analytic check has no replay: a missing step verdict is not a failure
    ({"step_consistent": None, "max_step_defect": None, "verify_passed": None, "verify_failures": None},
     ("passed", "")),
])
def test_a_case_outcome_is_the_full_verdict(change, expected):
    assert outcome_of({**CLEAN, **change}) == expected


def test_the_worst_finding_decides_the_outcome():
    slack = {"taut": False, "min_tension_N": -0.5, "verify_passed": False}
    collided = {"collision_free": False, "min_clearance_m": -0.004, "verify_passed": False}
    # a collision hides everything; a slack cable hides a reached goal, a block, a stall and a step defect
    assert outcome_of({**CLEAN, **collided, **slack}, "load / tunnel 0 lower plate at t = 1.20 s") == (
        "collided", "load / tunnel 0 lower plate at t = 1.20 s (min clearance -0.40 cm)")
    assert outcome_of({**CLEAN, **collided, "status": "diverged: the plant state is not finite"})[0] == "collided"
    for other in ({"status": "blocked: tunnel 0", "reached": False}, {"reached": False},
                  {"step_consistent": False}):
        assert outcome_of({**CLEAN, **slack, **other})[0] == "slack"
    # a blocked run that verify fails is not blocked
    assert outcome_of({**CLEAN, "status": "blocked: tunnel 0", "reached": False, "step_consistent": False,
                       "verify_passed": False})[0] == "step_defect"
    assert set(OUTCOMES) == {"passed", "blocked", "stalled", "step_defect", "slack", "collided", "failed"}
    from pulley_verify.scenario import PlantSettings

    assert plant_is_model(PlantSettings("closed_form", 0.001, False))
    assert plant_is_model(PlantSettings("drake", 0.001, False))
    assert not plant_is_model(PlantSettings("drake-hifi", 0.001, False))
    assert not plant_is_model(PlantSettings("closed_form", 0.001, False, load_mass_factor=1.2))
    assert not plant_is_model(PlantSettings("closed_form", 0.001, False, pulley_inertia_factor=0.5))


def test_feasibility_cells_and_levels(tmp_path):
    spec = load_sweep(_write(tmp_path, 'base = "fig4a.toml"\nseeds = 2\n[grid]\n"tunnels[0].gap" = [0.4, 0.6]\n'
                                       '"tunnels[0].length" = [1.0, 2.0]\n"measurement.position_noise" = [0.001]\n'))
    cases = spec.cases()
    outcomes = ["passed", "collided", "passed", "passed", "stalled", "stalled", "passed", "failed"]
    rows = [{"case_id": c.case_id, "outcome": o, "min_clearance_m": 0.01 * (i - 1), "through_tunnels": i != 2,
             **c.values} for i, (c, o) in enumerate(zip(cases, outcomes, strict=True))]
    fmap = feasibility(cases, rows[:-1])
    assert fmap["gap_m"] == [0.4, 0.6] and fmap["length_m"] == [1.0, 2.0]
    first = fmap["cells"][0][0]  # gap 0.4, length 1: passed and collided -> the worse one on a tie
    assert (first["outcome"], first["passed"], first["n"], first["min_clearance_m"]) == ("collided", 1, 2, -0.01)
    assert fmap["cells"][0][1]["detours"] == 1
    assert fmap["cells"][1][1]["n"] == 1 and fmap["cells"][1][1]["cases"] == 2  # one row missing
    per_gap = levels(rows, "tunnels[0].gap")
    assert [(lv["value"], lv["n"], lv["passed"]) for lv in per_gap] == [(0.4, 4, 3), (0.6, 4, 1)]
    many = [{"outcome": "passed" if i % 3 else "failed", "k": i / 10} for i in range(40)]
    binned = levels(many, "k")
    assert len(binned) == 8 and sum(lv["n"] for lv in binned) == 40 and "low" in binned[0]
    # a table written before the rename of not_reached reads as stalled
    old = current_rows(cases[:1], [{**rows[0], "outcome": "not_reached"}])
    assert old[0]["outcome"] == "stalled"


def test_the_summary_splits_feasible_and_infeasible_cases_and_draws_them(tmp_path):
    from pulley_verify.geometry import smallest_vertical_extent
    from pulley_verify.sweep.plots import write_report
    from pulley_verify.sweep.summary import FEASIBLE_MARGIN, gap_margin

    # a margin above the class's 1 cm per plate, so that the planner's rule blocks a gap the class calls feasible
    spec = load_sweep(_write(tmp_path, """
        base = "fig4a.toml"
        [overrides]
        "constraints.margin" = 0.012
        [grid]
        "tunnels[0].gap" = [0.25, 0.279, 0.281, 0.4, 0.6]
        "course.direction" = ["+x", "-y"]
    """))
    cases = spec.cases()
    extent = smallest_vertical_extent(cases[0].params, cases[0].scenario.bounds)
    assert extent == pytest.approx(0.26) and FEASIBLE_MARGIN == 0.02
    assert [round(gap_margin(c), 3) for c in cases[::2]] == [-0.01, 0.019, 0.021, 0.14, 0.34]
    outcomes = {0.25: "blocked", 0.279: "collided", 0.281: "passed", 0.4: "passed", 0.6: "slack"}
    columns = table_columns(spec.axes)
    with ResultsTable(tmp_path / "out", columns) as table:
        for case in cases:
            gap = case.values["tunnels[0].gap"]
            detour = gap == 0.4 and case.values["course.direction"] == "-y"
            table.append({"case_id": case.case_id, "case": case.index, **case.values, "outcome": outcomes[gap],
                          "through_tunnels": not detour, "through_tunnels_in_the_way": True,  # beside a tunnel
                          "min_clearance_m": 0.01})  # off the start-goal line: as required
    summary = write_report(tmp_path / "out", spec, cases)
    classes = summary["geometric_classes"]
    feasible, infeasible = classes["feasible"], classes["infeasible"]
    assert (feasible["cases"], feasible["rows"], infeasible["cases"]) == (6, 6, 4)
    assert feasible["outcomes"]["passed"] == 4 and feasible["outcomes"]["slack"] == 2
    assert infeasible["outcomes"]["blocked"] == 2 and infeasible["outcomes"]["collided"] == 2
    assert feasible["passed_through"] == 3 and feasible["pass_through_rate"] == pytest.approx(0.5)
    assert feasible["passed_through_in_the_way"] == 4
    # 0.281 m is feasible by the 2 cm class but below the planner's threshold here, extent + 2 x 1.2 cm margin
    assert feasible["blocked_by_passage_rule"] == 2 and infeasible["blocked_by_passage_rule"] == 4
    assert feasible["pass_through_in_the_way_rate"] == pytest.approx(2 / 3)
    assert (tmp_path / "out" / "feasible_classes.png").read_bytes().startswith(b"\x89PNG")
    assert "feasible_classes.png" in summary["figures"]
    text = (tmp_path / "out" / "summary.md").read_text(encoding="utf-8")
    assert "| feasible | 6 | 6 | 4 | 0 | 0 | 0 | 2 | 0 | 0 | 3 | 50.0% | 4 | 66.7% |" in text
    assert "2 feasible case(s) have a gap below the planner's own blocked threshold" in text


def test_the_analytic_check_does_not_pass_a_disc_the_verifiers_cover_can_touch(params):
    """fig4a with a 3 mm margin: the sampled clearance is positive (0.3 cm) but the certified bound of the verifier's
    disc cover is not (verify finds a collision there); the analytic check calls it collided, saying why, and
    takes the tension from the summary (the plant's, as verify has it)."""
    import dataclasses

    from pulley_verify.mpc import plan
    from pulley_verify.resources import data_dir
    from pulley_verify.scenario import load_scenario
    from pulley_verify.sweep.evaluate import analytic_check

    scenario = load_scenario(data_dir("ocp") / "fig4a.toml")
    scenario = scenario.replace(constraints=dataclasses.replace(scenario.constraints, margin=0.003))
    _, summary = plan(scenario, None, params)
    assert summary.min_clearance_m > 0 and summary.quadrotor_cover_clearance_bound_m < 0
    check = analytic_check(summary)
    assert check["collision_free"] is False and check["min_tension_N"] == summary.min_tension_N
    outcome, reason = outcome_of({"status": summary.status, "reached": summary.reached,
                                  "final_error_m": summary.final_error_m, **check}, check["contact"])
    assert outcome == "collided" and reason.startswith("the rotor disc is not certified clear of the plates")
